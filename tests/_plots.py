"""Plot checks for the tests: a written PNG, read back, is a drawn figure (not blank, with data
drawn in colour, not only the black and grey of axes and text), and the matplotlib Figures a
command saved in this process (captured at ``Figure.savefig``) so that their axes and plotted
data can be compared with the numbers the command wrote."""
from __future__ import annotations

from pathlib import Path

import numpy as np

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_stats(path) -> dict:
    """Pixel statistics of a PNG: size, grey-level spread, distinct colours, and the fraction of
    coloured pixels (max - min of R, G, B above 0.25: data in a colour map or colour cycle)."""
    import matplotlib.image as mpimg
    rgb = np.asarray(mpimg.imread(str(path)), float)[..., :3]
    q = np.round(rgb * 255).astype(np.uint8).reshape(-1, 3)
    return {"height": rgb.shape[0], "width": rgb.shape[1], "std": float(np.std(rgb)),
            "n_colours": int(len(np.unique(q, axis=0))),
            "coloured_fraction": float(np.mean(rgb.max(-1) - rgb.min(-1) > 0.25))}


def assert_png_drawn(path, min_coloured_fraction: float = 1e-4, min_size: int = 200) -> dict:
    """``path`` is a PNG of at least ``min_size`` pixels a side that is not blank (spread in its
    pixels, many colours) and has coloured pixels (an empty set of axes has none; a single
    marker, e.g. a gimbal's trajectory seen from above, has ~4e-4 of a 450 x 450 image)."""
    path = Path(path)
    assert path.read_bytes()[:8] == PNG_MAGIC, f"{path.name}: not a PNG file"
    s = png_stats(path)
    assert s["height"] >= min_size and s["width"] >= min_size, (path.name, s)
    assert s["std"] > 0.02 and s["n_colours"] >= 16, f"{path.name}: a blank image {s}"
    assert s["coloured_fraction"] >= min_coloured_fraction, f"{path.name}: no data drawn in colour {s}"
    return s


def capture_saved_figures(monkeypatch) -> dict:
    """From now on (until the test ends), every ``Figure.savefig`` records the figure: returns
    the dict that maps each saved file's name to its Figure (the last one saved under a name)."""
    from matplotlib.figure import Figure
    saved: dict = {}
    real = Figure.savefig

    def spy(self, fname, *args, **kwargs):
        saved[Path(str(fname)).name] = self
        return real(self, fname, *args, **kwargs)
    monkeypatch.setattr(Figure, "savefig", spy)
    return saved


def line(ax, label: str | None = None, index: int | None = None):
    """The Line2D of ``ax`` with ``label`` (exactly one), or its ``index``-th line."""
    if label is not None:
        found = [ln for ln in ax.get_lines() if ln.get_label() == label]
        assert len(found) == 1, (label, [ln.get_label() for ln in ax.get_lines()])
        return found[0]
    return ax.get_lines()[index]
