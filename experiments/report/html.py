"""``report.html``: one self-contained page (inline CSS, plots as base64 data URIs, a
Content-Security-Policy that forbids every network fetch), readable offline in any browser."""
from __future__ import annotations

import base64
import html
import json
from pathlib import Path

from experiments.report.failures import section_status

# (section title, [(stage dir, file, caption)]) in reading order; missing files are listed as such
FIGURES = [
    ("QFT design: Nichols chart, bounds, envelopes", [
        ("design", "nichols.png", "Templates, composite bounds and the nominal loop (before / after the QFT tuner)"),
        ("tune", "nichols_before_after.png", "Nominal loop before and after joint tuning through the simulator"),
        ("design", "bode_envelopes.png", "Closed-loop magnitude envelopes over the template plants vs TU/TL"),
        ("design", "step_envelope.png", "Step responses of the template plants inside the TU/TL step envelope"),
    ]),
    ("Joint tuning", [
        ("tune", "loss_curves.png", "Training and validation loss"),
        ("tune", "membership_functions.png", "Fuzzy membership functions before / after tuning"),
        ("tune", "control_surfaces.png", "Fuzzy control surfaces before / after tuning"),
    ]),
    ("Gimbal steps", [("simulate_step", "gimbal_attitude.png", "Attitude steps on the gimbal, both stacks")]),
    ("Hanging mass", [
        ("simulate_disturbance", "gimbal_attitude.png", "Hanging mass on the gimbal: attitude and setpoint"),
        ("simulate_disturbance", "hover_attitude.png", "Hanging mass in hover: attitude and setpoint"),
        ("certify", "worst_cases_hanging_mass.png", "The certificate's worst hanging-mass samples"),
    ]),
    ("Square mission in wind", [
        ("simulate_square", "*_trajectory_xy.png", "Trajectories from above (true position; dotted: estimate)"),
        ("simulate_square", "*_deviation.png", "Attitude and position deviations over time"),
        ("simulate_square", "monte_carlo_distributions.png", "Monte Carlo distributions of the per-axis AAD"),
    ]),
    ("Hover in wind", [("simulate_hover", "*_position.png", "Position hold in wind")]),
    ("Certificate", [
        ("certify", "histograms.png", "Monte Carlo metrics on fresh samples (red: threshold)"),
        ("certify", "failures_scatter.png", "Failing samples in parameter space"),
    ]),
]

CSP = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'; "
       "base-uri 'none'; form-action 'none'")

