"""``qftjax retune``: a changed vehicle (or ArduPilot parameter file) becomes a new QFT problem,
tuned warm-started from a previous design, verified, exported and compared with the previous run.

The pieces, in order (every input is checked before any computation):

1. :func:`find_previous` reads the previous run directory (``qftjax run``, ``qftjax design`` or
   ``qftjax retune`` output): its design (``design/design.json`` or ``design.json``), its
   verification report, and its config (``RUN_DIR/config.toml`` when present, else the source
   recorded in ``summary.json`` / the design's provenance, a file path or ``shipped:NAME``).
2. :func:`apply_set` edits the parsed TOML (dotted keys, list indices as integers; values parsed
   as TOML), :func:`apply_param_file` points ``[arducopter] param_file`` at an ArduPilot
   ``.param`` file, :func:`warm_start` writes the previous controller/prefilter into ``[design]``
   (the tuner's reference design: one of its starts, see ``optimize.qft_tuner.reference_theta``).
3. :func:`dumps_toml` writes the new config text; ``sims.study.parse_study`` validates all of it.
4. ``experiments.design_study.run_design`` tunes and verifies (and exports the SOS JSON and C
   header when the design verifies); :func:`compare` diffs coefficients and key figures.

The QFT attitude plant is P(s) = 1/(I s^2 (tau_m s + 1)) with I = iyy (pitch) or ixx (roll):
the vehicle's mass does not enter it (it changes the simulator: hover thrust, the fuzzy z
universe, ArduCopter's hover throttle). A payload changes the QFT problem only through the
inertia you give it (``--set vehicle.iyy=...``); nothing here derives an inertia from a mass.
"""
from __future__ import annotations

import copy
import json
import re
import tomllib
from pathlib import Path

import numpy as np

from qftjax.config.toml_write import dumps, set_dotted
from qftjax.errors import QFTInputError, finite_number

DEFAULT_TUNE = {"integrators": 1, "real_zeros": 2}      # as `qftjax sweep`: the paper structure
FIGURE_KEYS = ("min_phase_margin_deg", "min_gain_margin_db", "min_disk_gain_margin_db",
               "min_disk_phase_margin_deg", "max_peak_T")


# ----------------------------------------------------------------------------- previous run
def _read_json(path: Path, what: str) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        raise QFTInputError("--from", str(path), f"a readable JSON file ({what})") from None
    if not isinstance(data, dict):
        raise QFTInputError("--from", str(path), f"a JSON object ({what})")
    return data


def _flown_design(design: dict, summary: dict, ver: dict | None) -> dict:
    """A run's latest verified design: the joint-tuned controller/prefilter when the run flew it
    (the verifier passed it in the tune stage), else the design stage's, with the verdict of the
    verify stage."""
    design = dict(design)
    if design.get("passed") is None and ver is not None:
        design["passed"] = bool(ver.get("passed"))
    tune = (summary.get("stages") or {}).get("tune") or {}
    if tune.get("flown") == "tuned" and isinstance(tune.get("controller"), dict):
        design.update(controller=tune["controller"], prefilter=tune.get("prefilter"), passed=True,
                      source="the run's joint-tuned design (tune stage, verified)")
        num, den = tune["controller"]["num"], tune["controller"]["den"]
        design["controller_hf_gain"] = float(num[0] / den[0])
    return design


