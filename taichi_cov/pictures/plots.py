"""Figures from a results folder (reads only the files a run wrote).

:func:`plot_run` draws the paper's figures (§4, Figs. 9–20) from ``scenario.toml``,
``summary.json``, ``timeseries.csv`` and ``coverage.npz``:

============================  ===================================================================
``coverage.png``              E(t), covered fraction and error reduction, 50/80/90/95 % times (Figs. 9–10, 15)
``distances.png``             pairwise distances d_ij(t) of airborne agents and r_i + r_j (Figs. 9–10, 15)
``battery_modes.png``         battery voltage per agent and the automaton-mode band (Figs. 11–12, 16–17)
``trajectories.png``          3-D trajectories coloured by time, domain outline (Figs. 13–14, 18)
``sensing.png``               Σ_i S_i on the cross-section plane at chosen times (Fig. 19)
``cross_section.png``         Q on the cross-section plane at the end of the run, colour scale 0..C* (Fig. 20)
============================  ===================================================================

The cross-section plane is the voxel layer containing y = 0 (:func:`cross_section_index`), the
same in ``slices.npz`` (Q on it every ``time.snapshot_every``) and :func:`animate_cross_section`;
figures name it by its voxel centres' true y. :func:`animate_run` writes a GIF of the agents'
positions (top and side view).

Agents count from 0 in figures, as in ``summary.json``, ``plan`` and the report (deviation 69).

One module (over 500 lines) for one look: the figures share their colours, mode legend, axes and the
one :class:`~taichi_cov.files.results.RunData` they read; each figure is one function.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
from matplotlib.colors import BoundaryNorm, ListedColormap
from matplotlib.patches import Patch

from ..protocol.automaton import MODE_NAMES
from ..files.results import RunData  # the one reader of a results folder

MODE_LABELS = {"LOCAL": "ζ0 local coverage", "GLOBAL": "ζ1 global coverage", "TRANSFER": "ζ2 subdomain transfer",
               "SCAN_MOVE": "ζ3 waypoint scan (move)", "SCAN_YAW": "ζ4 waypoint scan (yaw sweep)",
               "GROUND": "on the ground at O"}


class _Pyplot:
    """``matplotlib.pyplot``, imported on first use: with the file-only Agg backend unless pyplot is
    already imported (then the caller's backend is kept). Importing this module selects no backend."""

    def __getattr__(self, name: str):
        if "matplotlib.pyplot" not in sys.modules:
            import matplotlib

            matplotlib.use("Agg")
        import matplotlib.pyplot

        return getattr(matplotlib.pyplot, name)


plt = _Pyplot()

#: pastel (ColorBrewer Set2) so the bands do not read as the agents' line colours
MODE_COLOURS = ("#66c2a5", "#8da0cb", "#fc8d62", "#e78ac3", "#ffd92f", "#e0e0e0")
#: issue 34: an agent stranded away from O is drawn as such, not as "on the ground at O" (its mode column reads GROUND)
STRANDED_COLOUR = "#000000"
STRANDED_LABEL = "stranded away from O (out for good)"


def stranded_since(data: RunData) -> np.ndarray:
    """(n,) the time each agent was stranded (``summary.json`` → ``strandings``), +inf for one never stranded."""
    out = np.full(data.n, np.inf)
    for rec in data.summary.get("strandings", []) or []:
        i = int(rec.get("agent", -1))
        if 0 <= i < data.n:
            out[i] = min(out[i], float(rec.get("time", np.inf)))
    return out


def mode_band(data: RunData) -> np.ndarray:
    """(T, n) the band's codes: the mode, and ``len(MODE_NAMES)`` from an agent's stranding on."""
    band = np.array(data.mode, dtype=np.int64, copy=True)
    since = stranded_since(data)
    band[data.t[:, None] >= since[None, :]] = len(MODE_NAMES)
    return band

#: the figures :func:`plot_run` writes, in order, with a caption for the report
FIGURES = (
    ("coverage.png", "Coverage error E(t) and covered fraction / error reduction with the 50/80/90/95 % times "
                     "(cf. Figs. 9–10, 15)."),
    ("distances.png", "Pairwise distances d_ij(t) of airborne agents against the safe distance r_i + r_j, "
                      "sampled every log_every; the title gives the minimum over every step (cf. Figs. 9–10, 15)."),
    ("battery_modes.png", "Battery voltage per agent and the automaton mode band (cf. Figs. 11–12, 16–17)."),
    ("trajectories.png", "3-D trajectories coloured by time, with the domain outline (cf. Figs. 13–14, 18)."),
    ("sensing.png", "Sensing quality Σ_i S_i of all airborne agents on the cross-section plane (the voxel layer "
                    "containing y = 0; its true y in the title) at chosen times (cf. Fig. 19)."),
    ("cross_section.png", "Coverage level Q on the same plane at the end of the run, colour scale 0..C* "
                          "(cf. Fig. 20; its evolution is in slices.npz and `taichi-cov animate --cross-section`)."),
)
#: drawn besides FIGURES for a run with information decay (timeseries.csv has the persistent columns)
PERSISTENT_FIGURE = ("persistent.png", "Persistent coverage: covered fraction and error reduction with their trailing "
                     "averages and the detected steady state; the age of information (mean, 95th percentile, max).")


def domain_outline(scenario: dict, data: RunData | None = None) -> list[np.ndarray]:
    """Polylines (each (n, 3)) tracing the domain's edges: box edges or hemisphere rim and meridians."""
    dom = scenario.get("domain", {})
    kind = dom.get("kind", "hemisphere")
    lines: list[np.ndarray] = []
    if kind == "hemisphere":
        R = float(dom.get("radius", 40.0))
        a = np.linspace(0, 2 * np.pi, 121)
        lines.append(np.stack([R * np.cos(a), R * np.sin(a), 0 * a], axis=1))
        e = np.linspace(0, np.pi, 61)
        for phi in (0.0, np.pi / 2):
            lines.append(np.stack([R * np.cos(e) * np.cos(phi), R * np.cos(e) * np.sin(phi), R * np.sin(e)], axis=1))
        return lines
    if kind == "boxes":  # every box's edges, in the station's frame (issue 23)
        st = np.asarray(dom.get("station", (0.0, 0.0, 0.0)), dtype=float)
        for row in dom.get("boxes", []):
            lo, hi = np.asarray(row[:3], dtype=float) - st, np.asarray(row[3:], dtype=float) - st
            c = [np.array([hi[0] if b & 1 else lo[0], hi[1] if b & 2 else lo[1], hi[2] if b & 4 else lo[2]])
                 for b in range(8)]
            lines += [np.stack([c[a], c[a | bit]]) for a in range(8) for bit in (1, 2, 4) if not a & bit]
        return lines
    if kind == "cuboid":
        lx, ly, lz = (float(v) for v in dom.get("size", (2.55, 2.55, 2.3)))
        lo, hi = np.array([-lx / 2, -ly / 2, 0.0]), np.array([lx / 2, ly / 2, lz])
    elif data is not None and data.blocks is not None:  # mesh domain: the grid's bounding box
        lo, hi = data.origin, data.origin + np.asarray(data.shape) * data.spacing
    else:
        return lines
    c = [np.array([hi[0] if b & 1 else lo[0], hi[1] if b & 2 else lo[1], hi[2] if b & 4 else lo[2]]) for b in range(8)]
    for a in range(8):
        for bit in (1, 2, 4):
            if not a & bit:
                lines.append(np.stack([c[a], c[a | bit]]))
    return lines


def outline_2d(scenario: dict, data: RunData | None, a: int, b: int) -> list[np.ndarray]:
    """The domain outline projected on axes (a, b): the rim/arc for a hemisphere, projected edges otherwise."""
    dom = scenario.get("domain", {})
    if dom.get("kind", "hemisphere") == "hemisphere":
        R = float(dom.get("radius", 40.0))
        if b == 2:  # side view: the vertical half circle and the floor
            e = np.linspace(0, np.pi, 61)
            return [np.stack([R * np.cos(e), R * np.sin(e)], axis=1), np.array([[-R, 0.0], [R, 0.0]])]
        e = np.linspace(0, 2 * np.pi, 121)
        return [np.stack([R * np.cos(e), R * np.sin(e)], axis=1)]
    return [line[:, [a, b]] for line in domain_outline(scenario, data)]


def _domain_box(scenario: dict, data: RunData) -> tuple[np.ndarray, np.ndarray]:
    pts = np.concatenate(domain_outline(scenario, data) or [np.zeros((1, 3))])
    return pts.min(axis=0), pts.max(axis=0)


def _fmt_m(v: float) -> str:
    """A coordinate for a title: 3 significant digits, no -0 or 1e-16."""
    v = 0.0 if abs(v) < 1e-9 else float(v)
    return f"{v:.3g}"


def _agent_label(i: int) -> str:
    return f"agent {i}"  # agents count from 0 everywhere (summary.json, plan, timeseries.csv)


def _agent_colours(n: int):
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- figures


def plot_coverage(run_dir: Path, ts: dict, summary: dict) -> Path:
    """E(t) and the three coverage figures over time with the 50/80/90/95 % times marked (cf. Figs. 9–10, 15)."""
    t = ts["t"]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 7.2), sharex=True, constrained_layout=True)
    ax1.plot(t, ts["E"], color="tab:blue", label="E(t)")
    e0 = summary.get("coverage_error_initial")
    ax1.set_ylabel("coverage error E(t) [m³·Q³]")  # ∫ h(C* − Q) dp̃ with h cubic
    E = np.asarray(ts["E"], dtype=float)
    # log scale only when E spans more than a decade; otherwise it leaves the axis nearly unlabelled
    ax1.set_yscale("log" if np.all(E > 0) and E.max() > 10 * E.min() else "linear")
    ax1.grid(alpha=0.3, which="both")
    if e0:
        ax1.axhline(e0, color="gray", lw=0.8, ls=":", label=f"E(0) = {e0:.4g} m³·Q³")
    ax1.legend(loc="upper right", fontsize=8)
    ax2.plot(t, 100 * ts["covered_fraction"], color="tab:green", label="covered fraction (Q ≥ C*)")
    ax2.plot(t, 100 * ts["error_reduction"], color="tab:purple", label="error reduction 1 − E/E(0)")
    sensed = np.asarray(ts.get("sensed_fraction", []), dtype=float)
    if len(sensed) == len(t) and np.isfinite(sensed).any():  # runs before taichi-cov 0.3 did not log it
        ax2.plot(t, 100 * sensed, color="tab:orange", label="sensed fraction (Q > 0)")
    time_to = summary.get("time_to", {})
    for thr, ls in ((0.5, ":"), (0.8, "--"), (0.9, "-."), (0.95, (0, (1, 3)))):
        when = time_to.get("error_reduction", {}).get(f"{thr:g}")
        if when is not None:
            ax2.axvline(when, color="tab:purple", ls=ls, lw=1, alpha=0.8,
                        label=f"{100 * thr:g}% error reduction at {when:.0f} s")
        when = time_to.get("covered_fraction", {}).get(f"{thr:g}")
        if when is not None:
            ax2.plot([when], [100 * thr], marker="o", ls="none", color="tab:green", ms=5,
                     label=f"{100 * thr:g}% covered at {when:.0f} s")
    reached = [f"{100 * thr:g}%" for thr in (0.5, 0.8, 0.9, 0.95)
               if time_to.get("error_reduction", {}).get(f"{thr:g}") is None]
    if reached:
        ax2.plot([], [], ls="none", label="error reduction not reached: " + ", ".join(reached))
    ax2.set_xlabel("time t [s]")
    ax2.set_ylabel("coverage [%]")
    ax2.set_ylim(0, 100)
    ax2.set_xlim(t[0], t[-1])
    ax2.grid(alpha=0.3)
    # below the axes: the markers sit anywhere in 0..100 %, a legend inside would hide some
    ax2.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), fontsize=8, ncol=2, frameon=False)
    fig.suptitle(f"{summary.get('scenario', '')}: coverage over time "
                 f"(final: {100 * ts['error_reduction'][-1]:.1f} % error reduction, "
                 f"{100 * ts['covered_fraction'][-1]:.1f} % covered"
                 + (f", {100 * sensed[-1]:.1f} % sensed)" if len(sensed) == len(t) and np.isfinite(sensed[-1]) else ")"))
    return _save(fig, run_dir / "coverage.png")


