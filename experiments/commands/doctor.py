"""``qftjax doctor``: what this installation can do.

Checks the core (JAX backend and devices, float64 arithmetic, a shipped config loads), the
optional extras (control, skfuzzy, hypothesis, ray, cma, pyarrow, optax, a Chromium binary for
HTML-to-image export), the compile-cache directory (writable), and, only with ``--ray``, starts
and stops a local Ray (or connects to ``--ray-address``). Prints one line per check; exit 0
when the core is usable, 1 otherwise (a missing extra is reported, not a failure).
"""
from __future__ import annotations

import importlib.util
import json
import os
import shutil
import time

NAME = "doctor"
HELP = "check the installation: JAX backend, float64, optional extras, compile cache, Ray (--ray)"

EXTRAS = {"control": "python-control (reference checks)", "skfuzzy": "scikit-fuzzy (fuzzy reference)",
          "hypothesis": "property-based tests", "ray": "Ray executor for certify",
          "cma": "CMA-ES tuning", "pyarrow": "Parquet chunk store", "optax": "tuner optimisers"}
CHROMIUM = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")


def add_arguments(p):
    p.add_argument("--ray", action="store_true", help="also start and stop a local Ray (or connect to --ray-address)")
    p.add_argument("--ray-address", default=None, help="a Ray cluster address to check instead of a local Ray")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="compile-cache directory to check (default: the one the commands use, $QFTJAX_COMPILE_CACHE "
                        "or ~/.cache/qftjax/xla)")
    p.add_argument("--config", default=None, help="a study config: its [certify] Ray address (executor = "
                   "\"ray\") is checked too")
    p.add_argument("--json", action="store_true", help="print the findings as JSON instead of lines")


def check_core() -> list[dict]:
    out = []
    try:
        import jax
        import jax.numpy as jnp
        devs = jax.devices()
        out.append(_ok("jax", True, f"jax {jax.__version__}, backend {jax.default_backend()}, "
                       f"devices {[f'{d.platform}:{d.id}' for d in devs]}", core=True))
        x = jnp.asarray(1.0, jnp.float64) + jnp.asarray(1e-12, jnp.float64)
        f64 = bool(x.dtype == jnp.float64 and float(x) != 1.0)
        out.append(_ok("float64", f64, "64-bit arithmetic works" if f64 else
                       "float64 not available (qftjax.enable_x64() failed?)", core=True))
    except Exception as exc:  # noqa: BLE001 - report, do not crash the doctor
        out.append(_ok("jax", False, f"JAX unusable: {type(exc).__name__}: {exc}", core=True))
        return out
    try:
        from sims.study import load_study
        st = load_study("paper")
        out.append(_ok("config", True, f"shipped config 'paper' loads (sha256 {st.sha256[:12]})", core=True))
    except Exception as exc:  # noqa: BLE001
        out.append(_ok("config", False, f"the shipped config does not load: {type(exc).__name__}: {exc}", core=True))
    return out


def check_extras() -> list[dict]:
    out = []
    for mod, what in EXTRAS.items():
        found = importlib.util.find_spec(mod) is not None
        ver = ""
        if found:
            try:
                from importlib import metadata
                ver = " " + metadata.version({"skfuzzy": "scikit-fuzzy"}.get(mod, mod))
            except Exception:  # noqa: BLE001
                ver = ""
        out.append(_ok(mod, found, f"{what}: {'present' + ver if found else 'not installed'}"))
    exe = next((shutil.which(c) for c in CHROMIUM if shutil.which(c)), None)
    out.append(_ok("chromium", exe is not None, f"Chromium binary: {exe or 'not found on PATH'}"))
    return out


def check_compile_cache(path: str | None) -> dict:
    from optimize.compile_cache import cli_choice
    path = cli_choice(path, False)
    if path is None:
        return _ok("compile_cache", True, "compile cache switched off ($QFTJAX_COMPILE_CACHE): every "
                   "process compiles")
    try:
        os.makedirs(path, exist_ok=True)
        _probe_write(path)
        n, size = _dir_size(path)
        return _ok("compile_cache", True, f"compile cache writable: {path} ({n} entries, {size / 2**20:.0f} MiB; "
                   "never evicted, safe to delete)")
    except OSError as exc:
        return _ok("compile_cache", False, f"compile cache not writable: {path} ({exc.strerror or exc}); the "
                   "commands compile without it (--compile-cache DIR or $QFTJAX_COMPILE_CACHE moves it)")


def check_ray(address: str | None) -> dict:
    if importlib.util.find_spec("ray") is None:
        from qftjax.optional import install_command
        return _ok("ray_cluster", False, f"ray not installed ({install_command('ray')})")
    import ray
    t0 = time.perf_counter()
    try:
        if address:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        else:
            ray.init(num_cpus=1, include_dashboard=False, ignore_reinit_error=True, log_to_driver=False)
        n = ray.get(ray.remote(lambda: 1 + 1).remote())
        res = ray.cluster_resources()
        ok = n == 2
        return _ok("ray_cluster", ok, f"Ray {'at ' + address if address else 'local'} reachable: "
                   f"{res.get('CPU', 0):g} CPUs, task round trip {time.perf_counter() - t0:.1f} s")
    except Exception as exc:  # noqa: BLE001
        return _ok("ray_cluster", False, f"Ray not reachable: {type(exc).__name__}: {exc}")
    finally:
        try:
            ray.shutdown()
        except Exception:  # noqa: BLE001
            pass


def _dir_size(d: str) -> tuple[int, int]:
    """(files, bytes) directly under ``d`` (the cache is flat)."""
    n = size = 0
    with os.scandir(d) as it:
        for e in it:
            if e.is_file(follow_symlinks=False):
                n += 1
                size += e.stat(follow_symlinks=False).st_size
    return n, size


def _probe_write(d: str) -> None:
    f = os.path.join(d, f".qftjax-doctor-{os.getpid()}")
    with open(f, "w") as fh:
        fh.write("ok")
    os.remove(f)


def _ok(name: str, ok: bool, detail: str, core: bool = False) -> dict:
    return {"check": name, "ok": bool(ok), "core": core, "detail": detail}


def run(args) -> int:
    found = check_core() + check_extras() + [check_compile_cache(args.compile_cache)]
    address = args.ray_address
    if args.config is not None:
        from sims.study import load_study
        cert = getattr(load_study(args.config), "certify", None)      # a bad config: exit 2 as everywhere
        if cert is not None and getattr(cert, "executor", "local") == "ray" and getattr(cert, "address", None):
            address = address or cert.address
    if args.ray or address:
        found.append(check_ray(address))
    core_ok = all(f["ok"] for f in found if f["core"])
    if args.json:
        print(json.dumps({"core_usable": core_ok, "checks": found}, indent=2))
    else:
        for f in found:
            mark = "ok  " if f["ok"] else ("FAIL" if f["core"] else "--  ")
            print(f"[{mark}] {f['check']:14s} {f['detail']}")
        print("core usable" if core_ok else "core NOT usable: see the FAIL lines above")
    return 0 if core_ok else 1
