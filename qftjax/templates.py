"""QFT templates: the plant set's frequency response at each design frequency."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qftjax import require_x64
from qftjax.errors import QFTInputError
from qftjax.plants import UncertainPlant

N_RADIUS_ANGLES = 16  # points on each unstructured-uncertainty circle


@dataclass(frozen=True)
class Template:
    """Template points ``points[k, i] = P_i(jω_k)``; column ``nominal_index`` is the nominal plant."""

    omegas: np.ndarray        # (K,) rad/s
    points: np.ndarray        # (K, N) complex
    nominal_index: int = 0

    @property
    def nominal(self) -> np.ndarray:
        return self.points[:, self.nominal_index]

    @property
    def relative(self) -> np.ndarray:
        """P_i / P_0: the template relative to the nominal plant (K, N)."""
        return self.points / self.nominal[:, None]

    def nichols(self) -> tuple[np.ndarray, np.ndarray]:
        """(phase_deg, magnitude_db), phases unwrapped continuously around the nominal."""
        rel = np.angle(self.relative)
        nom_phase = np.unwrap(np.angle(self.nominal))
        phase = np.degrees(nom_phase[:, None] + rel)
        return phase, 20.0 * np.log10(np.abs(self.points))

    def subset(self, idx) -> "Template":
        idx = np.asarray(idx)
        pts = self.points[:, idx]
        nom = int(np.flatnonzero(idx == self.nominal_index)[0]) if np.any(idx == self.nominal_index) else None
        if nom is None:
            pts = np.concatenate([self.nominal[:, None], pts], axis=1)
            nom = 0
        return Template(self.omegas, pts, nom)


def check_frequencies(omegas, field: str = "design.frequencies") -> np.ndarray:
    w = np.asarray(omegas, float).reshape(-1)
    if w.size == 0:
        raise QFTInputError(field, list(w), "give at least one frequency")
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise QFTInputError(field, w.tolist(), "frequencies must be finite and > 0 rad/s")
    return w


def compute_template(plant: UncertainPlant, samples: dict, omegas, nominal_index: int = 0) -> Template:
    """Template from parameter ``samples`` (nominal at ``nominal_index``) at ``omegas`` (rad/s).

    With an unstructured radius r(ω), each plant contributes the points P·(1 + r·e^{jθ}) on
    ``N_RADIUS_ANGLES`` angles as well.
    """
    require_x64("compute_template")
    w = check_frequencies(omegas)
    pts = np.asarray(plant.freqresp(samples, w)).T  # (K, N)
    if not np.all(np.isfinite(pts)):
        bad = int(np.argwhere(~np.isfinite(pts))[0][1])
        raise QFTInputError("plant", {k: float(np.asarray(v)[bad]) for k, v in samples.items()},
                            "the plant response is not finite there (a pole on the imaginary axis at a "
                            "design frequency?)")
    r = plant.radius_at(w)
    if np.any(r > 0):
        theta = np.exp(1j * np.linspace(0, 2 * np.pi, N_RADIUS_ANGLES, endpoint=False))
        disc = pts[:, :, None] * (1.0 + r[:, None, None] * theta[None, None, :])
        pts = np.concatenate([pts, disc.reshape(w.size, -1)], axis=1)
    return Template(w, pts, nominal_index)


def template_from_points(omegas, points, nominal_index: int = 0) -> Template:
    """Template from given responses (K, N) — e.g. measured frequency responses."""
    w = check_frequencies(omegas)
    p = np.asarray(points, complex)
    if p.ndim != 2 or p.shape[0] != w.size:
        raise QFTInputError("template.points", p.shape, f"shape (len(omegas)={w.size}, n_points)")
    if not np.all(np.isfinite(p)) or np.any(p == 0):
        raise QFTInputError("template.points", "non-finite or zero", "finite, nonzero responses")
    return Template(w, p, nominal_index)