def pair_distances(data: RunData) -> tuple[list[tuple[int, int]], np.ndarray, np.ndarray]:
    """All pairs (i, j), their distances (T × pairs, NaN when either is on the ground) and r_i + r_j."""
    pairs = [(i, j) for i in range(data.n) for j in range(i + 1, data.n)]
    d = np.full((len(data.t), len(pairs)), np.nan)
    safe = np.zeros(len(pairs))
    for k, (i, j) in enumerate(pairs):
        both = data.airborne[:, i] & data.airborne[:, j]
        dist = np.linalg.norm(data.pos[:, i] - data.pos[:, j], axis=1)
        d[both, k] = dist[both]
        safe[k] = float(data.agents[i]["body_radius"]) + float(data.agents[j]["body_radius"])
    return pairs, d, safe


def plot_distances(data: RunData) -> Path:
    """d_ij(t) for every pair of airborne agents with the safe distance r_i + r_j (cf. Figs. 9–10, 15).

    The lines are the logged samples (every ``time.log_every``); the title also gives the summary's
    ``min_pair_distance``, tracked at every step, which the samples can miss. A figure without two
    agents airborne at once says so in its middle and draws no pair lines.
    """
    pairs, d, safe = pair_distances(data)
    fig, ax = plt.subplots(figsize=(8, 4.8), constrained_layout=True)
    ax.set_xlim(data.t[0], data.t[-1])
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("distance d_ij [m]")
    ax.grid(alpha=0.3)
    dt_log = float(np.median(np.diff(data.t))) if len(data.t) > 1 else 0.0
    empty = None
    if not pairs:
        empty = "a single agent: no pairs to show"
    elif np.all(np.isnan(d)):
        empty = "never two agents airborne at once: no distances to show"
    if empty:
        ax.text(0.5, 0.5, empty, ha="center", va="center", transform=ax.transAxes, fontsize=12, color="0.3")
        ax.set_title(f"{data.name}: pairwise distances of airborne agents", fontsize=10)
        ax.set_yticks([])
        return _save(fig, data.dir / "distances.png")
    many = len(pairs) > 10
    cmap = plt.get_cmap("viridis")
    for k, (i, j) in enumerate(pairs):
        if many:
            ax.plot(data.t, d[:, k], lw=0.6, alpha=0.5, color=cmap(k / max(1, len(pairs) - 1)))
        elif not np.all(np.isnan(d[:, k])):  # a pair never airborne together has no line and no legend entry
            ax.plot(data.t, d[:, k], lw=1.1, label=f"d_{i},{j} (agents {i}–{j})")
    with np.errstate(all="ignore"):
        dmin = np.where(np.all(np.isnan(d), axis=1), np.nan, np.nanmin(np.where(np.isnan(d), np.inf, d), axis=1))
    if many:
        ax.plot(data.t, dmin, color="black", lw=1.4, label=f"minimum over all {len(pairs)} pairs")
        ax.plot([], [], color=cmap(0.5), lw=0.8, label="d_ij, each pair (thin lines)")
    for sd in np.unique(np.round(safe, 9)):
        ax.axhline(sd, color="red", ls="--", lw=1.3, label=f"safe distance r_i + r_j = {sd:g} m")
    k_min = int(np.nanargmin(np.nanmin(np.where(np.isnan(d), np.inf, d), axis=0)))
    t_min = data.t[int(np.nanargmin(np.where(np.isnan(d[:, k_min]), np.inf, d[:, k_min])))]
    true_min = data.summary.get("min_pair_distance")
    head = (f"minimum {true_min:.3f} m over every step (summary.json); " if true_min is not None else "")
    ax.set_title(f"{data.name}: pairwise distances of airborne agents, sampled every {dt_log:g} s\n{head}"
                 f"sampled minimum {np.nanmin(d):.3f} m (agents {pairs[k_min][0]}–{pairs[k_min][1]} "
                 f"at {t_min:.0f} s)", fontsize=10)
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper right", fontsize=8, ncol=2 if len(pairs) > 4 else 1, framealpha=0.85)
    return _save(fig, data.dir / "distances.png")


