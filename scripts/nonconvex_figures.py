"""Figures of docs/nonconvex.md (issue 23): the ``building`` scenario's geodesic shells and its flights.

``python scripts/nonconvex_figures.py RUN_DIR [--out docs/figures]``: RUN_DIR is a finished
``taichi-cov run building`` folder (its trajectories.mat). Writes ``nonconvex_shells.png`` (g on the two
storeys with the six agents' equal-volume shell boundaries) and ``nonconvex_flights.png`` (the routes home
from the far corners, and the agents' recorded transfer flights, plan view and side view).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import scipy.io  # noqa: E402

from taichi_cov.domain import build_domain, geodesic_for  # noqa: E402
from taichi_cov.scenario import load_scenario  # noqa: E402


def _slab(f, z):
    k = int(np.floor((z - f.grid.origin[2]) / f.grid.spacing[2]))
    return np.where(f.grid.mask[:, :, k], f.g[:, :, k], np.nan)


def shells(f, sc, out: Path) -> None:
    n = sc.n_agents
    vm = f.volume_map()
    cap = vm.to_r(float(np.cbrt(f.R_D ** 3 / n)))
    b = vm.boundaries(f.R_D, cap, n)
    lo, hi = f.grid.origin, f.grid.upper
    fig, axes = plt.subplots(2, 1, figsize=(10, 8.5), constrained_layout=True)
    for ax, (z, title) in zip(axes, ((1.25, "ground floor, z = 1.25 m"), (5.0, "upper floor, z = 5 m"))):
        g = _slab(f, z)
        im = ax.imshow(g.T, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="viridis", vmin=0, vmax=f.R_D)
        x, y, _ = f.grid.axes()
        ax.contour(x, y, np.ma.masked_invalid(g).T, levels=sorted(b[1:-1]), colors="w", linewidths=1.2)
        ax.contour(x, y, np.ma.masked_invalid(g).T, levels=[b[-1]], colors="r", linewidths=1.5)
        ax.plot(0, 0, "r*", ms=12)
        ax.set_title(f"{title}: g [m] with the shell boundaries R_1..R_4 (white) and R_cr (red)")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.colorbar(im, ax=axes, label="geodesic distance g from O [m]")
    fig.savefig(out / "nonconvex_shells.png", dpi=110)
    plt.close(fig)


def flights(f, run: Path, out: Path) -> None:
    starts = np.array([[11.5, -2.5, 2.5], [-11.5, 2.5, 0.5], [-11.5, -2.5, 6.0], [11.5, 6.5, 6.0], [0.0, -2.5, 6.0]])
    fig, (top, side) = plt.subplots(2, 1, figsize=(10, 8.5), constrained_layout=True)
    lo, hi = f.grid.origin, f.grid.upper
    for ax, (a, b_) in ((top, (0, 1)), (side, (0, 2))):
        k = int(np.floor((1.25 - lo[2]) / f.grid.spacing[2]))  # plan view: the ground floor's walls
        occ = f.grid.mask[:, :, k] if b_ == 1 else f.grid.mask.any(axis=1)
        ax.imshow(occ.T, origin="lower", extent=(lo[a], hi[a], lo[b_], hi[b_]), cmap="Greys", alpha=0.25)
    m = scipy.io.loadmat(str(run / "trajectories.mat"))
    pos, mode = m["pos"], m["mode"]
    names = [str(x[0]) if not isinstance(x, str) else x for x in np.ravel(m["mode_names"])]
    tr = names.index("TRANSFER") if "TRANSFER" in names else 2
    for i in range(pos.shape[1]):
        sel = mode[:, i] == tr
        p = np.where(sel[:, None], pos[:, i], np.nan)
        top.plot(p[:, 0], p[:, 1], ".", ms=2, alpha=0.5, color=f"C{i}")
        side.plot(p[:, 0], p[:, 2], ".", ms=2, alpha=0.5, color=f"C{i}", label=f"agent {i} in transfer (recorded)")
    for s in starts:
        fl = f.flight(s)
        top.plot(fl[:, 0], fl[:, 1], "k-", lw=1.6)
        side.plot(fl[:, 0], fl[:, 2], "k-", lw=1.6)
        top.plot(*s[:2], "ko")
        side.plot(s[0], s[2], "ko")
    side.plot([], [], "k-", label="route home (GeodesicField.flight)")
    for ax in (top, side):
        ax.plot(0, 0, "r*", ms=12)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    side.set_ylabel("z [m]")
    top.set_title("flights home, plan view (grey: the ground floor): through the doors and the stairwell")
    side.set_title("side view (x-z)")
    side.legend(loc="upper left", fontsize=7, ncol=2)
    fig.savefig(out / "nonconvex_flights.png", dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    a = ap.parse_args()
    sc = load_scenario("building")
    f = geodesic_for(sc, build_domain(sc))
    a.out.mkdir(parents=True, exist_ok=True)
    shells(f, sc, a.out)
    flights(f, a.run, a.out)
    print(f"wrote {a.out / 'nonconvex_shells.png'} and {a.out / 'nonconvex_flights.png'}")


if __name__ == "__main__":
    main()
