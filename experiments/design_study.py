"""The frequency-domain QFT design pipeline behind ``qftjax design``: templates → bounds →
(tuning, when the config asks) → classical verification → JSON + plots."""
from __future__ import annotations

import platform
import time
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

import qftjax
from qftjax import nichols
from qftjax.verify import dense_grid, verify
from qftjax.bounds import compute_bounds, phase_grid
from qftjax.config import ProblemConfig
from qftjax.errors import QFTInputError
from qftjax.linear.tf import TransferFunction
from qftjax.templates import compute_template
from qftjax.linear.timeresp import step_response

from experiments.output import provenance as run_provenance
from experiments.output import write_json


def provenance(cfg: ProblemConfig) -> dict:
    """What produced a result: config (name, source, hash), versions, and the [RECON] flag."""
    return {**run_provenance(cfg), "config_name": cfg.name, "config_source": cfg.source, "config_sha256": cfg.sha256,
            "qftjax_version": qftjax.__version__, "jax_version": jax.__version__, "numpy_version": np.__version__,
            "python": platform.python_version(), "reconstructed_values": cfg.contains_recon,
            "note": ("the config contains values tagged [RECON]: reconstructions, not the paper's numbers"
                     if cfg.contains_recon else "no values tagged [RECON] in the config")}


def tf_json(t: TransferFunction | None) -> dict | None:
    if t is None:
        return None
    from qftjax.linear.kernels import trim
    out = {"num": trim(np.asarray(t.num), np).tolist(), "den": trim(np.asarray(t.den), np).tolist()}
    if t.dt is not None:
        out["dt_s"] = t.dt
    return out


def discrete_parts(cfg: ProblemConfig, G: TransferFunction, F: TransferFunction | None) -> dict | None:
    loop = cfg.loop
    if loop is None:
        return None
    # the verifier's realisation and Tustin map (controller and prefilter through the loop's map)
    from qftjax.linear.realisation import sampled_controller, with_derivative_filter
    Gf = with_derivative_filter(G, loop.derivative_filter_hz, loop.filter_mode)
    Gd, Fd = sampled_controller(G, loop, F)
    as_tf = lambda t: None if t is None else TransferFunction(t.num, t.den, 0.0, t.dt)
    return {**loop.to_json(), "method": "tustin",
            "controller_filtered_continuous": tf_json(TransferFunction(Gf.num, Gf.den)),
            "controller": tf_json(as_tf(Gd)), "prefilter": tf_json(as_tf(Fd))}


def run_design(cfg: ProblemConfig, out: Path, svg: bool = False, progress: bool = True, verify_design: bool = True,
               checkpoint: Path | None = None) -> dict:
    """Run the whole frequency-domain design into directory ``out`` (must exist, empty).
    ``verify_design=False`` stops before the classical verification (``qftjax run`` verifies in a
    stage of its own, :func:`verify_into`); ``passed`` is then None. ``checkpoint``: the tuner's
    per-round state file (an interrupted design resumes from it)."""
    t0 = time.perf_counter()
    steps = tqdm(total=5, desc="design", disable=not progress, unit="step")
    samples = cfg.template_samples()
    template = compute_template(cfg.plant, samples, cfg.frequencies_rad_s)
    steps.set_postfix_str("bounds")
    steps.update()
    specs = list(cfg.specs)
    bounds = compute_bounds(template, specs, phase_grid(cfg.phase_step_deg))
    infeasible = [b for b in bounds.infeasible() if b["all_phases_empty"]]
    steps.update()
    tune_info = None
    G, F = cfg.controller, cfg.prefilter
    if cfg.tune is not None:
        steps.set_postfix_str("tuning")
        try:
            from optimize.qft_tuner import tune_from_config
        except ImportError as exc:
            raise QFTInputError("design.tune", cfg.tune, f"the tuner is not available ({exc})") from None
        result = tune_from_config(cfg, progress=progress, checkpoint=checkpoint)
        tune_info = result.to_json()
        G, F = result.controller, result.prefilter
    steps.update()
    steps.set_postfix_str("verification")
    G_initial = cfg.controller
    if G_initial is None and cfg.tune is not None:
        G_initial = result.initial_controller
    vj = verify_into(cfg, G, F, out, samples, write=False) if verify_design else None
    steps.update()
    steps.set_postfix_str("plots")
    prov = provenance(cfg)
    plots = write_plots(cfg, template, bounds, G, F, G_initial, samples, out, svg, prov["reconstructed_values"])
    steps.update()
    steps.close()
    design = {
        "name": cfg.name, "passed": None if vj is None else vj["passed"],
        "controller": tf_json(G), "prefilter": tf_json(F),
        "controller_hf_gain": float(tf_json(G)["num"][0] / tf_json(G)["den"][0]),
        "controller_relative_degree": int(np.subtract(*G.degrees()[::-1])),
        "discrete": discrete_parts(cfg, G, F),
        "design_frequencies_rad_s": cfg.frequencies_rad_s.tolist(),
        "n_template_points": int(template.points.shape[1]),
        "infeasible_frequencies": infeasible,
        "tuning": tune_info,
        "plots": plots,
        "wall_time_s": time.perf_counter() - t0,
        "provenance": prov,
    }
    if tune_info is not None:
        design["hf_gain"] = design["controller_hf_gain"]
    if vj is not None:
        design["exports"] = write_exports(cfg, G, F, out, vj, prov)
        write_json(out / "verification.json", {**vj, "provenance": prov})
    write_json(out / "design.json", design)
    write_json(out / "bounds.json", {**bounds.to_json(), "provenance": prov})
    return design


