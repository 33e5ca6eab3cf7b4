"""Plots: Nichols chart with templates, bounds and the nominal loop; closed-loop Bode envelopes;
step-response envelopes. Every function returns a matplotlib Figure built without pyplot, so no
backend is chosen and no global state changes (``fig.savefig`` writes PNG/SVG headless)."""
from __future__ import annotations

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from qftjax.bounds import BIG_DB, Bounds
from qftjax.templates import Template

RECON_NOTE = "configuration contains reconstructed [RECON] values"


def _colors(n):
    cmap = matplotlib.colormaps["viridis"]
    return [cmap(i / max(n - 1, 1)) for i in range(n)]


def m_circles(ax, levels_db=(-6, -3, -1, 0, 1, 3, 6), phases_deg=None):
    """Closed-loop |T| contours (M-circles) in Nichols coordinates."""
    ph = np.linspace(-359.5, -0.5, 720) if phases_deg is None else phases_deg
    mg = np.linspace(-40, 40, 801)
    P, M = np.meshgrid(np.radians(ph), mg)
    L = 10 ** (M / 20) * np.exp(1j * P)
    T = 20 * np.log10(np.abs(L / (1 + L)))
    cs = ax.contour(np.degrees(P), M, T, levels=sorted(levels_db), colors="0.75", linewidths=0.6, linestyles=":")
    ax.clabel(cs, fmt="%g dB", fontsize=6)


def nichols_chart(bounds: Bounds | None, template: Template | None = None, loops: dict | None = None,
                  title: str = "Nichols chart", mag_range_db=(-60, 80), recon: bool = False):
    """Templates (at the design frequencies), composite bounds, nominal loop(s) and M-circles.

    ``loops`` maps a label to (w_rad_s, L0(jw)) — the design frequencies are marked on each.
    """
    fig = Figure(figsize=(9, 7))
    ax = fig.subplots()
    m_circles(ax)
    K = len(bounds.omegas) if bounds is not None else (len(template.omegas) if template is not None else 0)
    cols = _colors(K)
    if bounds is not None:
        lo, hi = bounds.composite_lo_db, bounds.composite_hi_db
        for k, w in enumerate(bounds.omegas):
            c = cols[k]
            l_ = np.where(np.abs(lo[k]) < BIG_DB, lo[k], np.nan)
            h_ = np.where(np.abs(hi[k]) < BIG_DB, hi[k], np.nan)
            ax.plot(bounds.phases_deg, l_, color=c, lw=1.4, label=f"B({w:g} rad/s)")
            ax.plot(bounds.phases_deg, h_, color=c, lw=1.4, ls="--")
            for s in range(bounds.band_lo_db.shape[0]):
                blo, bhi = bounds.band_lo_db[s, k], bounds.band_hi_db[s, k]
                has = bhi > blo
                if np.any(has):
                    ax.fill_between(bounds.phases_deg, np.where(has, np.maximum(blo, mag_range_db[0]), np.nan),
                                    np.where(has, np.minimum(bhi, mag_range_db[1]), np.nan), color=c, alpha=0.12,
                                    lw=0)
    if template is not None:
        ph, mg = template.nichols()
        for k, _w in enumerate(template.omegas):
            shift = 360.0 * np.floor((ph[k, template.nominal_index] + 360.0) / 360.0) if ph[k, 0] > 0 else 0.0
            ax.scatter(ph[k] - shift, mg[k], s=3, color=cols[k], alpha=0.4)
            ax.scatter(ph[k, template.nominal_index] - shift, mg[k, template.nominal_index], marker="x",
                       color="k", s=20, zorder=5)
    for label, (w, L) in (loops or {}).items():
        ph = np.degrees(np.unwrap(np.angle(L)))
        ph = ph - 360.0 * np.ceil(ph.max() / 360.0) if ph.max() > 0 else ph
        line, = ax.plot(ph, 20 * np.log10(np.abs(L)), lw=2, label=label)
        if bounds is not None:
            for k, wk in enumerate(bounds.omegas):
                j = np.argmin(np.abs(np.log(w / wk)))
                ax.plot(ph[j], 20 * np.log10(np.abs(L[j])), "o", color=cols[k], mec=line.get_color(), ms=6)
    ax.set_xlim(-360, 0)
    ax.set_ylim(*mag_range_db)
    ax.set_xticks(np.arange(-360, 1, 45))
    ax.set_xlabel("open-loop phase (deg)")
    ax.set_ylabel("open-loop magnitude (dB)")
    ax.set_title(title + ("\n" + RECON_NOTE if recon else ""), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", ncol=2)
    fig.tight_layout()
    return fig


def bode_envelopes(w, curves: dict, upper=None, lower=None, title: str = "Closed-loop magnitude", recon=False):
    """Min/max envelopes over plants of |X(jw)| for each labelled (n_plants, n_w) array."""
    fig = Figure(figsize=(8, 5))
    ax = fig.subplots()
    for label, X in curves.items():
        mag = 20 * np.log10(np.abs(X))
        ax.fill_between(w, mag.min(0), mag.max(0), alpha=0.3, label=f"{label} (all plants)")
    if upper is not None:
        ax.semilogx(w, 20 * np.log10(np.abs(upper)), "k--", label="TU")
    if lower is not None:
        ax.semilogx(w, 20 * np.log10(np.abs(lower)), "k:", label="TL")
    ax.set_xscale("log")
    ax.set_ylim(-80, 20)
    ax.set_xlabel("frequency (rad/s)")
    ax.set_ylabel("magnitude (dB)")
    ax.set_title(title + ("\n" + RECON_NOTE if recon else ""), fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def step_envelope(t, y, y_upper=None, y_lower=None, title: str = "Step responses", recon=False):
    """All plants' step responses (band and a few traces) against the TU/TL step envelope."""
    fig = Figure(figsize=(8, 5))
    ax = fig.subplots()
    ax.fill_between(t, y.min(0), y.max(0), alpha=0.35, label="all plants")
    for i in np.linspace(0, y.shape[0] - 1, min(8, y.shape[0])).astype(int):
        ax.plot(t, y[i], lw=0.5, color="C0", alpha=0.6)
    if y_upper is not None:
        ax.plot(t, y_upper, "k--", label="TU step")
    if y_lower is not None:
        ax.plot(t, y_lower, "k:", label="TL step")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("output")
    ax.set_title(title + ("\n" + RECON_NOTE if recon else ""), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def save(fig, path_stem, svg: bool = False) -> list[str]:
    out = [f"{path_stem}.png"]
    fig.savefig(out[0], dpi=110)
    if svg:
        out.append(f"{path_stem}.svg")
        fig.savefig(out[1])
    return out
