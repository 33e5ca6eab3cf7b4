"""Sample counts checked against a memory budget when a config is loaded, before anything is
allocated: a template grid of 10¹² plants or 10⁹ tuning starts is refused with an estimate.

The budget is ``$QFTJAX_MEMORY_BUDGET_GB`` (GiB) or, unset, the machine's physical memory. The
estimates are the dominant arrays (complex frequency responses and bound grids, bytes), not a
measurement; they only have to be right within a small factor to refuse the impossible. A
refusal names the key that drives the estimate (:func:`require_product_fits`); other sections
use the same check (the joint tuning's flight batches: ``optimize.joint.config``).
"""
from __future__ import annotations

import os

from qftjax.errors import QFTInputError

_GIB = 1024 ** 3
COMPLEX_BYTES = 16          # complex128 frequency-response point
# the template/tuning kernels hold a few arrays of the size of the response tensor at a time
TEMPLATE_ARRAYS = 8
TUNE_ARRAYS = 8
VERIFY_ARRAYS = 8
# [design.tune] n_starts when unset: the tuner's default (optimize.qft_tuner.TuneOptions reads it),
# so the budget sizes what the tuner runs
DEFAULT_STARTS = 16


def memory_budget_bytes() -> float:
    env = os.environ.get("QFTJAX_MEMORY_BUDGET_GB")
    if env:
        try:
            v = float(env)
            if v > 0:
                return v * _GIB
        except ValueError:
            pass
        raise QFTInputError("$QFTJAX_MEMORY_BUDGET_GB", env, "a number of GiB > 0")
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 16.0 * _GIB


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} EiB"  # pragma: no cover


def sample_count(method: str, n: int, n_uncertain: int) -> int:
    """Parameter sets :meth:`qftjax.uncertainty.ParameterBox.sample` draws (exact integer, no
    allocation): grid n**d, vertices 2**d, edges <= d 2**(d-1) n, uniform/sobol n."""
    d = int(n_uncertain)
    if d == 0:
        return 1
    if method == "grid":
        return int(n) ** d
    if method == "vertices":
        return 2 ** d
    if method == "edges":
        return d * 2 ** (d - 1) * max(int(n), 2)
    return int(n)


def require_fits(field: str, value, what: str, n_bytes: float) -> None:
    """Refuse ``value`` when ``n_bytes`` (an estimate) exceeds the memory budget."""
    budget = memory_budget_bytes()
    if n_bytes > budget:
        raise QFTInputError(field, value, f"{what} needs about {human_bytes(n_bytes)} of memory, more than "
                            f"the budget {human_bytes(budget)} (physical memory, or $QFTJAX_MEMORY_BUDGET_GB); "
                            "use fewer samples")


def require_product_fits(factors, what: str, n_bytes: float) -> None:
    """:func:`require_fits` for an estimate that is a product of several keys: the refusal names
    the key that makes it large. ``factors``: ``(field, value, growth)`` per key, ``growth`` its
    size relative to the usual one (its default); the key with the largest growth is named."""
    field, value, _ = max(factors, key=lambda f: float(f[2]))
    require_fits(field, value, what, n_bytes)


def check_problem_budget(*, template_method: str, template_n: int, n_uncertain: int, n_design_freqs: int,
                         phase_step_deg: float, n_verify_random: int, n_verify_freqs: int,
                         n_starts: int | None) -> int:
    """Check the template, verification and tuning sizes of a QFT problem; returns the number
    of template plants. A refusal names the key whose value (against its default) makes the
    estimate too large."""
    from qftjax.config.validate import TemplateConfig, VerificationConfig
    n_tpl = sample_count(template_method, template_n, n_uncertain) + 1      # + nominal
    tpl_growth = n_tpl / (sample_count(template_method, TemplateConfig.n, n_uncertain) + 1)
    n_phase = max(1, int(round(360.0 / phase_step_deg)))
    require_product_fits([("template.n", template_n, tpl_growth),
                          ("design.phase_step_deg", phase_step_deg, n_phase / 360)],
                         f"a {template_method} template of {n_tpl:.3g} plants × {n_design_freqs} frequencies "
                         f"(× {n_phase} bound phases)",
                         float(n_tpl) * n_design_freqs * (COMPLEX_BYTES * TEMPLATE_ARRAYS + 8 * n_phase))
    v = VerificationConfig
    require_product_fits([("verification.n_random", n_verify_random, n_verify_random / v.n_random),
                          ("verification.n_frequencies", n_verify_freqs, n_verify_freqs / v.n_frequencies)],
                         f"verifying {n_verify_random + n_tpl:.3g} plants × {n_verify_freqs:.3g} frequencies",
                         float(n_verify_random + n_tpl) * n_verify_freqs * COMPLEX_BYTES * VERIFY_ARRAYS)
    if n_starts is not None:
        require_product_fits([("design.tune.n_starts", n_starts, n_starts / DEFAULT_STARTS),
                              ("template.n", template_n, tpl_growth)],
                             f"{n_starts:.3g} tuning starts × {n_tpl:.3g} template plants × "
                             f"{n_design_freqs} frequencies",
                             float(n_starts) * n_tpl * n_design_freqs * COMPLEX_BYTES * TUNE_ARRAYS)
    return n_tpl