def verify_into(cfg: ProblemConfig, G: TransferFunction, F: TransferFunction | None, out: Path,
                samples: dict | None = None, write: bool = True) -> dict:
    """The classical verification of controller ``G`` and prefilter ``F`` on ``cfg`` (dense grid
    over the template and fresh plants, stability, margins, step envelope, the sampled loop);
    with ``write``: ``verification.json`` and, when it passes, the SOS JSON and C header in ``out``."""
    samples = cfg.template_samples() if samples is None else samples
    ver = verify(cfg.plant, G, F, list(cfg.specs), template_samples=samples, design_omegas=cfg.frequencies_rad_s,
                 n_random=cfg.verification.n_random, seed=cfg.verification.seed,
                 n_freq=cfg.verification.n_frequencies, step_time_s=cfg.verification.step_time_s,
                 loop=cfg.loop, step_envelope=cfg.verification.step_envelope,
                 nyquist_cross_check=cfg.verification.nyquist_cross_check)
    vj = ver.to_json()
    if write:
        prov = provenance(cfg)
        vj["exports"] = write_exports(cfg, G, F, out, vj, prov)
        write_json(out / "verification.json", {**vj, "provenance": prov})
    return vj


def write_exports(cfg: ProblemConfig, G, F, out: Path, vj: dict, prov: dict) -> list[str]:
    """The flown controller as second-order sections (JSON) and a C header, for a verified design
    with a sampled loop; [] otherwise."""
    if cfg.loop is None or not vj["passed"]:
        return []
    from optimize.export import export_c_header, export_json

    write_json(out / "controller_sos.json", export_json(G, F, cfg.loop, meta=prov))
    (out / "qft_controller.h").write_text(export_c_header(G, F, cfg.loop))
    return ["controller_sos.json", "qft_controller.h"]


def write_plots(cfg, template, bounds, G, F, G_initial, samples, out: Path, svg: bool, recon: bool) -> list[str]:
    files = []
    wloop = np.logspace(np.log10(cfg.frequencies_rad_s.min()) - 1, np.log10(cfg.frequencies_rad_s.max()) + 1, 600)
    from qftjax.linear.freqresp import freqresp_np, series, unity_feedback
    from qftjax.verify import plant_coeffs_np
    P = plant_coeffs_np(cfg.plant, samples)
    P0w = freqresp_np(P, wloop)[0]          # samples[0] is the nominal plant
    loops = {}
    tuned = G_initial is not None and G_initial is not G
    if tuned:
        loops["initial L0 (before tuning)"] = (wloop, freqresp_np(G_initial, wloop) * P0w)
    loops["tuned L0" if tuned else "nominal L0"] = (wloop, freqresp_np(G, wloop) * P0w)
    fig = nichols.nichols_chart(bounds, template, loops, f"{cfg.name}: templates, bounds, nominal loop", recon=recon)
    files += nichols.save(fig, out / "nichols", svg)
    fig = nichols.nichols_chart(bounds, None, {}, f"{cfg.name}: composite bounds", recon=recon)
    files += nichols.save(fig, out / "bounds", svg)
    w = dense_grid(cfg.frequencies_rad_s, 300)
    L = freqresp_np(G, w)[None] * freqresp_np(P, w)
    T = L / (1 + L)
    tracking = [s for s in cfg.specs if s.kind == "tracking"]
    up = lo = None
    if tracking:
        up, lo = freqresp_np(tracking[0].upper, w), freqresp_np(tracking[0].lower, w)
    curves = {"|T| without prefilter": T}
    if F is not None:
        curves["|F T| with prefilter"] = freqresp_np(F, w)[None] * T
    fig = nichols.bode_envelopes(w, curves, up, lo, f"{cfg.name}: closed-loop magnitude envelopes", recon=recon)
    files += nichols.save(fig, out / "bode_envelopes", svg)
    if F is not None and tracking:
        horizon = cfg.verification.step_time_s or 3.0
        from qftjax.linear.margins import as_np
        t, y = step_response(series(as_np(F), unity_feedback(series(as_np(G), P))), horizon, 601)
        _, yu = step_response(tracking[0].upper, horizon, 601)
        _, yl = step_response(tracking[0].lower, horizon, 601)
        fig = nichols.step_envelope(t, y, yu, yl, f"{cfg.name}: step responses (template plants)", recon=recon)
        files += nichols.save(fig, out / "step_envelope", svg)
    return [Path(f).name for f in files]
