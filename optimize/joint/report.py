"""Outputs of a joint tuning run: the tuned config as TOML (a ``[tuning]``-free copy of the
input with the tuned ``[design]`` controller/prefilter and ``[fuzzy.*]`` values), and plots
(loss curves, membership functions and control surfaces before and after)."""
from __future__ import annotations

import re

import jax
import numpy as np

from optimize.joint import params as pm
from qftjax.fuzzy import memberships


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float, np.floating)):
        return repr(float(v))
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return f'"{v}"'


_HEADER = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")


def _sections(lines):
    """[(name, start, end)]: each header line index and the end (exclusive) of its body."""
    heads = [(i, m.group(1)) for i, line in enumerate(lines) if (m := _HEADER.match(line))]
    out = []
    for j, (i, name) in enumerate(heads):
        out.append((name, i, heads[j + 1][0] if j + 1 < len(heads) else len(lines)))
    return out


def drop_section(text: str, name: str) -> str:
    """Remove table ``name`` and its sub-tables (``name.*``)."""
    lines = text.splitlines()
    keep = np.ones(len(lines), bool)
    for n, a, b in _sections(lines):
        if n == name or n.startswith(name + "."):
            keep[a:b] = False
    return "\n".join(line for line, k in zip(lines, keep) if k) + "\n"


def set_keys(text: str, section: str, values: dict, note: str = "") -> str:
    """Set ``key = value`` lines of ``[section]`` (replacing existing ones, adding missing ones
    after the last key; the section is appended when absent)."""
    lines = text.splitlines()
    sec = [s for s in _sections(lines) if s[0] == section]
    tag = f"  # {note}" if note else ""
    if not sec:
        lines += ["", f"[{section}]"] + [f"{k} = {_toml_value(v)}{tag}" for k, v in values.items()]
        return "\n".join(lines) + "\n"
    _, a, b = sec[0]
    todo = dict(values)
    last = a
    for i in range(a + 1, b):
        m = re.match(r"^\s*([A-Za-z0-9_]+)\s*=", lines[i])
        if m:
            last = i
            if m.group(1) in todo:
                lines[i] = f"{m.group(1)} = {_toml_value(todo.pop(m.group(1)))}{tag}"
    ins = [f"{k} = {_toml_value(v)}{tag}" for k, v in todo.items()]
    lines[last + 1:last + 1] = ins
    return "\n".join(lines) + "\n"


def tuned_toml(study, theta, template) -> str:
    """The tuned config text (validated by the caller with ``sims.study.parse_study``): the input
    text with its comments, the tuned values set in place; when the input's layout defeats the
    in-place edit (tables written inline), the parsed config with the values set, rewritten."""
    C, F = pm.design_values(theta, template)
    design = {"controller": {"num": C.num.tolist(), "den": C.den.tolist()},
              "prefilter": {"num": F.num.tolist(), "den": F.den.tolist()}}
    fuzzy = {a: pm.fuzzy_axis_values(theta, template, a, getattr(study.fuzzy, a)) for a in pm.AXES}
    text = drop_section(study.text, "tuning")
    for sub in ("design.controller", "design.prefilter"):   # written as [design] keys below
        text = drop_section(text, sub)
    text = set_keys(text, "design", design, "joint tuning (qftjax tune)")
    for a, vals in fuzzy.items():
        text = set_keys(text, f"fuzzy.{a}", vals, "joint tuning (qftjax tune)")
    import tomllib
    try:
        tomllib.loads(text)
        return text
    except tomllib.TOMLDecodeError:
        pass
    from qftjax.config.toml_write import dumps, provenance_header
    raw = tomllib.loads(study.text)
    raw.pop("tuning", None)
    raw.setdefault("design", {}).update(design)
    for a, vals in fuzzy.items():
        raw.setdefault("fuzzy", {}).setdefault(a, {}).update(_plain(vals))
    return dumps(raw, f"tuned by joint tuning (qftjax tune) from {study.source}\n" + provenance_header(study.text))


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


# ----------------------------------------------------------------------------- plots
def plot_losses(path, history, validation):
    from matplotlib.figure import Figure
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([h["step"] for h in history], [h["loss"] for h in history], label="training (flights)")
    ax.plot([v["step"] for v in validation], [v["loss"] for v in validation], "o-", label="validation")
    for v in validation:
        if not v["verified"]:
            ax.plot(v["step"], v["loss"], "rx", ms=10)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("symlog", linthresh=1e-2)
    ax.legend(loc="upper left")
    ax2 = ax.twinx()
    ax2.plot([h["step"] for h in history], [h["min_qft_margin_db"] for h in history], "g:", alpha=0.8,
             label="min QFT bound margin (dB, ≥ 0: inside)")
    ax2.axhline(0.0, color="g", lw=0.5)
    ax2.set_ylabel("min QFT bound margin (dB)")
    ax2.legend(loc="upper right")
    ax.grid(alpha=0.3)
    ax.set_title("joint tuning (x: validation iterate rejected by the verifier)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_memberships(path, before, after):
    """3×3 grid: axes x, y, z × (error, rate, output); dashed before, solid after (normalised)."""
    from matplotlib.figure import Figure
    fig = Figure(figsize=(12, 9))
    names = (("err_bp", "error (norm.)"), ("rate_bp", "rate (norm.)"), ("out_bp", "output (norm.)"))
    for i, a in enumerate(pm.AXES):
        for j, (k, lab) in enumerate(names):
            ax = fig.add_subplot(3, 3, 3 * i + j + 1)
            for ctrl, ls in ((getattr(before, a), "--"), (getattr(after, a), "-")):
                bp = np.asarray(getattr(ctrl, k), float)
                x = np.linspace(min(-1.5, bp[0] - 0.3), max(1.5, bp[-1] + 0.3), 400)
                mu = np.asarray(memberships(jax.numpy.asarray(bp), x))
                for m in range(5):
                    ax.plot(x, mu[:, m], ls, color=f"C{m}")
            ax.set_title(f"{a}: {lab}")
    fig.suptitle("membership functions (dashed: untuned, solid: tuned)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


_SURFACE = jax.jit(lambda c, e, r: jax.vmap(c.__call__)(e, r))   # one compile per axis structure


def plot_surfaces(path, before, after, ranges):
    """Control surfaces of x, y, z before and after, on the untuned input universes."""
    from matplotlib.figure import Figure
    fig = Figure(figsize=(12, 7))
    for i, a in enumerate(pm.AXES):
        re_, rr = ranges[a]
        e = np.linspace(-re_, re_, 41)
        r = np.linspace(-rr, rr, 41)
        E, R = np.meshgrid(e, r, indexing="ij")
        for j, (ctrl, lab) in enumerate(((getattr(before, a), "untuned"), (getattr(after, a), "tuned"))):
            out = np.asarray(_SURFACE(ctrl, E.ravel(), R.ravel())).reshape(E.shape)
            out = out * (180 / np.pi if a != "z" else 1.0)
            ax = fig.add_subplot(2, 3, 3 * j + i + 1)
            cs = ax.contourf(E, R, out, levels=21, cmap="viridis")
            fig.colorbar(cs, ax=ax,
                         label="u_x (deg)" if a == "x" else "u_y (deg; roll = -u_y)" if a == "y" else "thrust (N)")
            ax.set_xlabel("position error (m)")
            ax.set_ylabel("velocity error (m/s)")
            ax.set_title(f"{a} ({lab})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
