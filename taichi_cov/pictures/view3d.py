"""An interactive 3-D view of a results folder for ``report.html`` (plotly, self-contained).

:func:`view_figure` builds a plotly figure from the files a run wrote (``coverage.npz``,
``timeseries.csv``, ``slices.npz``, ``scenario.toml``): the final covered volume as voxel
markers (Q ≥ C*, and 0 < Q < C* as a second layer, off until clicked in the legend), the
charging station O, the domain outline, and a time slider over the cross-section snapshots
(or over the log samples when the run kept none) that shows each agent's trajectory up to that
time coloured by automaton mode, its position, and Q on the cross-section plane at that time.
:func:`view_html` is the figure as an HTML fragment with plotly.js embedded (no network).

Everything is subsampled to a size a browser draws at once: at most :data:`MAX_VOXELS` voxels per
layer, :data:`MAX_FRAMES` slider steps and :data:`MAX_TRACK` trajectory points per agent.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .plots import MODE_COLOURS, MODE_LABELS, MODE_NAMES, RunData, cross_section_index, domain_outline

MAX_VOXELS = 20_000  #: voxel markers per layer (evenly strided beyond that)
MAX_FRAMES = 40  #: slider steps
MAX_TRACK = 400  #: trajectory samples per agent
DIV_ID = "taichi-cov-3d"


def _stride(n: int, cap: int) -> np.ndarray:
    """At most ``cap`` indices spread evenly over 0..n−1 (all of them when n <= cap), last included."""
    if n <= cap:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, cap)).astype(int))


def _r(a, digits: int = 3) -> list:
    """Rounded to ``digits`` decimals as a list (NaN -> None: a gap in a line): compact JSON."""
    a = np.round(np.asarray(a, dtype=float), digits)
    return [None if v != v else float(v) for v in a.tolist()]


def _mode_colourscale() -> list:
    """A step colour scale for mode codes 0..5 (cmin −0.5, cmax 5.5)."""
    n = len(MODE_COLOURS)
    scale = []
    for k, c in enumerate(MODE_COLOURS):
        scale += [[k / n, c], [(k + 1) / n, c]]
    return scale


def covered_voxels(data: RunData) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Centres and Q of the domain voxels with Q ≥ C* and with 0 < Q < C*: (p_full, q_full, p_part, q_part)."""
    x, y, z = data.axes()
    b = data.blocks  # read by block: never the dense box
    full = b.mask & (b.q >= data.c_star)
    part = b.mask & (b.q > 0) & (b.q < data.c_star)
    out = []
    for sel in (full, part):
        idx, q = b.voxels(sel)
        keep = _stride(len(idx), MAX_VOXELS)
        idx, q = idx[keep], q[keep]
        p = np.stack([x[idx[:, 0]], y[idx[:, 1]], z[idx[:, 2]]], axis=1) if len(idx) else np.zeros((0, 3))
        out += [p, q if len(idx) else np.zeros(0)]
    return tuple(out)  # type: ignore[return-value]