def plot_battery_modes(data: RunData) -> Path:
    """Battery voltage per agent with the automaton mode band underneath (cf. Figs. 11–12, 16–17)."""
    n = data.n
    band_h = 0.32
    fig = plt.figure(figsize=(9, 3.6 + band_h * n + 0.8), constrained_layout=True)
    gs = fig.add_gridspec(1 + n, 1, height_ratios=[3.2] + [band_h] * n, hspace=0.02)
    ax = fig.add_subplot(gs[0])
    colours = _agent_colours(n)
    for i in range(n):
        v = np.where(data.airborne[:, i], data.voltage[:, i], np.nan)
        ax.plot(data.t, v, color=colours[i], lw=1.2, label=_agent_label(i))
    bat = data.scenario.get("battery", {})
    if "v_cutoff" in bat:
        vco = float(bat["v_cutoff"])
        ax.axhline(vco, color="black", ls="--", lw=1, label=f"cutoff V_co = {vco:g} V")
        vmax = np.nanmax(data.voltage) if np.any(np.isfinite(data.voltage)) else vco + 1
        ax.set_ylim(vco - 0.15 * (vmax - vco) - 0.05, vmax + 0.05 * (vmax - vco) + 0.05)
    ax.set_ylabel("battery voltage V_i [V]")
    ax.set_title(f"{data.name}: battery voltage in flight and automaton modes", fontsize=10)
    ax.grid(alpha=0.3)
    ax.set_xlim(data.t[0], data.t[-1])
    ax.legend(loc="best", fontsize=8, ncol=min(4, n + 1), framealpha=0.85)
    ax.tick_params(labelbottom=False)
    band = mode_band(data)
    since = stranded_since(data)
    for i in np.flatnonzero(np.isfinite(since)):  # the voltage line ends with a cross where the agent was lost
        k = min(int(np.searchsorted(data.t, since[i])), len(data.t) - 1)
        prior = np.flatnonzero(np.isfinite(np.where(data.airborne[:k + 1, i], data.voltage[:k + 1, i], np.nan)))
        if len(prior):
            ax.plot([data.t[prior[-1]]], [data.voltage[prior[-1], i]], "x", color="black", ms=9, mew=2)
    cmap = ListedColormap(MODE_COLOURS + (STRANDED_COLOUR,))
    norm = BoundaryNorm(np.arange(-0.5, len(MODE_NAMES) + 1), cmap.N)
    # band pixels span the sample intervals: extend by half a step at both ends
    dt = np.diff(data.t).mean() if len(data.t) > 1 else 1.0
    extent = (data.t[0] - dt / 2, data.t[-1] + dt / 2, 0, 1)
    last = ax
    for i in range(n):
        b = fig.add_subplot(gs[1 + i], sharex=ax)
        b.imshow(np.ma.masked_less(band[:, i][None, :], 0), aspect="auto", cmap=cmap, norm=norm,
                 extent=extent, interpolation="nearest")
        b.set_yticks([0.5])
        b.set_yticklabels([_agent_label(i)], fontsize=8)
        b.tick_params(labelbottom=(i == n - 1), left=False)
        last = b
    ax.set_xlim(data.t[0], data.t[-1])
    last.set_xlabel("time t [s]")
    handles = [Patch(color=c, label=MODE_LABELS[m]) for m, c in zip(MODE_NAMES, MODE_COLOURS)]
    if np.isfinite(since).any():
        handles.append(Patch(color=STRANDED_COLOUR, label=STRANDED_LABEL))
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8, title="automaton mode",
               title_fontsize=8)
    return _save(fig, data.dir / "battery_modes.png")