def find_previous(run_dir: str) -> dict:
    """The previous run: {"dir", "kind", "design", "design_path", "verification", "config_text",
    "config_source", "config_sha256_recorded", "config_sha256_matches"}."""
    from qftjax.config import read_config_text, text_sha256
    from sims.study import STUDY_PRESETS
    d = Path(run_dir)
    if not d.is_dir():
        raise QFTInputError("--from", run_dir, "an existing output directory of qftjax run, design or retune")
    if (d / "retune.json").is_file():
        kind = "retune"
    elif (d / "summary.json").is_file():
        kind = "run"
    elif (d / "design.json").is_file():
        kind = "design"
    else:
        kind = None
    dpath = next((p for p in (d / "design" / "design.json", d / "design.json") if p.is_file()), None)
    if kind is None or dpath is None:
        raise QFTInputError("--from", run_dir, "a qftjax run output (summary.json + design/design.json), a qftjax "
                            "design output (design.json) or a qftjax retune output (retune.json)")
    design = _read_json(dpath, "a design.json written by qftjax design/run/retune")
    c = design.get("controller")
    if not (isinstance(c, dict) and isinstance(c.get("num"), list) and isinstance(c.get("den"), list)):
        raise QFTInputError("--from", str(dpath), "a design.json with a controller {num, den}")
    prov = design.get("provenance") or {}
    summary = _read_json(d / "summary.json", "qftjax run summary") if kind == "run" else {}
    recorded_sha = summary.get("config_sha256") or prov.get("config_sha256")
    if (d / "config.toml").is_file():                    # a copy saved with the run (retune writes one)
        text, source = read_config_text(str(d / "config.toml"), STUDY_PRESETS)
    else:
        src = summary.get("config") or prov.get("config_source")
        if not isinstance(src, str) or not src:
            raise QFTInputError("--from", run_dir, "a run that records its config (summary.json 'config' or "
                                "design.json provenance.config_source), or a copy as RUN_DIR/config.toml")
        if src.startswith("shipped:"):
            text, source = read_config_text(src.split(":", 1)[1], STUDY_PRESETS)
        else:
            p = Path(src)
            if not p.is_file() and not p.is_absolute() and (d / p).is_file():
                p = d / p
            if not p.is_file():
                raise QFTInputError("--from", run_dir, f"the run's config {src!r} no longer exists: copy the "
                                    "config the run used to RUN_DIR/config.toml")
            text, source = read_config_text(str(p), STUDY_PRESETS)
    vpath = next((p for p in (d / "verify" / "verification.json", dpath.parent / "verification.json")
                  if p.is_file()), None)                  # a run verifies in a stage of its own
    ver = _read_json(vpath, "verification report") if vpath is not None else None
    if kind == "run":
        design = _flown_design(design, summary, ver)
        if design.get("source"):
            ver = None          # the verify stage judged the design stage's design, not the tuned one
    sha = text_sha256(text)
    return {"dir": str(d), "kind": kind, "design": design, "design_path": str(dpath), "verification": ver,
            "config_text": text, "config_source": source, "config_sha256": sha,
            "config_sha256_recorded": recorded_sha,
            "config_sha256_matches": None if not recorded_sha else recorded_sha == sha}


