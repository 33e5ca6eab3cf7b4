"""Same problem, same design (issue 27 item 2): the tuner's verified HF gain moves by less than
REL_TOL and its verdict stays when the plant data move by a few ulps, the template points are
reordered, or XLA's CPU compiler options change (the ones ``qftjax run --quick`` sets)."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from optimize.qft_tuner import SELECT_REL_TOL, select_best

REL_TOL = 1e-6
ROOT = Path(__file__).resolve().parents[1]
QUICK_XLA = "--xla_cpu_use_fusion_emitters=false --xla_llvm_disable_expensive_passes=true"
ONE = r'''
import json, sys
import numpy as np
import qftjax
qftjax.enable_x64()
from sims.study import load_study
from optimize.qft_tuner import options_from_config, template_samples, tune
cfg = load_study(sys.argv[1]).problem
structure, opts = options_from_config(cfg)
samples = template_samples(cfg.plant, opts.n_sobol, opts.seed)
perm = int(sys.argv[2])
if perm >= 0:      # the nominal plant stays first (the tuner's nominal loop)
    n = len(next(iter(samples.values())))
    order = np.concatenate([[0], 1 + np.random.default_rng(perm).permutation(n - 1)])
    samples = {k: np.asarray(v)[order] for k, v in samples.items()}
r = tune(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, opts, progress=False,
         initial_samples=samples, reference=(cfg.controller, cfg.prefilter))
print(json.dumps({"hf_gain": r.hf_gain, "status": r.status, "passed": r.passed}))
'''


def nudged(text: str, n_ulps: int = 2) -> str:
    """The config with every number of its uncertain-parameter tables ({nominal, range}) moved up
    by ``n_ulps`` ulps."""
    def bump(m):
        v = float(m.group(0))
        for _ in range(n_ulps):
            v = float(np.nextafter(v, np.inf))
        return repr(v)
    out = []
    for line in text.splitlines():
        if "nominal" in line and "range" in line and not line.lstrip().startswith("#"):
            head, sep, tail = line.partition("#")
            line = re.sub(r"(?<![\w.])\d+\.\d+(?:e-?\d+)?", bump, head) + sep + tail
        out.append(line)
    return "\n".join(out) + "\n"


def _tune(path, perm: int = -1, xla_flags: str | None = None) -> dict:
    env = dict(os.environ)
    if xla_flags is not None:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + xla_flags).strip()
    p = subprocess.run([sys.executable, "-c", ONE, str(path), str(perm)], capture_output=True, text=True,
                       env=env, cwd=ROOT, timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_nudged_changes_the_numbers_and_only_by_ulps():
    src = "a = { nominal = 0.029, range = [0.023, 0.035] }  # 1.5 kept\nb = 3.0\n"
    out = nudged(src)
    vals = [float(x) for x in re.findall(r"\d+\.\d+(?:e-?\d+)?", out.split("#")[0])]
    assert vals != [0.029, 0.023, 0.035]
    np.testing.assert_allclose(vals, [0.029, 0.023, 0.035], rtol=1e-15)
    assert out.endswith("b = 3.0\n") and "# 1.5 kept" in out


def test_select_best_is_order_free_and_breaks_ties_by_theta():
    rng = np.random.default_rng(0)
    theta = rng.normal(size=(12, 3))
    f = rng.uniform(-10, -8, 12)
    c = rng.uniform(-1, 1, 12)
    c[[2, 7]] = 0.5
    f[[2, 7]] = f.min() - 1.0
    f[7] += 20 * np.log10(1 + 0.1 * SELECT_REL_TOL)     # within the tie tolerance of point 2
    theta[7, 0] = theta[2, 0] - 1.0                     # ... and the smaller θ: it wins
    w = select_best(theta, f, c)
    assert w == 7
    for seed in range(5):
        p = np.random.default_rng(seed).permutation(12)
        assert p[select_best(theta[p], f[p], c[p])] == 7
    f[7] += 20 * np.log10(1 + 10 * SELECT_REL_TOL)      # outside the tolerance: the lower f wins
    assert select_best(theta, f, c) == 2
    assert select_best(theta, f, -np.abs(c) - 1) == int(np.argmax(-np.abs(c) - 1))


def _check_same(results: dict):
    base = results["base"]
    assert base["passed"], base
    for name, r in results.items():
        rel = abs(r["hf_gain"] - base["hf_gain"]) / base["hf_gain"]
        assert rel < REL_TOL, f"{name}: k_hf {r['hf_gain']!r} vs {base['hf_gain']!r} (relative {rel:.2e})"
        assert (r["status"], r["passed"]) == (base["status"], base["passed"]), name


def _variants(tmp_path, config: Path) -> dict:
    src = config.read_text()
    base, pert = tmp_path / "base.toml", tmp_path / "nudged.toml"
    base.write_text(src)
    pert.write_text(nudged(src))
    return {"base": _tune(base), "ulps": _tune(pert), "reordered": _tune(base, perm=7),
            "quick_xla": _tune(base, xla_flags=QUICK_XLA)}


def _tune_here(path, perm: int = -1) -> dict:
    """The same as :data:`ONE`, in this process (its compiled programs shared between calls)."""
    import qftjax
    qftjax.enable_x64()
    from optimize.qft_tuner import options_from_config, template_samples, tune
    from sims.study import load_study
    cfg = load_study(str(path)).problem
    structure, opts = options_from_config(cfg)
    samples = template_samples(cfg.plant, opts.n_sobol, opts.seed)
    if perm >= 0:
        n = len(next(iter(samples.values())))
        order = np.concatenate([[0], 1 + np.random.default_rng(perm).permutation(n - 1)])
        samples = {k: np.asarray(v)[order] for k, v in samples.items()}
    r = tune(cfg.plant, list(cfg.specs), cfg.frequencies_rad_s, structure, opts, progress=False,
             initial_samples=samples, reference=(cfg.controller, cfg.prefilter))
    return {"hf_gain": r.hf_gain, "status": r.status, "passed": r.passed}


def test_same_design_textbook_integrator_in_process(tmp_path):
    """Fast form (one process): a few ulps on every uncertain number, reordered template points."""
    src = (ROOT / "qftjax" / "configs" / "textbook_integrator.toml").read_text()
    base, pert = tmp_path / "base.toml", tmp_path / "nudged.toml"
    base.write_text(src)
    pert.write_text(nudged(src))
    _check_same({"base": _tune_here(base), "ulps": _tune_here(pert), "reordered": _tune_here(base, perm=7)})


@pytest.mark.slow
@pytest.mark.parametrize("config", ["qftjax/configs/textbook_integrator.toml", "sims/configs/paper.toml",
                                    "qftjax/configs/textbook_lightly_damped.toml",
                                    "qftjax/configs/textbook_wide_gain.toml"])
def test_same_design_shipped_problems(tmp_path, config):
    _check_same(_variants(tmp_path, ROOT / config))