def _set_equal_3d(ax, lo, hi) -> None:
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(np.maximum(hi - lo, 1e-9), zoom=0.82)  # zoom < 1 keeps the z label inside the panel


def plot_trajectories(data: RunData) -> Path:
    """3-D trajectory of each agent coloured by time, domain outline (cf. Figs. 13–14, 18)."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    n = max(1, data.n)
    ncols = n if n <= 3 else (4 if n <= 8 else 5)
    nrows = math.ceil(n / ncols)
    fig = plt.figure(figsize=(3.6 * ncols + 0.8, 3.6 * nrows + 0.6), constrained_layout=True)
    lo, hi = _domain_box(data.scenario, data)
    outline = domain_outline(data.scenario, data)
    norm = plt.Normalize(data.t[0], data.t[-1])
    cmap = plt.get_cmap("viridis")
    axes = []
    for i in range(data.n):
        ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
        axes.append(ax)
        for line in outline:
            ax.plot(line[:, 0], line[:, 1], line[:, 2], color="gray", lw=0.6, alpha=0.6)
        p = np.where(data.airborne[:, i, None], data.pos[:, i], np.nan)
        seg = np.stack([p[:-1], p[1:]], axis=1)
        ok = np.all(np.isfinite(seg), axis=(1, 2))
        lc = Line3DCollection(seg[ok], cmap=cmap, norm=norm, lw=1.0)
        lc.set_array(0.5 * (data.t[:-1] + data.t[1:])[ok])
        ax.add_collection(lc)
        ax.scatter([0], [0], [0], marker="^", color="red", s=25, label="charging station O")
        _set_equal_3d(ax, lo, hi)
        ax.set_title(_agent_label(i), fontsize=10)
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.set_major_locator(plt.MaxNLocator(4))
        ax.set_xlabel("x [m]", fontsize=8, labelpad=-2)
        ax.set_ylabel("y [m]", fontsize=8, labelpad=-2)
        ax.set_zlabel("z [m]", fontsize=8, labelpad=-2)
        ax.tick_params(labelsize=7, pad=0)
    if axes:
        sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
        fig.colorbar(sm, ax=axes, shrink=0.7, label="time t [s]", location="right")
        axes[0].legend(loc="upper left", fontsize=7)
    fig.suptitle(f"{data.name}: agent trajectories (airborne only)")
    return _save(fig, data.dir / "trajectories.png")


def chosen_times(t: np.ndarray, k: int = 6) -> np.ndarray:
    """k sample times spread over the run (skipping t = 0, when no footprint is out yet)."""
    if len(t) == 0:
        return t
    idx = np.unique(np.round(np.linspace(0, len(t) - 1, k + 1)[1:]).astype(int))
    return t[idx]


def cross_section_index(data: RunData) -> int:
    """The y index of the run's one cross-section plane: ``slices.npz``'s ``j`` when the run saved
    snapshots, else the simulation's rule (the voxel layer that contains y = 0, the upper one when
    y = 0 is a layer boundary), so ``cross_section.png``, ``sensing.png``, ``slices.npz`` and the
    GIF show the same plane, named by its voxel centres' true y = origin + (j + 0.5) h."""
    src = data.dir / "slices.npz"
    if src.is_file():
        from ..files.results import read_slices

        j = int(read_slices(src)["j"])
        if data.shape is not None and j >= data.shape[1]:
            from ..files.results import ResultsFolderError

            raise ResultsFolderError(f"{src}: j = {j} is outside coverage.npz's grid (ny = {data.shape[1]})")
        return j
    j = np.floor((0.0 - data.origin[1]) / data.spacing[1])
    return int(np.clip(j, 0, data.shape[1] - 1))