def view_figure(run_dir: str | Path):
    """The plotly figure (``plotly.graph_objects.Figure``) of a results folder."""
    import plotly.graph_objects as go

    data = RunData(run_dir)
    b = data.blocks
    if b is None:
        raise FileNotFoundError(f"{data.dir / 'coverage.npz'}: no coverage field to show")
    traces = []
    p_full, q_full, p_part, q_part = covered_voxels(data)
    n_full = int((b.mask & (b.q >= data.c_star)).sum())
    n_part = int((b.mask & (b.q > 0) & (b.q < data.c_star)).sum())
    shown = lambda n, p: "" if len(p) == n else f", {len(p)} of {n} shown"  # noqa: E731
    traces.append(go.Scatter3d(
        x=_r(p_full[:, 0]), y=_r(p_full[:, 1]), z=_r(p_full[:, 2]), mode="markers", name=f"Q ≥ C* ({n_full} voxels{shown(n_full, p_full)})",
        marker=dict(size=2, color="#2ca02c", opacity=0.25), hovertemplate="Q = %{text:.2f}<extra>covered</extra>",
        text=_r(q_full, 2)))
    traces.append(go.Scatter3d(
        x=_r(p_part[:, 0]), y=_r(p_part[:, 1]), z=_r(p_part[:, 2]), mode="markers",
        name=f"0 < Q < C* ({n_part} voxels{shown(n_part, p_part)})", visible="legendonly",
        marker=dict(size=2, color=_r(q_part, 2), colorscale="Viridis", cmin=0, cmax=data.c_star, opacity=0.35),
        hovertemplate="Q = %{text:.2f}<extra>partly covered</extra>", text=_r(q_part, 2)))
    for k, line in enumerate(domain_outline(data.scenario, data)):
        traces.append(go.Scatter3d(x=line[:, 0], y=line[:, 1], z=line[:, 2], mode="lines", name="domain outline",
                                   legendgroup="outline", showlegend=k == 0, hoverinfo="skip",
                                   line=dict(color="gray", width=2)))
    traces.append(go.Scatter3d(x=[0.0], y=[0.0], z=[0.0], mode="markers", name="charging station O",
                               marker=dict(size=7, color="red", symbol="diamond"),
                               hovertemplate="charging station O<extra></extra>"))
    for m in MODE_NAMES:  # legend entries for the trajectory colours
        traces.append(go.Scatter3d(x=[None], y=[None], z=[None], mode="lines", name=MODE_LABELS[m],
                                   legendgroup="modes", line=dict(color=MODE_COLOURS[MODE_NAMES.index(m)], width=6),
                                   hoverinfo="skip"))

    # ----- the animated part: trajectories up to t, agent positions, Q on the cross-section plane at t
    slices = None
    src = data.dir / "slices.npz"
    if src.is_file():
        from ..files.results import read_slices

        z = read_slices(src)
        slices = (z["t"], z["Q"], z["mask"], z["y"])
    times = slices[0] if slices is not None else data.t
    frames_k = _stride(len(times), MAX_FRAMES)
    track = _stride(len(data.t), MAX_TRACK)
    pos = np.where(data.airborne[..., None], data.pos, np.nan)
    first_dynamic = len(traces)
    x_ax, _, z_ax = data.axes()
    j = cross_section_index(data)

    def dynamic(t_now: float, k_slice: int | None) -> list:
        out = []
        upto = track[data.t[track] <= t_now + 1e-9]
        row = max(0, int(np.searchsorted(data.t, t_now + 1e-9, side="right")) - 1)
        for i in range(data.n):
            p = pos[upto, i]
            out.append(go.Scatter3d(x=_r(p[:, 0]), y=_r(p[:, 1]), z=_r(p[:, 2]), mode="lines", name=f"agent {i}",
                                    legendgroup=f"agent{i}", showlegend=False,
                                    line=dict(color=np.clip(data.mode[upto, i], 0, 5).tolist(), colorscale=_mode_colourscale(),
                                              cmin=-0.5, cmax=len(MODE_NAMES) - 0.5, width=4),
                                    hovertemplate=f"agent {i}<extra></extra>"))
        cur = data.pos[row]
        air = data.airborne[row]
        out.append(go.Scatter3d(x=_r(cur[air, 0]), y=_r(cur[air, 1]), z=_r(cur[air, 2]), mode="markers+text", name="agents (airborne)",
                                text=[str(i) for i in np.flatnonzero(air)], textposition="top center",
                                marker=dict(size=5, color="black"), hovertemplate="agent %{text}<extra></extra>"))
        if slices is not None and k_slice is not None:
            _, Qs, smask, y0 = slices
            ii, kk = np.nonzero(smask)
            out.append(go.Scatter3d(x=_r(x_ax[ii]), y=_r(np.full(len(ii), y0)), z=_r(z_ax[kk]), mode="markers",
                                    name=f"Q on the plane y = {y0:.3g} m at t", marker=dict(
                                        size=3, color=_r(Qs[k_slice][ii, kk], 2), colorscale="Viridis", cmin=0,
                                        cmax=data.c_star, opacity=0.8, colorbar=dict(title="Q", len=0.5, x=1.02)),
                                    hovertemplate="Q = %{marker.color:.2f}<extra>cross-section</extra>"))
        return out

    last = frames_k[-1]
    traces += dynamic(float(times[last]), last if slices is not None else None)
    fig = go.Figure(data=traces)
    ids = list(range(first_dynamic, len(traces)))
    fig.frames = [go.Frame(name=f"{times[k]:.0f}", data=dynamic(float(times[k]), k if slices is not None else None),
                           traces=ids) for k in frames_k]
    steps = [dict(method="animate", label=f"{times[k]:.0f}",
                  args=[[f"{times[k]:.0f}"], dict(mode="immediate", frame=dict(duration=0, redraw=True),
                                                  transition=dict(duration=0))]) for k in frames_k]
    lo, hi = data.origin, data.origin + np.asarray(data.shape) * data.spacing
    ext = np.maximum(hi - lo, 1e-9)
    fig.update_layout(
        title=f"{data.name}: covered volume at t = {data.t[-1]:.0f} s, agents and Q on the plane "
              f"y = {data.origin[1] + (j + 0.5) * data.spacing[1]:.3g} m over time",
        height=720, margin=dict(l=0, r=0, t=50, b=0), legend=dict(x=0, y=1, bgcolor="rgba(255,255,255,0.7)"),
        scene=dict(xaxis_title="x [m]", yaxis_title="y [m]", zaxis_title="z [m]", aspectmode="manual",
                   aspectratio=dict(x=ext[0] / ext.max(), y=ext[1] / ext.max(), z=ext[2] / ext.max())),
        sliders=[dict(active=len(steps) - 1, steps=steps, currentvalue=dict(prefix="t = ", suffix=" s"),
                      pad=dict(t=10), x=0.12, len=0.88)],
        updatemenus=[dict(type="buttons", showactive=False, direction="left", x=0.0, y=0.0, xanchor="left",
                          yanchor="top", pad=dict(t=30),
                          buttons=[dict(label="▶", method="animate",
                                        args=[None, dict(frame=dict(duration=300, redraw=True), fromcurrent=True)]),
                                   dict(label="❚❚", method="animate",
                                        args=[[None], dict(mode="immediate", frame=dict(duration=0, redraw=False))])])],
    )
    return fig


def view_html(run_dir: str | Path) -> str:
    """The 3-D view as an HTML ``<div>`` with plotly.js inlined (works offline, no CDN)."""
    return view_figure(run_dir).to_html(full_html=False, include_plotlyjs=True, div_id=DIV_ID, auto_play=False,
                                        config={"displaylogo": False, "responsive": True})