# ----------------------------------------------------------------------------- config edits
def parse_set(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` → (dotted key, value); VALUE is read as a TOML value (number, bool, string,
    list, inline table), a bare word that is not one is taken as a string."""
    if "=" not in text:
        raise QFTInputError("--set", text, "KEY=VALUE (e.g. vehicle.mass=1.8, vehicle.iyy.range=[0.03, 0.04])")
    key, raw = (s.strip() for s in text.split("=", 1))
    if not key or not raw or any(not p for p in key.split(".")):
        raise QFTInputError("--set", text, "KEY=VALUE with a dotted KEY (e.g. vehicle.mass=1.8)")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_+\-./]*", raw) and raw.lower() not in ("nan", "inf"):
            value = raw
        else:
            raise QFTInputError(f"--set {key}", raw, "a TOML value: a number, true/false, a quoted "
                                "string, a list [a, b] or an inline table {nominal = 1.6, range = [1.5, 1.7]}") from None
    return key, value


def apply_set(raw: dict, key: str, value) -> dict:
    """Set dotted ``key`` in ``raw`` (:func:`qftjax.config.toml_write.set_dotted`). Returns the
    change record {key, previous, new, note}. Unknown keys are left to the config validation
    (which names them, with a did-you-mean)."""
    prev = set_dotted(raw, key, value, "--set")
    note = None
    if isinstance(prev, dict) and "nominal" in prev and not isinstance(value, dict):
        note = (f"replaced the uncertain {{nominal, range}} table by a fixed value; set "
                f"{key}.nominal (and {key}.range) to keep an uncertainty range")
    return {"key": key, "previous": prev, "new": value, **({"note": note} if note else {})}


def resolve_param_file(raw: dict, base_dir: Path | None) -> None:
    """Make a relative ``[arducopter] param_file`` absolute (as the loader resolves it: from the
    working directory; else next to the previous config), so the written config works anywhere."""
    ac = raw.get("arducopter")
    if not isinstance(ac, dict) or not isinstance(ac.get("param_file"), str):
        return
    p = Path(ac["param_file"])
    if p.is_absolute():
        return
    if p.is_file():
        ac["param_file"] = str(p.resolve())
    elif base_dir is not None and (base_dir / p).is_file():
        ac["param_file"] = str((base_dir / p).resolve())


def apply_param_file(raw: dict, path: str) -> dict:
    """``[arducopter] param_file`` = ``path`` (absolute); returns what the file changes."""
    from sims.controllers.ardu_params import ARDUCOPTER_DEFAULT, parse_param_text
    p = Path(path)
    if not p.is_file():
        raise QFTInputError("--param-file", path, "an existing ArduPilot .param file")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError):
        raise QFTInputError("--param-file", path, "a readable ArduPilot .param text file") from None
    known, unknown = parse_param_text(text, str(p))
    ac = raw.setdefault("arducopter", {})
    if not isinstance(ac, dict):
        raise QFTInputError("arducopter", ac, "a table")
    previous = ac.get("param_file")
    ac["param_file"] = str(p.resolve())
    vehicle_hints = sorted(n for n in unknown if n.startswith(("MOT_", "FRAME_", "INS_", "BATT_")))
    return {"path": str(p.resolve()), "previous_param_file": previous,
            "arducopter_parameters": {k: known[k] for k in sorted(known)},
            "changed_from_defaults": {k: {"default": getattr(ARDUCOPTER_DEFAULT, k), "file": known[k]}
                                      for k in sorted(known) if known[k] != getattr(ARDUCOPTER_DEFAULT, k)},
            "unknown_ignored": unknown,
            "qft_problem": "none: every parameter this model reads from a .param file is an ArduCopter "
                           "controller gain or limit (ATC_*, PSC_*, WPNAV_*, ANGLE_MAX) of the baseline stack; "
                           "no .param entry maps onto the [vehicle] (mass, inertia, motor lag) the QFT plant is "
                           "derived from, so the QFT design problem is unchanged by the file",
            "vehicle_like_parameters_not_mapped": vehicle_hints}


def warm_start(raw: dict, design: dict) -> dict:
    """The previous controller/prefilter as ``[design] controller/prefilter`` (the tuner's
    reference design); a ``[design.tune]`` table is added (the paper structure) if missing."""
    d = raw.setdefault("design", {})
    if not isinstance(d, dict):
        raise QFTInputError("design", d, "a table")
    before = {k: copy.deepcopy(d.get(k)) for k in ("controller", "prefilter")}
    tf = lambda t: {"num": [float(v) for v in t["num"]], "den": [float(v) for v in t["den"]]}  # noqa: E731
    d["controller"] = tf(design["controller"])
    if isinstance(design.get("prefilter"), dict):
        d["prefilter"] = tf(design["prefilter"])
    added = "tune" not in d
    if added:
        d["tune"] = dict(DEFAULT_TUNE)
    return {"replaced_design_controller": before["controller"], "replaced_design_prefilter": before["prefilter"],
            "added_default_tune": dict(DEFAULT_TUNE) if added else None}


def dumps_toml(raw: dict, header: str = "") -> str:
    """TOML text of ``raw`` (:func:`qftjax.config.toml_write.dumps`), checked to read back equal."""
    text = dumps(raw, header)
    if tomllib.loads(text) != raw:
        raise QFTInputError("--set", "(the edited config)", "values TOML can represent (the written file reads back different)")
    return text


# ----------------------------------------------------------------------------- comparisons
def qft_inputs(study, raw: dict) -> dict:
    """What defines the QFT design problem (the warm-start design excluded)."""
    from sims.study import SIM_SECTIONS, TOOL_SECTIONS
    from sims.vehicle.axis_model import AXIS_INERTIA
    sections = {k: copy.deepcopy(v) for k, v in raw.items() if k not in SIM_SECTIONS + TOOL_SECTIONS}
    sections.pop("name", None)
    sections.pop("description", None)
    if isinstance(sections.get("design"), dict):
        for k in ("controller", "prefilter"):
            sections["design"].pop(k, None)
    if "plant" not in raw:
        inertia = AXIS_INERTIA[study.axis]
        sections["plant (from [vehicle])"] = {n: [study.vehicle.box[n][0],
                                                  None if study.vehicle.box[n][1] is None else list(study.vehicle.box[n][1])]
                                              for n in (inertia, "tau_m")}
    return sections


def problem_change(prev_study, prev_raw, new_study, new_raw) -> dict:
    a, b = qft_inputs(prev_study, prev_raw), qft_inputs(new_study, new_raw)
    changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    veh = {}
    plant_names = set()
    if "plant" not in new_raw:
        from sims.vehicle.axis_model import AXIS_INERTIA
        plant_names = {AXIS_INERTIA[new_study.axis], "tau_m"}
    for n in sorted(set(prev_study.vehicle.box) | set(new_study.vehicle.box)):
        pa, pb = prev_study.vehicle.box.get(n), new_study.vehicle.box.get(n)
        if pa != pb:
            veh[n] = {"previous": {"nominal": pa[0], "range": None if pa[1] is None else list(pa[1])},
                      "new": {"nominal": pb[0], "range": None if pb[1] is None else list(pb[1])},
                      "enters_qft_plant": n in plant_names}
    note = None
    if not changed:
        note = ("the QFT attitude problem is unchanged: the changes affect only the simulator (the attitude plant "
                "1/(I s^2 (tau_m s + 1)) depends on the axis inertia and tau_m, not on mass or ArduCopter gains)")
    return {"qft_problem_changed": bool(changed), "changed_qft_inputs": changed, "vehicle_changes": veh,
            **({"note": note} if note else {})}


def _pad(a: list, n: int) -> list:
    return [0.0] * (n - len(a)) + [float(v) for v in a]


def coefficient_diff(prev: dict | None, new: dict | None) -> dict | None:
    """Per-coefficient (highest power first) previous/new/absolute/relative difference of a TF."""
    if prev is None or new is None:
        return None if prev is None and new is None else {"previous": prev, "new": new}
    out = {"previous": {"num": prev["num"], "den": prev["den"]}, "new": {"num": new["num"], "den": new["den"]}}
    for part in ("num", "den"):
        n = max(len(prev[part]), len(new[part]))
        pa, pb = _pad(prev[part], n), _pad(new[part], n)
        out[part] = [{"power": n - 1 - i, "previous": x, "new": y, "abs_diff": y - x,
                      "rel_diff": (y - x) / abs(x) if x != 0 else None} for i, (x, y) in enumerate(zip(pa, pb))]
        out[f"{part}_roots"] = {"previous": _roots(prev[part]), "new": _roots(new[part])}
    out["max_abs_diff"] = max(abs(c["abs_diff"]) for part in ("num", "den") for c in out[part])
    rel = [abs(c["rel_diff"]) for part in ("num", "den") for c in out[part] if c["rel_diff"] is not None]
    out["max_rel_diff"] = max(rel) if rel else None
    return out


def _roots(c: list) -> list:
    c = np.trim_zeros(np.asarray(c, float), "f")
    if len(c) < 2:
        return []
    r = np.roots(c)
    return [[float(z.real), float(z.imag)] for z in sorted(r, key=lambda z: (abs(z), z.imag))]


def key_figures(design: dict | None, ver: dict | None) -> dict:
    """HF gain, verdicts, worst spec margins, stability margins and crossover per loop."""
    out = {"controller_hf_gain": None if design is None else design.get("controller_hf_gain"),
           "verification_passed": None if ver is None else ver.get("passed")}
    if design is not None and design.get("controller_hf_gain") is None and design.get("controller"):
        c = design["controller"]
        out["controller_hf_gain"] = float(c["num"][0] / c["den"][0])
    if ver is None:
        return out
    for part in [ver] + ([ver["discrete"]] if ver.get("discrete") else []):
        name = "sampled" if part is not ver else "continuous"
        st = part.get("stability") or {}
        fig = {"passed": part.get("passed") if part is not ver else ver.get("passed_continuous", ver.get("passed")),
               **{k: st.get(k) for k in FIGURE_KEYS},
               "crossover_rad_s": st.get("crossover_rad_s"),
               "worst_spec_margin_db": {s["name"]: s.get("worst_margin_db") for s in part.get("specs", [])}}
        se = part.get("step_envelope")
        if se:
            fig["step_envelope_worst_margin"] = se.get("worst_margin")
        margins = [v for v in fig["worst_spec_margin_db"].values() if v is not None]
        fig["min_spec_margin_db"] = min(margins) if margins else None
        out[name] = fig
    return out


def _num(v):
    return v if finite_number(v) else None


def figures_diff(prev: dict, new: dict) -> dict:
    """previous/new/difference of every numeric key figure (nested by loop)."""
    out = {}
    for k in sorted(set(prev) | set(new)):
        a, b = prev.get(k), new.get(k)
        if isinstance(a, dict) or isinstance(b, dict):
            out[k] = figures_diff(a or {}, b or {})
        elif isinstance(a, list) or isinstance(b, list):
            out[k] = {"previous": a, "new": b}
        else:
            na, nb = _num(a), _num(b)
            out[k] = {"previous": a, "new": b,
                      **({"diff": nb - na} if na is not None and nb is not None else {})}
    return out


def warm_start_record(design_info: dict, fits_note: str | None) -> dict:
    """What the tuner did with the previous design (its reference start)."""
    t = design_info.get("tuning")
    if t is None:
        return {"used": False, "tuned": False, "note": fits_note}
    rounds = t.get("rounds") or []
    first = rounds[0] if rounds else {}
    ref = first.get("reference_start")
    best = [r.get("best_hf_gain") for r in rounds]
    won = None
    if ref is not None and ref.get("feasible") and first.get("best_hf_gain") is not None:
        won = bool(abs(ref["hf_gain"] - first["best_hf_gain"]) <= 1e-9 * max(1.0, abs(first["best_hf_gain"])))
    return {"used": ref is not None, "tuned": True,
            "reference_start_round1": ref,
            "reference_start_gave_best_round1": won,
            "n_starts": t.get("n_starts"), "n_rounds": len(rounds), "best_hf_gain_per_round": best,
            "tuning_wall_time_s": t.get("wall_time_s"), "search_time_s": t.get("search_time_s"),
            "status": t.get("status"),
            "note": (fits_note or "the previous controller/prefilter is the tuner's reference design: it replaces "
                     "the last of the n_starts classical starts (same batch size); reference_start_round1 is where "
                     "that start ended after the first solve (feasible: met every constraint)")
            if ref is not None else ("the previous controller does not fit the [design.tune] structure: "
                                     "tuned from the classical starts only")}