def sensing_slice(data: RunData, k_time: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Σ_i S_i over airborne agents at sample ``k_time`` on the voxel layer nearest y = 0: (x, z, S[x, z])."""
    from ..model.reference import Pose, Sensor, sensing

    x, y, z = data.axes()
    j = cross_section_index(data)
    X, Z = np.meshgrid(x, z, indexing="ij")
    pts = np.stack([X.ravel(), np.full(X.size, y[j]), Z.ravel()], axis=1)
    S = np.zeros(X.size)
    for i in range(data.n):
        if not data.airborne[k_time, i]:
            continue
        a = data.agents[i]
        sensor = Sensor(float(a["sensing_range"]), math.radians(float(a["half_angle_deg"])), float(a["mu"]),
                        data.scenario.get("coverage", {}).get("c1_units", "m2") == "normalised")
        if abs(data.pos[k_time, i, 1] - y[j]) > sensor.sensing_range:
            continue
        S += sensing(pts, Pose(data.pos[k_time, i], float(data.yaw[k_time, i])), sensor)
    S = S.reshape(X.shape)
    return x, z, np.ma.masked_where(~data.blocks.plane(j, data.blocks.mask), S)


def plot_sensing(data: RunData, times: np.ndarray | None = None) -> Path:
    """Σ_i S_i of all airborne agents on the plane y = 0 at a few times (cf. Fig. 19)."""
    times = chosen_times(data.t) if times is None else np.asarray(times, dtype=float)
    ks = [int(np.argmin(np.abs(data.t - tt))) for tt in times]
    slices = [sensing_slice(data, k) for k in ks]
    vmax = max([float(s.max()) for *_, s in slices if s.count() and s.max() > 0] or [1.0])
    ncols = min(3, len(ks))
    nrows = math.ceil(len(ks) / ncols)
    x, z, _ = slices[0]
    aspect_h = (z[-1] - z[0]) / max(x[-1] - x[0], 1e-9)
    fig, axs = plt.subplots(nrows, ncols, figsize=(4.2 * ncols + 1, 4.2 * aspect_h * nrows + 1.2),
                            constrained_layout=True, squeeze=False, sharex=True, sharey=True)
    yj = data.axes()[1][cross_section_index(data)]
    im = None
    for ax, k, (x, z, S) in zip(axs.flat, ks, slices):
        ext = (x[0] - data.spacing[0] / 2, x[-1] + data.spacing[0] / 2, z[0] - data.spacing[2] / 2,
               z[-1] + data.spacing[2] / 2)
        im = ax.imshow(S.T, origin="lower", extent=ext, cmap="magma", vmin=0, vmax=vmax, interpolation="nearest")
        ax.set_facecolor("#dddddd")
        near = [i for i in range(data.n) if data.airborne[k, i]
                and abs(data.pos[k, i, 1] - yj) <= float(data.agents[i]["sensing_range"])]
        for i in near:
            ax.plot(data.pos[k, i, 0], data.pos[k, i, 2], "o", ms=3, color="cyan")
            ax.annotate(str(i), (data.pos[k, i, 0], data.pos[k, i, 2]), color="cyan", fontsize=7,
                        xytext=(3, 3), textcoords="offset points")
        n_air = int(data.airborne[k].sum())
        ax.set_title(f"t = {data.t[k]:.0f} s: {n_air} airborne, {len(near)} within R_i of the plane", fontsize=9)
        ax.set_aspect("equal")
    for ax in axs.flat[len(ks):]:
        ax.set_visible(False)
    for ax in axs[-1]:
        ax.set_xlabel("x [m]")
    for ax in axs[:, 0]:
        ax.set_ylabel("z [m]")
    fig.colorbar(im, ax=axs, shrink=0.8, label="sensing quality Σ_i S_i [–]")
    fig.suptitle(f"{data.name}: sensing quality of all agents on the plane y = {_fmt_m(yj)} m "
                 f"(cyan: agents within R_i of it, projected)")
    return _save(fig, data.dir / "sensing.png")


def plot_cross_section(data: RunData) -> Path:
    """The final Q on the plane y = 0, colour scale 0..C* (cf. Fig. 20)."""
    x, y, z = data.axes()
    j = cross_section_index(data)
    b = data.blocks  # the plane from the blocks that cross it: never the dense box
    Qs = np.ma.masked_where(~b.plane(j, b.mask), b.plane(j))
    aspect_h = (z[-1] - z[0]) / max(x[-1] - x[0], 1e-9)
    fig, ax = plt.subplots(figsize=(7.5, 7.5 * aspect_h * 0.85 + 1.2), constrained_layout=True)
    ext = (x[0] - data.spacing[0] / 2, x[-1] + data.spacing[0] / 2, z[0] - data.spacing[2] / 2,
           z[-1] + data.spacing[2] / 2)
    im = ax.imshow(Qs.T, origin="lower", extent=ext, cmap="viridis", vmin=0, vmax=data.c_star,
                   interpolation="nearest")
    ax.set_facecolor("#dddddd")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    covered = float((Qs >= data.c_star).sum()) / max(1, Qs.count())
    ax.set_title(f"{data.name}: coverage level Q on the plane y = {_fmt_m(y[j])} m at t = {data.t[-1]:.0f} s\n"
                 f"(final field; {100 * covered:.1f} % of the slice's voxels at Q ≥ C*)", fontsize=10)
    fig.colorbar(im, ax=ax, shrink=0.9, extend="max", label=f"coverage level Q [–] (C* = {data.c_star:g})")
    return _save(fig, data.dir / "cross_section.png")


# --------------------------------------------------------------------------- entry points


def plot_seed_band(path: Path, bands: list[dict], title: str = "") -> Path:
    """Coverage over seeds (issue 17): per parameter point, the 5–95 % band and the median of the covered
    fraction and of the error reduction, with every seed's curve faint beneath."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 7.2), sharex=True, constrained_layout=True)
    colours = _agent_colours(max(len(bands), 1))
    for ax, key, label in ((axes[0], "covered_fraction", "covered fraction (Q ≥ C*) [%]"),
                           (axes[1], "error_reduction", "error reduction 1 − E/E(0) [%]")):
        for b, c in zip(bands, colours):
            t, d = b["t"], b[key]
            name = ", ".join(f"{k} = {v}" for k, v in b["parameters"].items()) or "all runs"
            for curve in d["curves"]:
                ax.plot(t, 100 * curve, color=c, lw=0.5, alpha=0.25)
            ax.fill_between(t, 100 * d["p5"], 100 * d["p95"], color=c, alpha=0.3,
                            label=f"{name}: 5–95 % over {len(b['seeds'])} seeds")
            ax.plot(t, 100 * d["p50"], color=c, lw=1.8, label=f"{name}: median")
        ax.set_ylabel(label)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("time t [s]")
    axes[1].set_xlim(bands[0]["t"][0], bands[0]["t"][-1])
    # one legend for both panels, below them: inside an axes it covered the curves wherever they ran
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=2 if len(bands) > 1 else 1, fontsize=8,
               frameon=False)
    fig.suptitle(title or "coverage over seeds")
    return _save(fig, Path(path))


