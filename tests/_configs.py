"""Shipped configs with a few keys changed, as TOML text (comments dropped), for tests that write
their own file."""
import tomllib

from qftjax.config import shipped_config_text
from qftjax.config.toml_write import dumps, set_dotted
from sims.study import STUDY_PRESETS


def config_text(name: str = "paper", edits: dict | None = None, drop: tuple = ()) -> str:
    """``name``'s TOML with each dotted key of ``edits`` set (tables created) and each dotted
    key of ``drop`` removed."""
    raw = tomllib.loads(shipped_config_text(name, STUDY_PRESETS))
    for key in drop:
        *path, last = key.split(".")
        node = raw
        for p in path:
            node = node[p]
        node.pop(last)
    for key, value in (edits or {}).items():
        set_dotted(raw, key, value, "test edit")
    return dumps(raw)
