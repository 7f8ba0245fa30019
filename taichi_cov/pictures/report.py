"""One self-contained HTML report of a results folder (``taichi-cov report RUN_DIR``).

``RUN_DIR/report.html`` holds the scenario (the saved TOML), the summary's key figures, the
deployment table laid out like the paper's Tables 2–3 (agent, nominal launch, true launch,
landing per sortie), landings and strandings, the time per automaton mode, an interactive 3-D
view (:mod:`taichi_cov.pictures.view3d`, plotly with plotly.js inlined), and every figure of
:func:`taichi_cov.pictures.plots.plot_run` embedded as base64 PNG (plus ``agents.gif`` if the folder has
one). Missing figures are drawn first. Nothing outside the file is referenced.
"""
from __future__ import annotations

import base64
import html
from pathlib import Path

from .plots import FIGURES, plot_run
from ..files.results import RunData, atomic_write_bytes

REPORT_NAME = "report.html"

_CSS = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 2em; }
table { border-collapse: collapse; margin: .6em 0; font-size: .92em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #f2f2f2; } td.l, th.l { text-align: left; }
pre { background: #f7f7f7; border: 1px solid #ddd; padding: .8em; overflow-x: auto; font-size: .85em; }
figure { margin: 1.2em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: .9em; color: #444; margin-top: .3em; }
.note { font-size: .9em; color: #555; }
.bad { color: #b00; font-weight: bold; }
"""


def _e(x) -> str:
    return html.escape(str(x))


def _num(v, fmt: str = "{:.1f}") -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return fmt.format(v)
    return _e(v)


def _table(header: list[str], rows: list[list[str]], left: int = 0) -> str:
    """An HTML table; the first ``left`` columns are left-aligned. Cells are already escaped."""
    h = "".join(f'<th class="l">{_e(c)}</th>' if k < left else f"<th>{_e(c)}</th>" for k, c in enumerate(header))
    body = "".join("<tr>" + "".join(f'<td class="l">{c}</td>' if k < left else f"<td>{c}</td>"
                                    for k, c in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _img(path: Path, mime: str = "image/png") -> str:
    return f'<img alt="{_e(path.name)}" src="data:{mime};base64,{base64.b64encode(path.read_bytes()).decode()}">'


def summary_rows(s: dict) -> list[list[str]]:
    """Key figures of summary.json as (quantity, value) rows."""
    pct = lambda v: "—" if v is None else f"{100 * v:.1f} %"  # noqa: E731
    rows = [
        ["scenario", _e(s.get("scenario", ""))],
        ["protocol", _e(s.get("protocol", ""))],
        ["agents", _num(s.get("n_agents"), "{:d}")],
        ["simulated time", _num(s.get("sim_seconds"), "{:.0f} s")],
        ["time step", _num(s.get("dt"), "{:g} s")],
        ["domain voxels", _num(s.get("domain_voxels"), "{:d}") + " (grid " + _e(s.get("grid_shape", "")) + ")"],
        ["final error reduction 1 − E/E(0)", pct(s.get("error_reduction"))],
        ["final covered fraction (Q ≥ C*)", pct(s.get("covered_fraction"))],
        ["coverage error E(0) → E(end)", f"{_num(s.get('coverage_error_initial'), '{:.4g}')} → "
                                         f"{_num(s.get('coverage_error'), '{:.4g}')} m³·Q³"],
    ]
    for key, label in (("error_reduction", "error reduction"), ("covered_fraction", "covered fraction")):
        tt = s.get("time_to", {}).get(key, {})
        if tt:
            rows.append([f"time to {label} " + " / ".join(f"{float(k):.0%}" for k in tt),
                         " / ".join(_num(v, "{:.0f}") for v in tt.values()) + " s"])
    rows += [
        ["minimum pair distance", _num(s.get("min_pair_distance"), "{:.3f} m")
         + (f" (safe distance {s['safe_distance']:g} m)" if s.get("safe_distance") is not None else "")],
        ["collisions", _num(s.get("collisions"), "{:d}")],
        ["safety interventions", _num(s.get("safety_interventions"), "{:d}")],
        ["landings / strandings", f"{len(s.get('landings', []))} / "
                                  + (f'<span class="bad">{len(s["strandings"])}</span>' if s.get("strandings")
                                     else "0")],
        ["watchdog re-plans", _num(s.get("watchdog_replans"), "{:d}")],
        ["wall time", _num(s.get("wall_seconds"), "{:.1f} s") + f" ({_num(s.get('real_time_factor'), '{:.0f}')}× real time, "
                                                               f"arch {_e(s.get('arch', ''))})"],
    ]
    tsb = s.get("team_size_bound")
    if isinstance(tsb, dict) and tsb.get("message"):
        rows.append(["team-size bound (Theorem 4)", _e(tsb["message"])])
    if s.get("allow_unsafe"):
        rows.append(["allow_unsafe", '<span class="bad">yes: the team exceeds the Theorem-4 bound</span>'])
    return rows


def deployment_rows(s: dict) -> list[list[str]]:
    """Tables 2–3 of the paper: one row per sortie, in take-off order; agents (and batteries) count from 0 as
    everywhere else, sorties from 1."""
    deps = sorted(s.get("deployments", []), key=lambda d: (d.get("nominal_takeoff") or 0.0, d.get("agent", 0)))
    rows = []
    for d in deps:
        landed = d.get("landed_at_O")
        if d.get("landing") is None:
            where = "—"
        elif landed is None:
            where = ""
        else:
            where = "at O" if landed else '<span class="bad">stranded</span>'
        rows.append([str(d["agent"]), _num(d.get("sortie", 0) + 1, "{:d}"), _num(d.get("battery", 0), "{:d}"),
                     _num(d.get("nominal_takeoff"), "{:.0f}"), _num(d.get("takeoff"), "{:.1f}"),
                     _num(d.get("landing"), "{:.1f}"), where, _num(d.get("lifespan"), "{:.0f}"),
                     _num(d.get("nominal_cutoff"), "{:.0f}")])
    return rows


def build_report(run_dir: str | Path) -> str:
    """The report as an HTML string (draws missing figures into the folder first)."""
    d = Path(run_dir)
    data = RunData(d)
    s = data.summary
    if any(not (d / name).is_file() for name, _ in FIGURES):
        plot_run(d)
    toml_text = data.scenario_text()
    parts = [f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>taichi-cov report: "
             f"{_e(s.get('scenario', d.name))}</title><style>{_CSS}</style></head><body>",
             f"<h1>taichi-cov report: {_e(s.get('scenario', d.name))}</h1>",
             f'<p class="note">Results folder <code>{_e(d.resolve())}</code>. Agents (and batteries) count from 0, '
             "as in summary.json, plan and timeseries.csv (deviation 69); sorties count from 1.</p>",
             "<h2>Summary</h2>", _table(["quantity", "value"], summary_rows(s), left=2)]
    if (d / "coverage.npz").is_file():
        from .view3d import view_html

        parts += ["<h2>Interactive 3-D view</h2>",
                  '<p class="note">Drag to rotate, scroll to zoom, click legend entries to show or hide them. Green: '
                  "the final covered volume (Q ≥ C*; the partly covered voxels 0 &lt; Q &lt; C* are a second layer). "
                  "The slider steps through the cross-section snapshots: each agent's trajectory up to that time, "
                  "coloured by automaton mode, its position, and Q on the cross-section plane then.</p>",
                  view_html(d)]
    if s.get("deployments"):
        parts += ["<h2>Deployments (cf. Tables 2–3)</h2>",
                  '<p class="note">Times in seconds. Nominal launch: the schedule\'s take-off (virtual deployment '
                  "point + waiting period, Remark 3); true launch: when the agent actually left O; landing: when its "
                  "battery reached cutoff (— if the run ended first).</p>",
                  _table(["agent", "sortie", "battery", "nominal launch", "true launch", "landing", "landed",
                          "lifespan T_i", "nominal cutoff"], deployment_rows(s))]
    events = [(e, "landing") for e in s.get("landings", [])] + [(e, "stranding") for e in s.get("strandings", [])]
    if events:
        events.sort(key=lambda ev: ev[0].get("time", 0.0))
        parts += ["<h2>Landings and strandings</h2>",
                  _table(["time [s]", "agent", "event", "distance from O [m]", "voltage [V]"],
                         [[_num(e.get("time"), "{:.1f}"), str(e.get("agent", 0)),
                           kind if kind == "landing" else f'<span class="bad">{kind}</span>',
                           _num(e.get("distance_from_O"), "{:.3f}"), _num(e.get("voltage"), "{:.2f}")]
                          for e, kind in events])]
    mt = s.get("mode_time")
    if mt:
        modes = list(mt[0].keys())
        parts += ["<h2>Time per automaton mode [s]</h2>",
                  _table(["agent"] + modes, [[str(i)] + [_num(m.get(k), "{:.0f}") for k in modes]
                                             for i, m in enumerate(mt)])]
    parts.append("<h2>Figures</h2>")
    for name, caption in FIGURES:
        p = d / name
        if p.is_file():
            parts.append(f"<figure>{_img(p)}<figcaption>{_e(caption)}</figcaption></figure>")
    gif = d / "agents.gif"
    if gif.is_file():
        parts.append(f"<figure>{_img(gif, 'image/gif')}<figcaption>Agents over time, top and side view "
                     "(taichi-cov animate).</figcaption></figure>")
    if (d / "slices.npz").is_file():
        parts.append('<p class="note">Fig. 20 of the paper shows the cross-section of Q at several times: '
                     "slices.npz holds it every snapshot_every seconds (the slider above, and "
                     "<code>taichi-cov animate --cross-section</code>). The sensing-quality panels are recomputed "
                     "from the logged poses.</p>")
    parts += ["<h2>Scenario</h2>", f"<pre>{_e(toml_text)}</pre>", "</body></html>"]
    return "\n".join(parts)


def write_report(run_dir: str | Path, force: bool = False) -> Path:
    """Write RUN_DIR/report.html; refuse to overwrite an existing one unless ``force``."""
    d = Path(run_dir)
    out = d / REPORT_NAME
    if out.exists() and not force:
        raise FileExistsError(f"{out}: exists (use --force to overwrite)")
    text = build_report(d)
    atomic_write_bytes(out, text.encode("utf-8"))
    return out
