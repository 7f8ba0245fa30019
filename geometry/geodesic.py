"""Geodesic distance from the station O through the domain's voxels, and the flights along it (issue 23).

In a non-convex domain (rooms joined by doors, a part with bays) the straight line home may cross
a wall, and the Euclidean shells of the paper's partition cut rooms apart. Here the "domain's
distance" is g(p), the length of the shortest path from O to p that stays inside the domain,
computed once per scenario on the voxel grid by second-order fast marching (scikit-fmm; README
deviation 77 has the measured accuracy against 26-neighbour Dijkstra):

* voxels that O cannot reach (6-connected, as the marching stencil) are counted and dropped from
  the grid, hence from E, the covered fraction and the partition;
* the shells are level sets of g; R_D = max g;
* every voxel's *parent* is the neighbour (of 26) down the steepest descent of g, so the parents
  form a tree rooted at O's voxel: the route home of a voxel is its chain of parents, and the route
  between two points goes through their chains' first common voxel;
* a flight follows a route by aiming at the farthest route point it can see along a segment inside
  the domain (with the body's clearance from the walls where there is one): the route smoothed
  into the waypoints the trackers follow, recomputed from the position every step (no state).

Pure NumPy / SciPy / scikit-fmm; nothing is computed at import time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .grid import Grid

__all__ = ["GeodesicField", "VolumeMap", "geodesic_field", "hidden_voxels", "GeodesicInputError", "ROUTE_FACTOR", "narrow_passages"]

#: a smoothed route is at most this factor times g (pinned by the property test; README deviation 78)
ROUTE_FACTOR = 1.05
#: the six partial steps of a diagonal voxel step (axes kept), for the no-corner-cutting tests
_PARTIAL = [np.array(m) for m in ((1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1))]
_OFFSETS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)])


class GeodesicInputError(ValueError):
    """The station cannot reach the domain: ``what`` names the case, the message has the numbers."""

    def __init__(self, what: str, message: str) -> None:
        self.what = what
        super().__init__(message)


def _seeds(grid: Grid) -> np.ndarray:
    """Flat indices of the domain voxels the station O starts from: those whose centre lies within
    one voxel diagonal of O (O sits on the floor, often on a voxel corner)."""
    reach = float(np.linalg.norm(grid.spacing))
    idx = grid.domain_voxels_in_ball(np.zeros(3), reach)
    if len(idx) == 0:
        return np.zeros(0, dtype=np.int64)
    flat = np.flatnonzero(grid.mask.ravel())[idx]
    return flat


@dataclass(frozen=True, eq=False)
class GeodesicField:
    """g on the grid's reachable voxels, the descent tree and the clearance, for one scenario."""

    grid: Grid  #: the domain grid with only the voxels O reaches in ``mask``
    g: np.ndarray  #: float64, grid shape: geodesic distance from O [m], +inf off the reachable voxels
    parent: np.ndarray  #: int64, grid shape: flat index of the next voxel towards O, -1 at the seeds and off
    clearance: np.ndarray  #: float32, grid shape: distance from the voxel centre to the nearest wall [m]
    n_domain: int  #: domain voxels before the unreachable ones were dropped
    unreachable: int  #: domain voxels O cannot reach
    seconds: float = 0.0  #: time to compute

    @property
    def R_D(self) -> float:
        """The largest geodesic distance: the domain radius in this distance."""
        return float(self.g[self.grid.mask].max())

    @property
    def voxel_g(self) -> np.ndarray:
        """g per reachable voxel in ``grid.mask`` order (what a per-voxel kernel payload would hold)."""
        return self.g[self.grid.mask]

    def volume_below(self, r: np.ndarray) -> np.ndarray:
        """Volume of {g <= r} [m^3] (from the voxel counts)."""
        s = np.sort(self.voxel_g)
        return np.searchsorted(s, np.asarray(r, dtype=np.float64), side="right") * self.grid.voxel_volume

    def box_ranges(self, lo: np.ndarray, hi: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
        """(min g, max g) over the reachable voxels of each index box [lo, hi) (rows of (K, 3) ints):
        the geodesic counterpart of ``shells.shell_norm_bounds`` for block and cube selection;
        (+inf, -inf) for a box without a reachable voxel."""
        lo = np.atleast_2d(np.asarray(lo, dtype=np.int64))
        hi = np.atleast_2d(np.asarray(hi, dtype=np.int64))
        g = self.g
        ok = np.isfinite(g)
        gmin = np.where(ok, g, np.inf)
        gmax = np.where(ok, g, -np.inf)
        rmin = np.full(len(lo), np.inf)
        rmax = np.full(len(lo), -np.inf)
        for k, (a, b) in enumerate(zip(np.maximum(lo, 0), np.minimum(hi, g.shape))):
            if np.all(b > a):
                sl = tuple(slice(int(a[d]), int(b[d])) for d in range(3))
                rmin[k], rmax[k] = gmin[sl].min(), gmax[sl].max()
        return rmin, rmax

    def volume_map(self) -> "VolumeMap":
        """The map between g and the volume radius, for equal-volume shells of g."""
        return VolumeMap(np.sort(self.voxel_g))

    def radius_of_volume(self, v: np.ndarray) -> np.ndarray:
        """The smallest r with volume_below(r) >= v (inverse of :meth:`volume_below`)."""
        s = np.sort(self.voxel_g)
        k = np.ceil(np.asarray(v, dtype=np.float64) / self.grid.voxel_volume - 1e-9).astype(np.int64)
        return s[np.clip(k - 1, 0, len(s) - 1)]

    # ------------------------------------------------------------------ lookups
    def _near(self, points: np.ndarray, ring: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """For each point, the reachable voxel v within ``ring`` index steps minimising g(v) + |p - c_v|,
        and that value (inf and -1 where there is none)."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        gr = self.grid
        base = gr.index_of(p)
        r = np.arange(-ring, ring + 1)
        offs = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
        best = np.full(len(p), np.inf)
        arg = np.full(len(p), -1, dtype=np.int64)
        shape = np.asarray(gr.shape)
        gflat = self.g.ravel()
        for o in offs:
            ijk = base + o
            ok = np.all((ijk >= 0) & (ijk < shape), axis=1)
            flat = np.where(ok, np.ravel_multi_index(tuple(np.clip(ijk, 0, shape - 1).T), gr.shape), 0)
            c = gr.origin + (ijk + 0.5) * gr.spacing
            val = np.where(ok, gflat[flat] + np.linalg.norm(p - c, axis=1), np.inf)
            better = val < best
            best[better] = val[better]
            arg[better] = flat[better]
        return arg, best

    def _start(self, p: np.ndarray) -> int:
        """The voxel a route from p starts at: its own when reachable, else the best adjacent one (a ring
        of 1 cannot cross a wall of one voxel), else the best within two."""
        ijk = self.grid.index_of(p)
        if np.all((ijk >= 0) & (ijk < np.asarray(self.grid.shape))) and self.grid.mask[tuple(ijk)]:
            return int(np.ravel_multi_index(tuple(ijk), self.grid.shape))  # its own voxel: no corner cut
        a = int(self._near(p[None, :], 1)[0][0])
        return a if a >= 0 else int(self._near(p[None, :], 2)[0][0])

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """g at arbitrary points, shape (n,): the best of the nearby voxels' g plus the straight step to them."""
        arg, best = self._near(points, 1)
        miss = arg < 0
        if miss.any():
            arg2, best2 = self._near(np.atleast_2d(points)[miss], 2)
            best[miss] = best2
        return best

    def centre(self, flat: np.ndarray) -> np.ndarray:
        ijk = np.stack(np.unravel_index(np.asarray(flat, dtype=np.int64), self.grid.shape), -1)
        return self.grid.origin + (ijk + 0.5) * self.grid.spacing

    def chain(self, flat: int) -> np.ndarray:
        """Flat indices from voxel ``flat`` along the parents to a seed (inclusive)."""
        out = [int(flat)]
        par = self.parent.ravel()
        limit = self.grid.mask.size
        while par[out[-1]] >= 0 and len(out) <= limit:
            out.append(int(par[out[-1]]))
        return np.asarray(out, dtype=np.int64)

    def route(self, p: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """The unsmoothed route from p to ``goal`` (None: O) as points: p, voxel centres, goal."""
        p = np.asarray(p, dtype=np.float64).reshape(3)
        a = self._start(p)
        if a < 0:
            return np.stack([p, np.zeros(3) if goal is None else np.asarray(goal, dtype=np.float64)])
        ca = self.chain(a)
        if goal is None:
            return np.vstack([p, self.centre(ca), np.zeros(3)])
        goal = np.asarray(goal, dtype=np.float64).reshape(3)
        b = self._start(goal)
        if b < 0:
            return np.vstack([p, self.centre(ca), np.zeros(3), goal])
        cb = self.chain(b)
        common = np.flatnonzero(np.isin(ca, cb))
        if len(common):  # through the first common voxel of the two chains (the tree's meeting point)
            k = int(common[0])
            m = int(np.flatnonzero(cb == ca[k])[0])
            vox = np.concatenate([ca[:k + 1], cb[:m][::-1]])
            return np.vstack([p, self.centre(vox), goal])
        return np.vstack([p, self.centre(ca), np.zeros(3), self.centre(cb[::-1]), goal])

    # ------------------------------------------------------------------ visibility
    def visible(self, a: np.ndarray, b: np.ndarray, clearance: float = 0.0) -> np.ndarray:
        """For segment pairs a[k] -> b[k]: whether every sample (step h_min / 2) lies in a reachable voxel
        with at least ``clearance`` to the walls (within half a voxel diagonal of O, O's own corner, any point counts)."""
        a = np.atleast_2d(np.asarray(a, dtype=np.float64))
        b = np.atleast_2d(np.asarray(b, dtype=np.float64))
        a, b = np.broadcast_arrays(a, b)
        gr = self.grid
        step = 0.5 * float(gr.spacing.min())
        n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step).astype(np.int64))
        out = np.ones(len(a), dtype=bool)
        near_o = 0.5 * float(np.linalg.norm(gr.spacing))
        for s in range(0, len(a), 256):
            sl = slice(s, s + 256)
            kmax = int(n[sl].max())
            t = np.arange(kmax + 1)[None, :] / n[sl][:, None]  # (m, kmax + 1)
            valid = t <= 1.0
            t = np.minimum(t, 1.0)
            pts = a[sl][:, None, :] + t[..., None] * (b[sl] - a[sl])[:, None, :]
            ijk = np.floor((pts - gr.origin) / gr.spacing).astype(np.int64)
            near = np.linalg.norm(pts, axis=-1) <= near_o
            ok = self._free(ijk, clearance) | near | ~valid
            # between two samples the segment may change voxel on several axes: the voxels it can brush on
            # the way (each partial step) must be free too, so no corner is cut (conservative)
            dv = ijk[:, 1:] - ijk[:, :-1]
            pair_ok = ~(valid[:, 1:] & ~near[:, 1:] & ~near[:, :-1])
            for sel in _PARTIAL:
                pair_ok_s = self._free(ijk[:, :-1] + dv * sel, clearance)
                ok[:, 1:] &= pair_ok | pair_ok_s
            out[sl] = np.all(ok, axis=1)
        return out

    def _free(self, ijk: np.ndarray, clearance: float) -> np.ndarray:
        """Whether voxel indices (..., 3) are reachable voxels (with ``clearance``, if > 0)."""
        gr = self.grid
        shape = np.asarray(gr.shape)
        inb = np.all((ijk >= 0) & (ijk < shape), axis=-1)
        flat = np.ravel_multi_index(tuple(np.moveaxis(np.clip(ijk, 0, shape - 1), -1, 0)), gr.shape)
        ok = inb & gr.mask.ravel()[flat]
        if clearance > 0:
            ok &= self.clearance.ravel()[flat] >= clearance
        return ok

    def next_points(self, positions: np.ndarray, goals: np.ndarray, clearance: np.ndarray,
                    horizon: float = math.inf) -> np.ndarray:
        """Where each agent should aim now to reach its goal inside the domain: the goal when it is in
        sight, else the farthest point of its route in sight (with ``clearance`` if possible, then without),
        else the route's next voxel. The route smoothed one segment at a time."""
        P = np.atleast_2d(np.asarray(positions, dtype=np.float64))
        G = np.atleast_2d(np.asarray(goals, dtype=np.float64))
        out = G.copy()
        c = np.broadcast_to(np.asarray(clearance, dtype=np.float64), (len(P),))
        for k in range(len(P)):
            out[k] = self.next_point(P[k], G[k], float(c[k]), horizon)
        return out

    def next_point(self, p: np.ndarray, goal: np.ndarray | None, clearance: float = 0.0,
                   horizon: float = math.inf) -> np.ndarray:
        """:meth:`next_points` for one agent (``goal`` None or O: home)."""
        p = np.asarray(p, dtype=np.float64).reshape(3)
        goal_pt = np.zeros(3) if goal is None else np.asarray(goal, dtype=np.float64).reshape(3)
        if self.visible(p, goal_pt, clearance)[0]:
            return goal_pt.copy()
        home = goal is None or not np.any(goal_pt)
        r = self.route(p, None if home else goal_pt)[1:]
        d = np.linalg.norm(r - p, axis=1)
        cand = r[(d <= horizon) & (d > 0.25 * float(self.grid.spacing.min()))]  # a point ahead, in reach
        if len(cand) == 0:
            return goal_pt.copy() if len(r) == 0 else r[0].copy()
        if clearance > 0:
            vis = np.flatnonzero(self.visible(np.broadcast_to(p, cand.shape), cand, clearance))
            if len(vis):
                return self._slide(p, cand, int(vis[-1]), clearance, goal_pt)
        if self.visible(p, goal_pt, 0.0)[0]:
            return goal_pt.copy()
        vis = np.flatnonzero(self.visible(np.broadcast_to(p, cand.shape), cand, 0.0))
        if not len(vis):
            return cand[0].copy()
        return self._slide(p, cand, int(vis[-1]), 0.0, goal_pt)

    def _slide(self, p: np.ndarray, cand: np.ndarray, k: int, clearance: float, goal: np.ndarray) -> np.ndarray:
        """From the farthest route point in sight, slide on along the route's next leg (towards the next
        point, or the goal) as far as p still sees (bisection): the carrot cuts the voxel centres' corners."""
        a = cand[k]
        b = cand[k + 1] if k + 1 < len(cand) else goal
        lo, hi = 0.0, 1.0
        if self.visible(p, b, clearance)[0]:
            return b.copy()
        for _ in range(6):
            mid = 0.5 * (lo + hi)
            if self.visible(p, a + mid * (b - a), clearance)[0]:
                lo = mid
            else:
                hi = mid
        return a + lo * (b - a)

    def flight(self, p: np.ndarray, goal: np.ndarray | None = None, clearance: float = 0.0,
               step: float | None = None, max_steps: int = 100_000) -> np.ndarray:
        """The polyline an agent flies from p by pure pursuit: steps of ``step`` (default half the smallest
        voxel edge) towards :meth:`next_point`, recomputed after every step, as the protocol does every
        time step; the last leg ends on the goal. For tests and figures."""
        h = 0.5 * float(self.grid.spacing.min()) if step is None else float(step)
        pts = [np.asarray(p, dtype=np.float64).reshape(3)]
        goal_pt = np.zeros(3) if goal is None else np.asarray(goal, dtype=np.float64).reshape(3)
        for _ in range(max_steps):
            cur = pts[-1]
            if np.allclose(cur, goal_pt):
                break
            nxt = self.next_point(cur, goal, clearance)
            d = float(np.linalg.norm(nxt - cur))
            if d <= 1e-12:
                break
            pts.append(nxt.copy() if d <= h else cur + (h / d) * (nxt - cur))
        return np.asarray(pts)


@dataclass(frozen=True, eq=False)
class VolumeMap:
    """r <-> u(r) = R_D (V(r) / V_D)^(1/3), V(r) the volume of {g <= r} counted in voxels: u's balls grow
    as u^3, so eq. 30's cap and eq. 33-36's equal volumes hold in u as printed (README deviation 78)."""

    sorted_g: np.ndarray  #: g of every reachable voxel, ascending

    @property
    def R_D(self) -> float:
        return float(self.sorted_g[-1])

    def to_u(self, r: float) -> float:
        n = len(self.sorted_g)
        return self.R_D * float(np.cbrt(np.searchsorted(self.sorted_g, r, side="right") / n))

    def to_r(self, u: float) -> float:
        """The smallest voxel value of g whose ball holds the volume fraction (u / R_D)^3."""
        n = len(self.sorted_g)
        f = min(1.0, max(0.0, u / self.R_D))
        k = int(math.ceil(n * (f * f * f) - 1e-9))  # f·f·f, not pow: the same bits everywhere (issue 34)
        return 0.0 if k <= 0 else float(self.sorted_g[min(k, n) - 1])

    def boundaries(self, R_D: float, r_cr: float, n: int) -> np.ndarray:
        """(R_D, R_1, .., R_{n-2}, R_cr) in g: eq. 34 solved in u, mapped back (R_D and R_cr kept exactly)."""
        from .shells import shell_radii

        inner = [self.to_r(u) for u in shell_radii(R_D, self.to_u(r_cr), n)]
        b = np.array([R_D, *inner, r_cr])
        return np.maximum.accumulate(b[::-1])[::-1]  # non-increasing even where voxel values tie


def geodesic_field(grid: Grid, order: int = 2) -> GeodesicField:
    """g from O on ``grid`` (README deviation 77): 6-connected reachability, fast marching of order
    ``order`` (scikit-fmm) with O's neighbourhood as the source, the parent tree and the clearance.

    Raises :class:`GeodesicInputError` when no domain voxel is near O (``nothing_reachable``).
    """
    import time

    import skfmm
    from scipy import ndimage

    t0 = time.perf_counter()
    mask = grid.mask
    n_domain = int(mask.sum())
    seeds = _seeds(grid)
    if len(seeds) == 0:
        raise GeodesicInputError("nothing_reachable", f"no domain voxel centre lies within "
                                 f"{float(np.linalg.norm(grid.spacing)):.3g} m of the station O "
                                 f"({n_domain} domain voxels)")
    labels, _ = ndimage.label(mask)  # 6-connectivity: the marching stencil's
    keep = np.unique(labels.ravel()[seeds])
    reach = np.isin(labels, keep[keep > 0])
    del labels
    unreachable = n_domain - int(reach.sum())
    x, y, z = grid.axes()
    h = grid.spacing
    seed_ijk = np.stack(np.unravel_index(seeds, grid.shape), -1)
    r0 = float(np.linalg.norm(grid.origin + (seed_ijk + 0.5) * h, axis=1).max()) + 0.25 * float(h.min())
    dist_o = np.sqrt(x[:, None, None] ** 2 + y[None, :, None] ** 2 + z[None, None, :] ** 2)
    phi = np.ma.MaskedArray(dist_o - r0, ~reach)
    if not np.any(phi.filled(1.0) < 0):
        raise GeodesicInputError("nothing_reachable", "the station O has no reachable voxel to start from")
    try:
        d = skfmm.distance(phi, dx=[float(v) for v in h], order=order)
    except ValueError as exc:  # "no zero contour": what O reaches lies wholly inside its source ball (issue 31)
        raise GeodesicInputError("nothing_reachable", f"the domain voxels the station O reaches all lie within "
                                 f"{r0:.3g} m of it: the station is cut off from the rest of the domain "
                                 f"(scikit-fmm: {' '.join(str(exc).split())})") from None
    g = np.where(reach, np.ma.filled(d, np.inf) + r0, np.inf)
    inner = reach & (dist_o - r0 < 0)
    g[inner] = dist_o[inner]  # inside the source ball: the straight distance to O
    g[~np.isfinite(g) & reach] = np.inf
    del dist_o, phi, d
    parent = _parents(g, inner, h)
    padded = np.pad(reach, 1)
    clear = ndimage.distance_transform_edt(padded, sampling=h)[1:-1, 1:-1, 1:-1] - 0.5 * float(h.min())
    clear = np.where(reach, clear, 0.0).astype(np.float32)
    rgrid = Grid(grid.origin, grid.spacing, reach)
    for a in (g, parent, clear):
        a.flags.writeable = False
    return GeodesicField(rgrid, g, parent, clear, n_domain, unreachable, time.perf_counter() - t0)


def _parents(g: np.ndarray, roots: np.ndarray, h: np.ndarray) -> np.ndarray:
    """For each reachable voxel the neighbour of steepest descent of g (largest drop per metre);
    -1 at the roots, off the domain, and (never seen, counted by tests) where no neighbour is lower."""
    shape = g.shape
    best = np.zeros(shape)
    parent = np.full(shape, -1, dtype=np.int64)
    flat = np.arange(g.size, dtype=np.int64).reshape(shape)
    gp = np.pad(g, 1, constant_values=np.inf)
    fp = np.pad(flat, 1, constant_values=-1)
    fin = np.pad(np.isfinite(g), 1)
    for o in _OFFSETS:
        sl = tuple(slice(1 + o[d], 1 + o[d] + shape[d]) for d in range(3))
        gn = gp[sl]
        # no corner cutting: a diagonal step needs every voxel it brushes (each partial offset) reachable
        side = np.ones(shape, dtype=bool)
        nz = np.flatnonzero(o)
        for k in range(1, 1 << len(nz)):
            s = np.zeros(3, dtype=np.int64)
            for j, ax in enumerate(nz):
                if (k >> j) & 1:
                    s[ax] = o[ax]
            if np.array_equal(s, o):
                continue
            side &= fin[tuple(slice(1 + s[d], 1 + s[d] + shape[d]) for d in range(3))]
        gn = np.where(side, gn, np.inf)
        with np.errstate(invalid="ignore"):
            slope = (g - gn) / float(np.linalg.norm(o * h))
        better = np.isfinite(gn) & np.isfinite(g) & (slope > best)
        best[better] = slope[better]
        parent[better] = fp[sl][better]
    parent[roots | ~np.isfinite(g)] = -1
    return parent


def hidden_voxels(domain, grid: Grid) -> int:
    """How many domain voxels do not see O along a segment inside the domain (0: star-shaped from O,
    the condition of ``domain.distance = "norm"``). Samples every h_min / 2 in the grid's mask; the
    last half voxel diagonal before O always counts as inside (O sits on the floor, often on a voxel corner)."""
    idx = np.flatnonzero(grid.mask.ravel())
    centres = grid.centres().reshape(-1, 3)[idx]
    step = 0.5 * float(grid.spacing.min())
    near_o = 0.5 * float(np.linalg.norm(grid.spacing))
    shape = np.asarray(grid.shape)
    mask = grid.mask.ravel()
    hidden = 0
    for s in range(0, len(centres), 4096):
        c = centres[s:s + 4096]
        L = np.linalg.norm(c, axis=1)
        n = np.maximum(1, np.ceil(L / step).astype(np.int64))
        kmax = int(n.max())
        for k0 in range(0, kmax + 1, 64):  # along the segment in blocks of 64 samples
            t = np.arange(k0, min(k0 + 64, kmax + 1))[None, :] / n[:, None]
            valid = t <= 1.0
            pts = c[:, None, :] * (1.0 - np.minimum(t, 1.0))[..., None]
            ijk = np.floor((pts - grid.origin) / grid.spacing).astype(np.int64)
            inb = np.all((ijk >= 0) & (ijk < shape), axis=-1)
            flat = np.ravel_multi_index(tuple(np.moveaxis(np.clip(ijk, 0, shape - 1), -1, 0)), grid.shape)
            ok = (inb & mask[flat]) | (np.linalg.norm(pts, axis=-1) <= near_o) | ~valid
            bad = ~np.all(ok, axis=1)
            if bad.any():
                hidden += int(bad.sum())
                keep = ~bad
                c, n = c[keep], n[keep]
                if len(c) == 0:
                    break
    return hidden


def narrow_passages(geo: GeodesicField, width: float) -> int:
    """How many reachable voxels lie beyond a passage narrower than ``width`` [m] from O (README deviation 99).

    The horizontal width at a voxel is estimated per z layer as 2 d − h, d the distance from its centre to
    the nearest voxel centre outside the domain (x, y only: floors and ceilings do not narrow a door),
    h the larger of the x and y spacings (so a passage of k voxels reads (k − 1) h to k h wide). The
    voxels whose estimate reaches ``width`` (the wide ones) and that connect (6-connected, through wide
    voxels) to one within two voxel diagonals of O are served; the other wide voxels are counted: an
    agent there has a way home only through a passage two agents cannot pass in. (Voxels by a wall are
    not wide, and not counted: they are not a passage.)"""
    from scipy import ndimage

    gr = geo.grid
    mask = gr.mask
    h = gr.spacing
    padded = np.pad(mask, ((1, 1), (1, 1), (0, 0)))
    d = np.zeros(mask.shape)
    for k in range(mask.shape[2]):
        d[:, :, k] = ndimage.distance_transform_edt(padded[:, :, k], sampling=h[:2])[1:-1, 1:-1]
    wide = mask & (2.0 * d - float(max(h[0], h[1])) >= width - 1e-9)
    labels, _ = ndimage.label(wide)
    near_o = gr.domain_voxels_in_ball(np.zeros(3), 2.0 * float(np.linalg.norm(h)))
    flat = np.flatnonzero(mask.ravel())[near_o]
    keep = np.unique(labels.ravel()[flat])
    served = np.isin(labels, keep[keep > 0])
    return int(np.count_nonzero(wide & ~served))