STYLE = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.8em}
table{border-collapse:collapse;margin:.6em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}.recon{background:#fff4d6;border:1px solid #e0b84c;
padding:.5em .8em;margin:1em 0}.ok{color:#176b1a;font-weight:600}.bad{color:#a31515;font-weight:600}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{font-size:.9em;color:#555}
.missing{color:#888;font-style:italic}.failed{background:#fde8e8;border:2px solid #a31515;
padding:.6em .9em;margin:1em 0;color:#7a0f0f}p.failed{font-style:normal}code,pre{font-size:.85em;background:#f6f6f6}pre{padding:.6em;overflow:auto}
"""

# marks the page once loaded: data-images="decoded/total", so a headless browser can check it
SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; }
  document.body.setAttribute('data-images', ok + '/' + imgs.length);
  var res = performance.getEntriesByType('resource'), ext = 0;
  for (var j = 0; j < res.length; j++) { if (res[j].name.indexOf('data:') !== 0) ext++; }
  document.body.setAttribute('data-requests', String(ext));
  document.body.setAttribute('data-loaded', '1');
});
"""


def _e(x) -> str:
    return html.escape(str(x))


def _num(v, digits=3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return f"{v:.{digits}g}" if abs(v) < 1e4 else f"{v:.4g}"
    return _e(v)


def _verdict(ok) -> str:
    if ok is None:
        return '<span class="missing">n/a</span>'
    return '<span class="ok">PASSED</span>' if ok else '<span class="bad">FAILED</span>'


def _img(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{_e(path.name)}" src="data:image/png;base64,{data}">'


def _figures(run_dir: Path, stages: dict) -> tuple[str, list[str]]:
    parts, used = [], []
    for title, figs in FIGURES:
        sec = [f"<h2>{_e(title)}</h2>"]
        for stage, pattern, caption in figs:
            files = sorted((run_dir / stage).glob(pattern)) if (run_dir / stage).is_dir() else []
            if not files:
                status = section_status(stages, stage)
                if status == "not run":
                    sec.append(f'<p class="missing">{_e(caption)}: not produced in this run ({_e(stage)}/{_e(pattern)})</p>')
                else:
                    sec.append(f'<p class="failed">{_e(caption)}: {_e(status)}</p>')
                continue
            for f in files:
                used.append(f"{stage}/{f.name}")
                sec.append(f"<figure>{_img(f)}<figcaption>{_e(caption)} — <code>{_e(stage)}/{_e(f.name)}</code>"
                           "</figcaption></figure>")
        parts.append("\n".join(sec))
    return "\n".join(parts), used


def _missing(title: str, rep: dict, stage: str) -> str:
    """A section with no result: 'failed'/'skipped' (with why) when its stage did not complete."""
    status = section_status(rep.get("stages"), stage)
    return f"<h2>{_e(title)}</h2><p class={'missing' if status == 'not run' else 'failed'}>{_e(status)}</p>"


def _comparison(rep: dict) -> str:
    pc = rep["paper_comparison"]
    if pc["position_aad_m"]["qft"] is None and pc["attitude_aad_deg"]["qft"] is None:
        return _missing("Against the paper", rep, "simulate_square")
    rows = []
    est = pc["position_aad_m"].get("measure") == "estimate"
    for key, label in (("attitude_aad_deg", "attitude AAD (deg)"),
                       ("position_aad_m", "position AAD (m), navigation estimate vs target (flight-log measure)"
                        if est else "position AAD (m)")):
        b = pc[key]
        rows.append(f'<tr><td class="l">{_e(label)}</td><td>{_num(b["qft"])}</td><td>{_num(b["arducopter"])}</td>'
                    f'<td>{_num(b["paper_qft"])}</td><td>{_num(b["paper_arducopter"])}</td></tr>')
    if est:
        for sub, label in (("true_position", "position AAD (m), true position vs target"),
                           ("navigation_floor", "navigation floor (m), |estimate - true position|")):
            b = pc["position_aad_m"].get(sub) or {}
            rows.append(f'<tr><td class="l">{_e(label)}</td><td>{_num(b.get("qft"))}</td>'
                        f'<td>{_num(b.get("arducopter"))}</td><td>–</td><td>–</td></tr>')
    axes = []
    for key, unit in (("attitude_aad_deg", "deg"), ("position_aad_m", "m")):
        for st in ("qft", "arducopter"):
            pa = pc[key]["per_axis"].get(st)
            if pa:
                axes.append(f'<tr><td class="l">{_e(key)} {st}</td>' + "".join(
                    f"<td>{_e(a)} {_num(v)} {unit}</td>" for a, v in pa.items()) + "</tr>")
    red, pred = rep.get("position_reduction_percent"), rep.get("paper_position_reduction_percent")
    return (
        "<h2>Against the paper</h2>"
        "<table><tr><th class=l>quantity</th><th>QFT-fuzzy (this run)</th><th>ArduCopter (this run)</th>"
        "<th>QFT-fuzzy (paper, flight)</th><th>ArduCopter (paper, flight)</th></tr>" + "".join(rows) + "</table>"
        f"<p>Position AAD reduction vs ArduCopter: this run <b>{_num(red)} %</b>, paper {_num(pred)} % "
        "(flight data). Ours are simulations of the [RECON] configuration; the paper's are flight data "
        "(per-axis tables lost in our copy).</p>"
        "<p>Per axis (this run):</p><table>" + "".join(axes) + "</table>"
        f"<p class=missing>{_e(pc['definitions']['position_aad_m'])}; {_e(pc['definitions']['attitude_aad_deg'])}; "
        f"flights per stack: {_num(pc.get('flights_per_stack'))}.</p>")


def _disturbance(rep: dict) -> str:
    d = rep["disturbance"]
    if not d["cases"]:
        return _missing("Hanging-mass disturbance", rep, "simulate_disturbance")
    rows = []
    for case, stacks in d["cases"].items():
        for st, m in stacks.items():
            rows.append(f'<tr><td class="l">{_e(case)}</td><td class="l">{_e(st)}</td><td>{_num(m["peak_deg"])}</td>'
                        f'<td>{_num(m["recovery_s"])}</td><td>{_num(m["recovery_max_s"])}</td></tr>')
    return ("<h2>Hanging-mass disturbance</h2><table><tr><th class=l>case</th><th class=l>stack</th>"
            "<th>peak (deg)</th><th>recovery mean (s)</th><th>recovery max (s)</th></tr>" + "".join(rows) +
            f"</table><p>Paper: ≈ {_num(d['paper_peak_deg'])}° peak, attenuated in ≈ {_num(d['paper_recovery_s'])} s "
            f"(flight data). {_e(d['definition'])}.</p>")


def _design(rep: dict) -> str:
    d = rep["design"]
    if d["passed"] is None and not d["controller"]:
        return _missing("Design and verification", rep, "design" if section_status(
            rep.get("stages"), "design") != "not run" else "verify")

    def tf(t):
        return "n/a" if not t else f"num {_e(t['num'])} / den {_e(t['den'])}"
    return ("<h2>Design and verification</h2><table>"
            f'<tr><td class="l">classical verifier (design stage)</td><td class="l">{_verdict(d["passed"])}</td></tr>'
            f'<tr><td class="l">controller C(s)</td><td class="l">{tf(d["controller"])}</td></tr>'
            f'<tr><td class="l">prefilter F(s)</td><td class="l">{tf(d["prefilter"])}</td></tr>'
            f'<tr><td class="l">high-frequency gain</td><td class="l">{_num(d["hf_gain"])}</td></tr>'
            f'<tr><td class="l">joint tuning re-verified</td><td class="l">{_verdict(d["joint_tuning_verification_passed"])}</td></tr>'
            f'<tr><td class="l">flown design</td><td class="l">{_e(d["flown"])}: {tf(d["flown_controller"])}</td></tr>'
            f'<tr><td class="l">exports</td><td class="l">{_e(", ".join(d.get("exports") or []) or "none")}</td></tr>'
            "</table>")


def _tuning(rep: dict) -> str:
    t = rep.get("tuning")
    if not t or not t.get("test"):
        return _missing("Joint tuning (test flights)", rep, "tune")
    rows = []
    for name, m in t["test"].items():
        if isinstance(m, dict):
            rows.append(f'<tr><td class="l">{_e(name)}</td><td>{_num(m.get("position_aad_est_m"))}</td>'
                        f'<td>{_num(m.get("position_aad_m"))}</td><td>{_num(m.get("navigation_error_m"))}</td>'
                        f'<td>{_num(m.get("attitude_aad_deg"))}</td><td>{_num(m.get("hanging_mass_peak_deg"))}</td>'
                        f'<td>{_num(m.get("attenuation_time_s"))}</td></tr>')
    req = t.get("requirements") or {}
    reqs = "".join(f'<tr><td class="l">{_e(k)}</td><td class="l">{_num(v)}</td></tr>' for k, v in req.items())
    return ("<h2>Joint tuning (held-out test flights)</h2><table><tr><th class=l>stack</th>"
            "<th>position AAD, estimate vs target (m; flight-log measure)</th><th>position AAD, true (m)</th>"
            "<th>navigation floor |estimate − true| (m)</th>"
            "<th>attitude AAD (deg)</th><th>hanging-mass peak (deg)</th><th>recovery (s)</th></tr>"
            + "".join(rows) + "</table>"
            f"<p>seeds: {_e(json.dumps(t.get('seeds')))}</p><table>" + reqs + "</table>")


def _certificate(rep: dict) -> str:
    c = rep.get("certificate")
    if not c:
        return _missing("Certificate", rep, "certify")
    fails = "".join(f'<tr><td class="l">{_e(k)}</td><td>{_num(v)}</td></tr>'
                    for k, v in (c.get("failures_per_requirement") or {}).items())
    return ("<h2>Monte Carlo certificate</h2>"
            f"<p>{'<span class=ok>CERTIFIED</span>' if c['certified'] else '<span class=bad>NOT certified</span>'}: "
            f"{_e(c.get('statement'))}</p><table><tr><th class=l>requirement</th><th>failures</th></tr>{fails}</table>")


def _stages(rep: dict) -> str:
    rows = "".join(f'<tr><td class="l">{_e(n)}</td><td class="l">{_e(s.get("status"))}</td>'
                   f'<td>{_num(s.get("wall_time_s"))}</td><td class="l">{_e(s.get("error") or s.get("note") or "")}</td></tr>'
                   for n, s in (rep.get("stages") or {}).items())
    return ("<h2>Stages</h2><table><tr><th class=l>stage</th><th class=l>status</th><th>wall time (s)</th>"
            f"<th class=l>note</th></tr>{rows}</table>")


def render(rep: dict, run_dir: Path) -> tuple[str, list[str]]:
    figs, used = _figures(run_dir, rep.get("stages") or {})
    cfg = rep["config"]
    banner = (f'<div class="recon"><b>Reconstruction.</b> {_e(cfg["note"])}.'
              + (" <b>--quick run</b>: small sample counts, a smoke test, not a result." if cfg.get("quick") else "")
              + "</div>")
    prov = _e(json.dumps(rep.get("provenance"), indent=1))
    failure = rep.get("failure")
    body = "\n".join([
        *([f'<div class="failed" id="failure"><b>{_e(failure)}</b></div>'] if failure else []),
        f"<h1>{_e(rep['title'])}</h1>",
        f"<p>config <code>{_e(cfg['source'])}</code> (SHA-256 <code>{_e(cfg['sha256'][:16])}</code>)</p>",
        banner, f"<p><b>{_e(rep.get('headline', ''))}</b></p>",
        _comparison(rep), _disturbance(rep), _design(rep), _tuning(rep), _certificate(rep), figs, _stages(rep),
        f"<h2>Provenance</h2><pre>{prov}</pre>"])
    page = ("<!DOCTYPE html>\n<html lang=en><head><meta charset=utf-8>"
            f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
            '<meta name=viewport content="width=device-width, initial-scale=1">'
            f"<title>{'FAILED: ' if failure else ''}{_e(rep['title'])}</title><style>{STYLE}</style><script>{SCRIPT}</script></head>"
            f"<body>\n{body}\n</body></html>\n")
    return page, used


def write_html(rep: dict, run_dir: Path, path: Path) -> list[str]:
    """Write the page; returns the figures embedded (``stage/file``)."""
    page, used = render(rep, Path(run_dir))
    Path(path).write_text(page, encoding="utf-8")
    return used
