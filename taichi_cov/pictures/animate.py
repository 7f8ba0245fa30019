"""GIFs of a results folder: the agents over time (top and side view) and Q on the plane y = 0 over time.

``taichi-cov animate RUN_DIR [--cross-section]``. Reads the folder through :class:`~taichi_cov.files.results.RunData`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .plots import _agent_colours, _agent_label, _domain_box, _fmt_m, outline_2d, plt
from ..files.results import RunData, atomic_write_bytes, read_slices


def _frame_indices(n: int, max_frames: int) -> np.ndarray:
    """At most ``max_frames`` indices spread evenly over 0..n−1, first and last included."""
    return np.unique(np.round(np.linspace(0, n - 1, min(max_frames, n))).astype(int))


def _write_gif(fig, draw, frames, path: Path, fps: int, moving: list, dpi: int = 70) -> Path:
    """Draw ``frames`` one by one with ``draw(k)`` into a GIF at ``path`` and close the figure.

    Blitted: everything but the ``moving`` artists (the ones ``draw`` changes) is rendered once,
    each frame restores that background and draws only the moving artists, and the frames share
    one 256-colour palette taken from the last frame, so a frame costs a few milliseconds instead
    of a full figure draw and a GIF quantisation.
    """
    from PIL import Image

    fig.set_dpi(dpi)
    draw(frames[-1])
    fig.canvas.draw()
    fig.set_layout_engine("none")  # freeze the layout: constrained layout per frame is slow
    for a in moving:
        a.set_animated(True)
    canvas = fig.canvas
    canvas.draw()  # the background, without the moving artists
    background = canvas.copy_from_bbox(fig.bbox)

    def render(k) -> Image.Image:
        draw(k)
        canvas.restore_region(background)
        for a in moving:
            fig.draw_artist(a)
        return Image.frombuffer("RGBA", canvas.get_width_height(), bytes(canvas.buffer_rgba()), "raw", "RGBA", 0, 1
                                ).convert("RGB")

    palette = render(frames[-1]).quantize(colors=255, method=Image.Quantize.MEDIANCUT)
    images = [render(k).quantize(palette=palette, dither=Image.Dither.NONE) for k in frames]
    plt.close(fig)
    import io


    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def animate_run(run_dir: str | Path, out: str | Path | None = None, max_frames: int = 150, fps: int = 10) -> Path:
    """A GIF of the agents' positions over time: top view (x–y) and side view (x–z) with the domain outline.

    The Q cross-section over time is :func:`animate_cross_section` (``taichi-cov animate --cross-section``).
    """
    data = RunData(run_dir)
    path = Path(out) if out is not None else data.dir / "agents.gif"
    T = len(data.t)
    frames = _frame_indices(T, max_frames)
    lo, hi = _domain_box(data.scenario, data)
    pad = 0.04 * np.max(hi - lo)
    fig, (ax_top, ax_side) = plt.subplots(1, 2, figsize=(9, 4.4), constrained_layout=True,
                                          gridspec_kw={"width_ratios": [1, (hi[0] - lo[0]) / max(hi[1] - lo[1], 1e-9)]})
    for ax, (a, b), (la, lb) in ((ax_top, (0, 1), ("x [m]", "y [m]")), (ax_side, (0, 2), ("x [m]", "z [m]"))):
        for line in outline_2d(data.scenario, data, a, b):
            ax.plot(line[:, 0], line[:, 1], color="gray", lw=0.7, alpha=0.7)
        ax.plot(0, 0, "^", color="red", ms=6)
        ax.set_xlim(lo[a] - pad, hi[a] + pad)
        ax.set_ylim(lo[b] - pad, hi[b] + pad)
        ax.set_aspect("equal")
        ax.set_xlabel(la)
        ax.set_ylabel(lb)
        ax.grid(alpha=0.3)
    ax_top.set_title("top view")
    ax_side.set_title("side view")
    colours = _agent_colours(data.n)
    tail = max(1, T // 20)
    artists = []
    for i in range(data.n):
        row = []
        for ax, (a, b) in ((ax_top, (0, 1)), (ax_side, (0, 2))):
            (trail,) = ax.plot([], [], "-", color=colours[i], lw=1, alpha=0.6)
            (dot,) = ax.plot([], [], "o", color=colours[i], ms=5, label=_agent_label(i) if a == 0 and b == 1 else None)
            row.append((trail, dot, a, b))
        artists.append(row)
    if data.n <= 10:
        ax_top.legend(loc="upper right", fontsize=6, framealpha=0.7, markerscale=0.8)
    title = fig.suptitle("")

    def draw(k):
        s = max(0, k - tail)
        for i, row in enumerate(artists):
            p = np.where(data.airborne[s:k + 1, i, None], data.pos[s:k + 1, i], np.nan)
            for trail, dot, a, b in row:
                trail.set_data(p[:, a], p[:, b])
                dot.set_data(data.pos[k:k + 1, i, a], data.pos[k:k + 1, i, b])
                dot.set_alpha(1.0 if data.airborne[k, i] else 0.25)
        title.set_text(f"{data.name}: t = {data.t[k]:.0f} s, {int(data.airborne[k].sum())} of {data.n} airborne")
    moving = [x for row in artists for t_, d_, *_ in row for x in (t_, d_)] + [title]
    return _write_gif(fig, draw, frames, path, fps, moving)


def animate_cross_section(run_dir: str | Path, out: str | Path | None = None, max_frames: int = 150,
                          fps: int = 5) -> Path:
    """A GIF of Q on the plane y = 0 over time (cf. Fig. 20), from ``slices.npz`` (one frame per
    snapshot, at most ``max_frames``), with the airborne agents within R_i of the plane projected."""
    data = RunData(run_dir)
    src = data.dir / "slices.npz"
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no cross-section snapshots (run with time.snapshot_every > 0)")
    z = read_slices(src)
    t, Q, mask = z["t"], z["Q"], z["mask"]
    origin, spacing, y0 = z["origin"], z["spacing"], z["y"]
    path = Path(out) if out is not None else data.dir / "cross_section.gif"
    frames = _frame_indices(len(t), max_frames)
    nx, nz = Q.shape[1], Q.shape[2]
    ext = (origin[0], origin[0] + nx * spacing[0], origin[2], origin[2] + nz * spacing[2])
    aspect_h = (ext[3] - ext[2]) / max(ext[1] - ext[0], 1e-9)
    fig, ax = plt.subplots(figsize=(7.0, 7.0 * aspect_h * 0.85 + 1.2), constrained_layout=True)
    im = ax.imshow(np.ma.masked_where(~mask, Q[frames[0]]).T, origin="lower", extent=ext, cmap="viridis",
                   vmin=0, vmax=data.c_star, interpolation="nearest")
    ax.set_facecolor("#dddddd")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    fig.colorbar(im, ax=ax, shrink=0.9, extend="max", label=f"coverage level Q [–] (C* = {data.c_star:g})")
    (dots,) = ax.plot([], [], "o", color="cyan", ms=5, mec="black", mew=0.5)
    title = ax.set_title("", fontsize=10)
    R = np.array([a.get("sensing_range", 0.0) for a in data.agents]) if data.n else np.zeros(0)

    def draw(k):
        im.set_data(np.ma.masked_where(~mask, Q[k]).T)
        covered = float((Q[k][mask] >= data.c_star).mean()) if mask.any() else 0.0
        if data.n:
            row = min(int(np.searchsorted(data.t, t[k], side="right")) - 1, len(data.t) - 1)
            p = data.pos[max(row, 0)]
            near = data.airborne[max(row, 0)] & (np.abs(p[:, 1] - y0) <= R)
            dots.set_data(p[near, 0], p[near, 2])
        title.set_text(f"{data.name}: Q on the plane y = {_fmt_m(y0)} m, t = {t[k]:.0f} s "
                       f"({100 * covered:.1f} % of the slice at Q ≥ C*)")

    return _write_gif(fig, draw, frames, path, fps, [im, dots, title])