def plot_run(run_dir: str | Path) -> list[Path]:
    """All figures for a results folder, listed in its manifest first; returns the paths written (see :data:`FIGURES`)."""
    from ..files.results import record_files

    data = RunData(run_dir)
    record_files(data.dir, [data.dir / name for name, _ in FIGURES])
    out = [plot_coverage(data.dir, data.ts, data.summary)]
    if data.n:
        out += [plot_distances(data), plot_battery_modes(data), plot_trajectories(data)]
    if data.blocks is not None and data.n:
        out.append(plot_sensing(data))
    if data.blocks is not None:
        out.append(plot_cross_section(data))
    if "age_mean" in data.ts:
        record_files(data.dir, [data.dir / PERSISTENT_FIGURE[0]])
        out.append(plot_persistent(data.dir, data.ts, data.summary))
    return out


# --------------------------------------------------------------------------- the paper's Figs. 9–10, side by side

#: the paper's reported coverage times [s] (§4.2, Figs. 9–10; §4.3) and final figures (t [s], %)
PAPER_POINTS = {
    "trial one": {"times": {0.5: 236.0, 0.8: 463.0, 0.9: 1241.0}, "final": (2350.0, 95.6)},
    "trial two": {"times": {0.5: 211.0, 0.8: 511.0, 0.9: 856.0}, "final": (1859.0, 97.4)},
}
#: the three coverage figures of a run, their labels and line colours
COVERAGE_FIGURES = (("sensed_fraction", "sensed fraction (Q > 0)", "tab:orange"),
                    ("error_reduction", "error reduction 1 − E/E(0)", "tab:purple"),
                    ("covered_fraction", "covered fraction (Q ≥ C*)", "tab:green"))


