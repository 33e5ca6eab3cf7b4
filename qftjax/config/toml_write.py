"""A TOML writer for config dicts (the subset our configs use: tables, arrays of tables, arrays,
inline tables, strings, booleans, integers, floats), so a changed config can be written back as
a file that ``tomllib`` reads to the same dict. Comments of the original are not kept."""
from __future__ import annotations

import math
import re

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _string(v: str) -> str:
    """A TOML basic string: quotes, backslashes and control characters escaped, the rest as is."""
    out = []
    for ch in v:
        o = ord(ch)
        if ch in '"\\':
            out.append("\\" + ch)
        elif o < 0x20 or o == 0x7F:
            out.append({"\n": "\\n", "\t": "\\t", "\r": "\\r"}.get(ch, f"\\u{o:04x}"))
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _key(k: str) -> str:
    return k if _BARE.match(k) else _string(k)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }" if v else "{}"
    if hasattr(v, "tolist"):                     # numpy scalars and arrays
        return _value(v.tolist())
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _is_table_array(v) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, dict) for x in v)


VALUE_TABLE_KEYS = {"nominal", "range", "num", "den", "dt", "dt_s"}


def _inline(v, depth: int) -> bool:
    """Value-like leaf tables below a section ({nominal, range}, {num, den}) are written inline;
    other tables stay sections (``[fuzzy.x]``), as people write them."""
    return (isinstance(v, dict) and depth >= 1 and (depth >= 2 or set(v) <= VALUE_TABLE_KEYS) and len(v) <= 4
            and not any(isinstance(x, dict) or _is_table_array(x) for x in v.values()))


def _table(d: dict, path: list, out: list) -> None:
    for k, v in d.items():
        if (not isinstance(v, dict) or _inline(v, len(path))) and not _is_table_array(v):
            out.append(f"{_key(k)} = {_value(v)}")
    for k, v in d.items():
        if isinstance(v, dict) and not _inline(v, len(path)):
            out.append("")
            out.append("[" + ".".join(_key(p) for p in path + [k]) + "]")
            _table(v, path + [k], out)
        elif _is_table_array(v):
            for item in v:
                out.append("")
                out.append("[[" + ".".join(_key(p) for p in path + [k]) + "]]")
                _table(item, path + [k], out)


def dumps(d: dict, header: str = "") -> str:
    """TOML text of ``d`` (``header``: comment lines put first); ``tomllib.loads(dumps(d)) == d``."""
    out = [f"# {line}" if line else "#" for line in header.splitlines()] if header else []
    _table(d, [], out)
    return "\n".join(out).strip("\n") + "\n"


def set_dotted(d: dict, key: str, value, field: str = "--set"):
    """Set the dotted ``key`` (``a.b.0.c``: integers index arrays) in the nested dict ``d`` in
    place; missing tables are created. Returns the previous value (None when new). Errors name
    ``field`` and the key: an index outside a list, a key below a plain value."""
    from qftjax.errors import QFTInputError
    parts = key.split(".")
    if not key or any(p == "" for p in parts):
        raise QFTInputError(field, key, "a dotted key such as vehicle.mass or specs.0.weight")
    where: list[str] = []
    node = d
    for i, p in enumerate(parts):
        here = ".".join(where) or "the config"
        if isinstance(node, list):
            if not p.isdigit() or int(p) >= len(node):
                raise QFTInputError(f"{field} {key}", p, f"a list index 0..{len(node) - 1} ({here} is a list)")
            k = int(p)
        elif isinstance(node, dict):
            k = p
        else:
            hint = (f"; to make it uncertain set {here}={{nominal = {node!r}, range = [lo, hi]}}"
                    if isinstance(node, (int, float)) and not isinstance(node, bool) else "")
            raise QFTInputError(f"{field} {key}", node, f"{here} holds a value, not a table or list{hint}")
        where.append(p)
        if i == len(parts) - 1:
            prev = node[k] if (isinstance(node, list) or k in node) else None
            node[k] = value
            return prev
        if isinstance(node, dict) and k not in node:
            node[k] = {}
        node = node[k]


def provenance_header(original_text: str) -> str:
    """A header line that keeps the original file's provenance flag: a config written back from
    a file that tags values as [RECON] says so (the written file has no comments of its own)."""
    if "[RECON]" in original_text:
        return ("the original file tags values as [RECON] (reconstructions, not the paper's numbers); "
                "see its comments for which")
    return ""
