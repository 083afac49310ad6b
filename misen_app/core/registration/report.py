"""HTML registration reports a clinician can file: tables and bar charts (matplotlib, Agg backend,
embedded as base64 PNG so the report is one self-contained file). No patient identifiers are added;
the caller decides the title."""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
from pathlib import Path
from typing import Any, Mapping

import numpy as np

FRE_GREEN_MM = 2.0
FRE_AMBER_MM = 4.0


def _figure_png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def bar_chart(values: Mapping[str, float], title: str, ylabel: str = "mm", reference: Mapping[str, float] | None = None,
              reference_label: str = "predicted", color: str = "#3b75af", hline: float | None = None,
              hline_label: str | None = None):
    """A matplotlib Figure (Agg, no pyplot window) of per-marker values, like thesis Figures 22-25."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 3.0))
    ax = fig.add_subplot(111)
    keys = list(values)
    x = np.arange(len(keys))
    vals = np.array([np.nan if values[k] is None else float(values[k]) for k in keys])
    width = 0.38 if reference else 0.7
    ax.bar(x - (width / 2 if reference else 0), vals, width, color=color, label="measured" if reference else None)
    if reference:
        ref = np.array([float(reference.get(k, np.nan)) for k in keys])
        ax.bar(x + width / 2, ref, width, color="#bbbbbb", label=reference_label)
    if hline is not None and np.isfinite(hline):
        ax.axhline(hline, color="#c0392b", lw=1, ls="--", label=hline_label)
    ax.set_xticks(x, keys)
    ax.set_xlabel("marker")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if reference or hline_label:
        ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return fig


def histogram_chart(counts, edges, title: str, xlabel: str, vline: float | None = None, vline_label: str | None = None):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 2.8))
    ax = fig.add_subplot(111)
    edges = np.asarray(edges)
    ax.bar(edges[:-1], counts, np.diff(edges), align="edge", color="#7fa7cf", edgecolor="white")
    if vline is not None:
        ax.axvline(vline, color="#c0392b", ls="--", label=vline_label)
        ax.legend(fontsize=8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("count")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def _fre_class(v: float) -> str:
    if v is None or not np.isfinite(v):
        return ""
    return "ok" if v <= FRE_GREEN_MM else ("warn" if v <= FRE_AMBER_MM else "bad")


def _num(v: Any, nd: int = 2) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return "&ndash;"
    return "&ndash;" if not np.isfinite(f) else f"{f:.{nd}f}"


_CSS = """
body{font-family:Helvetica,Arial,sans-serif;margin:24px;color:#222;max-width:900px}
h1{font-size:20px}h2{font-size:16px;border-bottom:1px solid #ccc;padding-bottom:3px;margin-top:24px}
table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f0f0f0}td.id{text-align:left}.ok{background:#d9f2d9}.warn{background:#ffe8b3}.bad{background:#f8c9c4}
.warnings{color:#8a4b00}.small{font-size:11px;color:#666}img{max-width:100%}
"""


def _page(title: str, body: list[str]) -> str:
    stamp = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>" + html.escape(title) + "</title><style>"
            + _CSS + "</style></head><body><h1>" + html.escape(title) + "</h1>"
            + f"<p class='small'>MISEN Planner, generated {stamp}. Distances in mm. Frames: moving = image (CT, LPS), "
            "fixed = patient space.</p>" + "".join(body) + "</body></html>")


def _img(fig) -> str:
    return f"<img alt='chart' src='data:image/png;base64,{_figure_png(fig)}'/>"


def registration_report_html(analysis, title: str = "Registration report") -> str:
    """HTML for a :class:`misen_app.core.registration.analysis.RegistrationAnalysis`."""
    p = analysis.payload()
    r = analysis.result
    body = ["<h2>Summary</h2><table>"]
    rows = [("Fiducials", ", ".join(r.ids)), ("FRE mean / RMS", f"{_num(p['fre']['mean'])} / {_num(p['fre']['rms'])}"),
            ("Estimated FLE (RMS)", _num(p["fle_estimate"]))]
    if p["tre"]["per_target"]:
        t = p["tre"]
        rows.append(("TRE at targets mean (sd), range",
                     f"{_num(t['mean'])} ({_num(t['sd'])}), {_num(t['min'])}&ndash;{_num(t['max'])}"))
    for k, v in rows:
        body.append(f"<tr><th style='text-align:left'>{k}</th><td>{v}</td></tr>")
    body.append("</table>")
    if p["warnings"]:
        body.append("<div class='warnings'><b>Warnings</b><ul>" + "".join(
            f"<li>{html.escape(w)}</li>" for w in p["warnings"]) + "</ul></div>")
    body.append("<h2>Fiducials</h2><table><tr><th>id</th><th>weight</th><th>moving x,y,z</th><th>fixed x,y,z</th>"
                "<th>FRE</th><th>leave-one-out</th></tr>")
    for i, k in enumerate(r.ids):
        fre = float(r.fre_mm[i])
        mv = ", ".join(f"{c:.2f}" for c in r.moving_points[i])
        fx = ", ".join(f"{c:.2f}" for c in r.fixed_points[i])
        flag = " (outlier?)" if k in p["leave_one_out_outliers"] else ""
        body.append(f"<tr><td class='id'>{html.escape(k)}</td><td>{_num(r.weights[i])}</td><td>{mv}</td><td>{fx}</td>"
                    f"<td class='{_fre_class(fre)}'>{_num(fre, 3)}</td><td>{_num(p['leave_one_out'].get(k), 3)}{flag}</td></tr>")
    body.append("</table>")
    body.append(_img(bar_chart(p["fre"]["per_fiducial"], "FRE per fiducial", reference=p["leave_one_out"],
                               reference_label="leave-one-out")))
    if p["tre"]["per_target"]:
        body.append("<h2>Targets</h2><table><tr><th>id</th><th>TRE measured</th><th>TRE predicted (RMS)</th></tr>")
        for k, v in p["tre"]["per_target"].items():
            body.append(f"<tr><td class='id'>{html.escape(k)}</td><td>{_num(v, 3)}</td>"
                        f"<td>{_num(p['predicted_tre']['per_target'].get(k), 3)}</td></tr>")
        body.append("</table>")
        body.append(_img(bar_chart(p["tre"]["per_target"], "TRE per target", reference=p["predicted_tre"]["per_target"],
                                   reference_label="predicted (FLE from FRE)", color="#d9822b")))
    m = np.asarray(p["matrix"])
    body.append("<h2>Transform (moving &rarr; fixed)</h2><table>" + "".join(
        "<tr>" + "".join(f"<td>{c:.5f}</td>" for c in row) + "</tr>" for row in m) + "</table>")
    body.append("<p class='small'>FRE: residual at each fiducial after the least-squares rigid fit (thesis Eq. 3.8). "
                "FLE estimated from FRE by &lt;FRE&sup2;&gt; = (1&minus;2/N) &lt;FLE&sup2;&gt;; predicted TRE: first-order "
                "theory (Fitzpatrick, West &amp; Maurer 1998; Danilchenko &amp; Fitzpatrick 2011). Leave-one-out: "
                "the error at each fiducial when registering without it. FRE colours: green &le; "
                f"{FRE_GREEN_MM:g} mm, amber &le; {FRE_AMBER_MM:g} mm, red above. Predicted TRE is a statistical "
                "expectation for the stated FLE; it does not include robot, tool or brain-shift errors.</p>")
    body.append("<h2>Review</h2><p>Reviewed by: ______________________ &nbsp; Date/time: ______________ &nbsp; "
                "Accepted for use: yes / no</p>")
    return _page(title, body)


def write_registration_report(path, analysis, title: str = "Registration report") -> Path:
    path = Path(path)
    path.write_text(registration_report_html(analysis, title), encoding="utf-8")
    return path


def skull_report_html(demo: Mapping[str, Any], title: str = "Phantom skull registration") -> str:
    """HTML for the ``run_skull_demo`` document: thesis Figures 22-25 as bar charts plus distributions."""
    body = []
    a = demo["published"]
    body.append("<h2>(a) Published coordinates (thesis Table 2), registered on markers "
                + ", ".join(a["fiducials"]) + "</h2>")
    body.append(f"<p>FRE mean {_num(a['fre_mean'])} mm ({_num(a['fre_min'])}&ndash;{_num(a['fre_max'])}); TRE mean "
                f"{_num(a['tre_mean'])} mm (sd {_num(a['tre_sd'])}, {_num(a['tre_min'])}&ndash;{_num(a['tre_max'])}). "
                "Thesis: FRE 0.18 (0.10&ndash;0.26), TRE 0.28 (sd 0.11, 0.09&ndash;0.46).</p>")
    body.append(_img(bar_chart(a["fre"], "FRE, markers 1, 3, 4, 7 (cf. thesis Fig. 22)")))
    body.append(_img(bar_chart(a["tre"], "TRE at the 12 targets (cf. thesis Fig. 23)", color="#d9822b",
                               reference=a.get("predicted_tre"), reference_label="predicted")))
    d = demo.get("detected", {})
    body.append("<h2>(b) Markers detected in the phantom CT</h2>")
    if "error" in d:
        body.append(f"<p class='warnings'>Not available: {html.escape(str(d['error']))}</p>")
    else:
        body.append(f"<p>{d.get('n_detected')} markers detected and paired with the CMM set. FRE mean "
                    f"{_num(d['fre_mean'])} mm; TRE mean {_num(d['tre_mean'])} mm (sd {_num(d['tre_sd'])}).</p>")
        body.append(_img(bar_chart(d["fre"], "FRE (detected markers)")))
        body.append(_img(bar_chart(d["tre"], "TRE (detected markers)", color="#d9822b")))
    c = demo["fle_experiment"]
    body.append(f"<h2>(c) FLE experiment: landmarks displaced {_num(c['fle_mm'], 1)} mm in random directions, "
                f"{c['trials']} trials</h2>")
    body.append(f"<p>FRE mean {_num(c['fre_mean'])} mm (RMS {_num(c['fre_rms'])}, analytic {_num(c['analytic']['fre_rms'])}); "
                f"TRE mean {_num(c['tre_mean'])} mm (RMS {_num(c['tre_rms'])}, analytic {_num(c['analytic']['tre_rms'])}). "
                "Thesis, one trial: FRE 3.4, TRE 3.4 (2.8&ndash;3.8).</p>")
    body.append(_img(bar_chart(c["fre"], "Mean FRE per landmark, FLE 5 mm (cf. thesis Fig. 24)")))
    body.append(_img(bar_chart(c["tre_rms_per_target"], "RMS TRE per target, FLE 5 mm (cf. thesis Fig. 25)",
                               color="#d9822b", reference=c["analytic"]["tre_rms_per_target"],
                               reference_label="analytic (Fitzpatrick 1998)")))
    h = c["distributions"]["tre_histogram"]
    body.append(_img(histogram_chart(h["counts"], h["edges"], "TRE over all trials and targets", "TRE (mm)",
                                     vline=c["analytic"]["tre_rms"], vline_label="analytic RMS")))
    return _page(title, body)


def write_skull_report(path, demo: Mapping[str, Any], title: str = "Phantom skull registration") -> Path:
    path = Path(path)
    path.write_text(skull_report_html(demo, title), encoding="utf-8")
    return path
