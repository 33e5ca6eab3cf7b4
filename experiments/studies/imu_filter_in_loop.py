"""What if the IMU's gyro filter sat in the QFT roll/pitch loop's feedback path?

The flown QFT loop reads the attitude estimate, which ArduPilot's EKF3 integrates from the IMU's
unfiltered delta angles, so the verified ``[loop]`` has no IMU filter (sims/controllers/
qft_attitude.py). This study measures what the 20 Hz two-pole filter (INS_GYRO_FILTER,
``sims.sensors.lowpass2p_coeffs``) would do to a design's sampled loop if the attitude were
measured through it: L_H = G_d·P_zoh·z^-d·H(z). For every verification plant on the verifier's
dense grid: closed-loop stability (roots), the minimum phase margin, and each spec's worst margin
(dB, ≥ 0 = holds) with the true output (tracking F·G·P/(1+L_H), input disturbance P/(1+L_H),
output disturbance 1/(1+L_H), robust stability |L_H/(1+L_H)|), beside the same without H.

Usage: python -m experiments.studies.imu_filter_in_loop DESIGN_DIR [--config paper]
[--filter-hz 20]  (DESIGN_DIR: the output of ``qftjax design``, its design.json)
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _tf_response(num, den, z):
    return np.polyval(num, z) / np.polyval(den, z)


def loop_margins(G, F, P_num, P_den, specs, loop, w, H=None) -> dict:
    """Worst margins (dB) over plants of the sampled loop with an optional feedback filter
    ``H = (b, a)`` (z-domain, descending powers); P_num/P_den (n, ·) the ZOH plants."""
    from qftjax.linear.realisation import sampled_controller
    z = np.exp(1j * w * loop.dt)
    Gd, Fd = sampled_controller(G, loop, F)
    Gw = _tf_response(Gd.num, Gd.den, z)
    Fw = _tf_response(Fd.num, Fd.den, z)
    Hw = np.ones_like(z) if H is None else _tf_response(H[0], H[1], z)
    dly = z ** (-loop.computation_delay_samples)
    Pw = np.stack([_tf_response(n, d, z) for n, d in zip(P_num, P_den)])
    L = Gw[None] * Pw * dly[None] * Hw[None]
    S = 1.0 / (1.0 + L)
    db = lambda x: 20 * np.log10(np.abs(x))  # noqa: E731
    out = {}
    for spec in specs:
        m = spec.applies(w)
        if not np.any(m):
            continue
        if spec.kind == "tracking":
            T = Fw[None] * Gw[None] * Pw * dly[None] * S      # true output / reference
            up, lo = db(spec.upper.freqresp(w[m])), db(spec.lower.freqresp(w[m]))
            t = db(T[:, m])
            margin = np.minimum(up[None] - t, t - lo[None])
        else:
            bound = 20 * np.log10(spec.weight_at(w[m]))
            f = {"stability": L * S, "output_disturbance": S,
                 "input_disturbance": Pw * S}.get(spec.kind)
            if f is None:                                     # control effort: u/d = -G·H/(1+L)
                f = Gw[None] * Hw[None] * dly[None] * S
            margin = bound[None] - db(f[:, m])
        out[spec.name] = float(np.min(margin))
    # closed-loop stability from the characteristic polynomial, and phase margins
    hb, ha = (np.array([1.0]), np.array([1.0])) if H is None else H
    d = loop.computation_delay_samples
    n_unstable, pms = 0, []
    for pn, pd in zip(P_num, P_den):
        num = np.polymul(np.polymul(Gd.num, pn), hb)
        den = np.polymul(np.polymul(np.polymul(Gd.den, pd), ha), np.r_[1.0, np.zeros(d)])
        char = np.polyadd(den, num)
        n_unstable += int(np.max(np.abs(np.roots(char))) >= 1.0)
    for Lp in L:
        mag = np.abs(Lp)
        idx = np.flatnonzero(np.diff(np.sign(mag - 1.0)) != 0)
        if idx.size:
            pms.append(float(np.min(180.0 - np.abs(np.degrees(np.angle(Lp[idx]))))))
    return dict(worst_margin_db=out, n_unstable=n_unstable,
                min_phase_margin_deg=float(min(pms)) if pms else None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("design_dir")
    ap.add_argument("--config", default="paper")
    ap.add_argument("--filter-hz", type=float, default=20.0)
    a = ap.parse_args(argv)
    import scipy.signal

    from qftjax.linear import kernels as K
    from qftjax.linear.tf import TransferFunction
    from qftjax.verify import dense_grid, plant_coeffs_np, verification_samples
    from sims.sensors import lowpass2p_coeffs
    from sims.study import load_study
    study = load_study(a.config)
    prob, loop = study.problem, study.loop
    d = json.loads((Path(a.design_dir) / "design.json").read_text())
    G = TransferFunction(d["controller"]["num"], d["controller"]["den"])
    F = TransferFunction(d["prefilter"]["num"], d["prefilter"]["den"])
    v = prob.verification
    samples = verification_samples(prob.plant, prob.template_samples(), v.n_random, v.seed)
    P = plant_coeffs_np(prob.plant, samples)
    pn, pd = K.zoh(P.num, P.den, loop.dt, np)
    w = dense_grid(prob.frequencies_rad_s, v.n_frequencies, w_max=0.999 * loop.nyquist_rad_s)
    b, an = scipy.signal.butter(2, a.filter_hz, fs=loop.rate_hz)
    c = lowpass2p_coeffs(loop.rate_hz, a.filter_hz)          # the simulator's IMU filter
    res = dict(config=a.config, design=str(a.design_dir), filter_hz=a.filter_hz,
               n_plants=int(pn.shape[0]), n_frequencies=int(w.size),
               imu_filter_coefficients=dict(b=b.tolist(), a=an.tolist(), sims_sensors=str(c)),
               without_filter=loop_margins(G, F, pn, pd, prob.specs, loop, w),
               with_filter=loop_margins(G, F, pn, pd, prob.specs, loop, w, (b, an)))
    json.dump(res, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
