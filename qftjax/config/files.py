"""Config text: a TOML file path or a shipped preset name, its SHA-256, the parsed tables."""
from __future__ import annotations

import hashlib
import tomllib
from importlib import resources
from pathlib import Path

from qftjax.errors import QFTInputError

QFT_PRESETS = ("qftjax.configs",)   # packages whose *.toml files are shipped presets


def shipped_configs(packages=QFT_PRESETS) -> list[str]:
    names = set()
    for pkg in packages:
        names |= {p.name[:-5] for p in resources.files(pkg).iterdir() if p.name.endswith(".toml")}
    return sorted(names)


def shipped_config_text(name: str, packages=QFT_PRESETS) -> str:
    for pkg in packages:
        f = resources.files(pkg).joinpath(f"{name}.toml")
        if f.is_file():
            return f.read_text()
    raise QFTInputError("config name", name, f"shipped configs: {shipped_configs(packages)}")


def read_config_text(path_or_name: str, packages=QFT_PRESETS) -> tuple[str, str]:
    """(text, source) of a config file path, or of a shipped config by name."""
    p = Path(path_or_name)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise QFTInputError("--config", str(path_or_name), "an existing TOML file or a shipped config name "
                                f"({', '.join(shipped_configs(packages))})")
        size = p.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise QFTInputError("--config", str(p), f"a config file of at most {MAX_CONFIG_BYTES} bytes "
                                f"(this one has {size})")
        try:
            text = p.read_bytes().decode("utf-8")
        except UnicodeDecodeError as exc:
            raise QFTInputError("--config", str(p), f"a UTF-8 text file (byte {exc.start} is not UTF-8)") from None
        except OSError as exc:
            raise QFTInputError("--config", str(p), f"a readable file ({exc.strerror})") from None
        return text, str(p)
    if not str(path_or_name).replace("_", "").replace("-", "").isalnum():
        raise QFTInputError("--config", str(path_or_name), "an existing TOML file or a shipped config name "
                            f"({', '.join(shipped_configs(packages))})")
    return shipped_config_text(str(path_or_name), packages), f"shipped:{path_or_name}"


MAX_CONFIG_BYTES = 1 << 20     # 1 MiB: a config is a few kB


def parse_toml(text: str, source: str) -> dict:
    """The TOML tables of ``text``; an empty file or a syntax error is a QFTInputError naming
    ``source`` (the line and column come from tomllib)."""
    if not text.strip() or all(not ln.strip() or ln.lstrip().startswith("#") for ln in text.splitlines()):
        raise QFTInputError("config", source, "the file is empty (copy a shipped config: qftjax config show paper)")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise QFTInputError("config", source, f"not valid TOML: {' '.join(str(exc).split())}").in_file(source) from None
    except RecursionError:
        raise QFTInputError("config", source, "not valid TOML: nested too deeply").in_file(source) from None


def text_sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()