def plot_paper_comparison(runs: "dict[str, str | Path]", out_path: str | Path) -> Path:
    """Our three coverage curves for each run (label → results folder; line style per run) and the
    paper's reported 50/80/90 % times and final coverage of both trials, on one pair of axes."""
    styles = ("-", "--", ":", "-.")
    fig, ax = plt.subplots(figsize=(9, 7.5), constrained_layout=True)
    for (label, run_dir), ls in zip(runs.items(), styles):
        data = RunData(run_dir)
        for key, name, colour in COVERAGE_FIGURES:
            y = np.asarray(data.ts.get(key, np.full(len(data.t), np.nan)), dtype=float)
            ax.plot(data.t, 100 * y, color=colour, ls=ls, lw=1.6, label=f"{label}: {name}")
    for (trial, pts), marker in zip(PAPER_POINTS.items(), ("o", "s")):
        t = list(pts["times"].values()) + [pts["final"][0]]
        y = [100 * k for k in pts["times"]] + [pts["final"][1]]
        ax.plot(t, y, marker=marker, ms=8, ls="none", mfc="none", mec="black", mew=1.6,
                label=f"paper, {trial}: 50/80/90 % at {', '.join(f'{v:.0f}' for v in pts['times'].values())} s, "
                      f"{pts['final'][1]:g} % at {pts['final'][0]:.0f} s")
    for thr in (50, 80, 90):
        ax.axhline(thr, color="gray", lw=0.6, ls=":")
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("coverage [%]")
    ax.set_ylim(0, 100)
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), fontsize=8, ncol=2, frameon=False)
    ax.set_title("Figs. 9–10: the paper's reported coverage and our runs of `experiment`")
    return _save(fig, Path(out_path))


