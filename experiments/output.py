"""Output directories that are either complete or absent, JSON writing (atomic), and the
provenance every JSON output records (config hash, seeds, package versions, git revision,
platform)."""
from __future__ import annotations

import contextlib
import errno
import functools
import json
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from qftjax.testhooks import kill_point


def _default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if hasattr(obj, "__array__"):
        return np.asarray(obj).tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _finite(obj):
    """Replace non-finite floats by None so the JSON stays standard."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def json_ready(data):
    """``data`` as plain JSON types: numpy arrays/scalars become lists/numbers, inf/NaN null."""
    return _finite(json.loads(json.dumps(data, default=_default, allow_nan=True)))


def write_json(path: str | os.PathLike, data) -> None:
    """Write ``data`` as indented JSON (numpy arrays become lists, inf/NaN become null)."""
    text = json.dumps(json_ready(data), indent=2)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text + "\n")
    except BaseException:           # e.g. a full disk: no half-written temporary file is left
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    kill_point("json-tmp", path)    # test hook (qftjax.testhooks): nothing unless set
    os.replace(tmp, path)           # a reader sees the old file or the new one, never half of one


# errors of the storage, not of the program: the CLI reports them in one line (exit 4)
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG})


def is_storage_error(exc: BaseException) -> bool:
    """True for an OSError of the disk (full, quota, read-only, no permission, file too large)."""
    return isinstance(exc, OSError) and (exc.errno in STORAGE_ERRNOS or "No space left on device" in str(exc))


def storage_message(exc: OSError, out=None) -> str:
    """One line naming the path that could not be written (the output directory when the OS
    error names none: a failed write() does not) and what is left of the output."""
    reason = exc.strerror or " ".join(str(exc).split())
    if out is None:
        return f"cannot write {exc.filename or 'the output'}: {reason}"
    where, it = (exc.filename, f"--out {out}") if exc.filename else (f"--out {out}", "it")
    return (f"cannot write {where}: {reason}; {it} was not completed (partial files are discarded, finished "
            "stages and chunks kept): free space or choose another --out, then re-run")


@contextlib.contextmanager
def atomic_output_dir(out: str | os.PathLike):
    """Yield a temporary directory that replaces ``out`` only if the block succeeds.

    On any exception the temporary directory is removed and ``out`` is left as it was, so a
    failed run never leaves a half-written result behind.
    """
    out = Path(out)
    created = [p for p in reversed(out.parents) if not p.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for p in reversed(created):            # parents this call made, if still empty
            with contextlib.suppress(OSError):
                p.rmdir()
        raise
    kill_point("outdir-commit", out)
    if out.exists():
        # a fresh name (an empty directory the rename replaces): a backup a killed process left
        # behind, even one with this process's PID, is never in the way
        backup = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        out.rename(backup)
        kill_point("outdir-aside", out)
        tmp.rename(out)
        shutil.rmtree(backup, ignore_errors=True)
    else:
        tmp.rename(out)


PROVENANCE_PACKAGES = ("qftjax", "jax", "jaxlib", "numpy", "scipy", "optax")


def package_versions(names=PROVENANCE_PACKAGES) -> dict:
    from importlib import metadata
    out = {}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            out[n] = None
    return out


@functools.lru_cache(maxsize=1)
def git_revision() -> dict:
    """{"revision": HEAD or "unknown", "dirty": bool | None} of the checkout holding qftjax."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                             timeout=5)
        if rev.returncode != 0:
            return {"revision": "unknown", "dirty": None}
        st = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                            capture_output=True, text=True, timeout=5)
        return {"revision": rev.stdout.strip(), "dirty": bool(st.stdout.strip()) if st.returncode == 0 else None}
    except (OSError, subprocess.SubprocessError):
        return {"revision": "unknown", "dirty": None}


def config_seeds(cfg) -> dict:
    """Every seed of a study (``sims.study.StudyConfig``) or QFT problem (``ProblemConfig``)."""
    problem = getattr(cfg, "problem", cfg)
    seeds = {"template.seed": problem.template.seed, "verification.seed": problem.verification.seed}
    if problem.tune is not None:
        seeds["design.tune.seed"] = problem.tune.get("seed", 0)
    for name, st in getattr(cfg, "scenarios", ()) or ():
        seeds[f"scenarios.{name}.seed"] = st["seed"]
    return seeds


def provenance(cfg=None, **seeds) -> dict:
    """What produced a result: config (name, source, SHA-256, [RECON] flag), seeds (the config's,
    plus ``seeds`` given here, e.g. a command-line override), package versions, git revision and
    platform. No clock time: two runs of the same config give the same provenance."""
    import jax
    out = {}
    if cfg is not None:
        problem = getattr(cfg, "problem", cfg)
        out.update(config_name=problem.name, config_source=getattr(cfg, "source", ""),
                   config_sha256=getattr(cfg, "sha256", ""),
                   reconstructed_values=bool(getattr(cfg, "contains_recon", False)),
                   seeds={**config_seeds(cfg), **{k: v for k, v in seeds.items() if v is not None}})
    out.update(versions=package_versions(), git=git_revision(),
               platform={"python": platform.python_version(), "system": platform.platform(),
                         "machine": platform.machine(), "jax_backend": jax.default_backend(),
                         "jax_x64": bool(jax.config.jax_enable_x64)})
    return out