def plot_persistent(run_dir: Path, ts: dict, summary: dict) -> Path:
    """A decaying run: coverage with trailing averages and the steady state; the age of information."""
    t = ts["t"]
    p = summary.get("persistent", {})
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 7.2), sharex=True, constrained_layout=True)
    for key, colour, label in (("covered_fraction", "tab:green", "covered fraction"),
                               ("error_reduction", "tab:purple", "error reduction")):
        ax1.plot(t, 100 * ts[key], color=colour, lw=0.8, alpha=0.5, label=label)
        ax1.plot(t, 100 * ts[f"{key}_avg"], color=colour, lw=2, label=f"{label}, trailing {p.get('window', 0):g} s mean")
        steady = (p.get("steady_state") or {}).get(key)
        if steady:
            ax1.axvline(steady["t"], color=colour, ls="--", lw=1)
            ax1.axhline(100 * steady["level"], color=colour, ls=":", lw=1,
                        label=f"{label} steady from {steady['t']:.0f} s at {100 * steady['level']:.1f} %")
    ax1.set_ylabel("coverage [%]")
    ax1.set_ylim(0, 100)
    ax1.grid(alpha=0.3)
    ax1.legend(loc="lower right", fontsize=8)
    ax2.plot(t, ts["age_mean"], color="tab:blue", label="mean")
    ax2.plot(t, ts["age_p95"], color="tab:orange", label="95th percentile")
    ax2.plot(t, ts["age_max"], color="tab:red", label="max")
    ax2.set_xlabel("time t [s]")
    ax2.set_ylabel("age of information [s]")
    ax2.set_xlim(t[0], t[-1])
    ax2.grid(alpha=0.3)
    ax2.legend(loc="upper left", fontsize=8)
    fig.suptitle(f"{summary.get('scenario', '')}: persistent coverage, δ = {p.get('decay_rate', 0):g} 1/s"
                 + (" (map)" if p.get("decay_map") else ""))
    return _save(fig, run_dir / PERSISTENT_FIGURE[0])
