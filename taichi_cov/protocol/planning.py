"""Waypoint planning's reads of the coverage field, by block and by cube (eq. 24, 48, 51).

An agent entering global coverage needs, per cube D^j of the cube grid, sums over the domain
voxels of its shell inner < ρ ≤ outer: Σ min(C*, Q̂_i), how many voxels that sum saw, how many of
them have Q̂_i < C* (eq. 48), and the sum and count of the voxel centres (the subdomain-truncated
waypoints, README deviation 16). Q̂_i is Q raised to C* in the avoidance balls of the other agents
(eq. 24); those voxels count as Q̂_i ≥ C*, like every voxel outside the shell (eq. 29, 38), so the
sums skip them. :func:`cube_sums` computes them from the shell's blocks only — blocks whose ρ range
meets the shell — with Q read through ``read_q(ijk)``; the Taichi kernel in
:mod:`taichi_cov.kernels.planning` computes the same on the field's own blocks. Eq. 51's arrival yaw
reads only the shell voxels within R_i of p_* (:func:`arrival_points`).

Nothing here is kept per domain voxel: a :class:`ShellBlocks` holds three numbers per block.
With ``domain.distance = "geodesic"`` (issue 23) ρ is g of a :class:`geometry.geodesic.GeodesicField`
(``geodesic``): block ranges from :meth:`~geometry.geodesic.GeodesicField.box_ranges`, a voxel's ρ read
from its table of g; the Taichi kernel computes ρ from the position, so it is not used then.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry.cubes import CubeGrid
from geometry.grid import Grid
from geometry.shells import shell_norm, shell_norm_bounds

#: edge of a planning block in voxels (NumPy path)
PLAN_BLOCK = 8
#: relative and absolute widening of a block's ρ range (its bounds are computed, not exact)
_RHO_SLACK = 1e-9


@dataclass(frozen=True)
class CubeSums:
    """Per-cube sums over a shell's domain voxels (each array has one entry per cube)."""

    capped: np.ndarray  #: Σ min(C*, Q) over the shell voxels outside every avoidance ball
    listed: np.ndarray  #: how many voxels ``capped`` summed
    short: np.ndarray  #: how many of them have Q < C*
    coord_sums: np.ndarray  #: (N_c, 3) Σ of the centres of all the cube's shell voxels
    counts: np.ndarray  #: how many shell voxels the cube holds

    def weights(self, cubes: CubeGrid, c_star: float) -> np.ndarray:
        """Eq. 48 on Q̂_i (see :meth:`CubeGrid.weights_from_sums`)."""
        return cubes.weights_from_sums(self.capped, self.listed, self.short, c_star)


class ShellBlocks:
    """The grid's blocks of ``PLAN_BLOCK``³ voxels that hold a domain voxel, with the ρ range of their
    voxel centres: a shell's voxels lie in the blocks whose range meets it. Built one slab at a time.
    ``geodesic`` (issue 23): ρ is that field's g per voxel, not the shell norm."""

    def __init__(self, grid: Grid, domain, block: int = PLAN_BLOCK, geodesic=None) -> None:
        self.grid, self.domain, self.block, self.geodesic = grid, domain, int(block), geodesic
        B = self.block
        nb = tuple(-(-n // B) for n in grid.shape)
        coords = []
        for bi in range(nb[0]):
            slab = grid.mask[bi * B:(bi + 1) * B]
            pad = np.zeros((B, nb[1] * B, nb[2] * B), dtype=bool)
            pad[: slab.shape[0], : slab.shape[1], : slab.shape[2]] = slab
            occ = pad.reshape(B, nb[1], B, nb[2], B).any(axis=(0, 2, 4))
            jk = np.argwhere(occ)
            coords.append(np.column_stack([np.full(len(jk), bi), jk]))
        self.coords = np.concatenate(coords).astype(np.int64) if coords else np.zeros((0, 3), np.int64)
        first = self.coords * B
        last = np.minimum(first + B, grid.shape) - 1
        if geodesic is None:
            lo = grid.origin + (first + 0.5) * grid.spacing
            hi = grid.origin + (last + 0.5) * grid.spacing
            rmin, rmax = shell_norm_bounds(domain, lo, hi)
        else:
            rmin, rmax = geodesic.box_ranges(first, last + 1)
        self.rho_min = rmin * (1 - _RHO_SLACK) - _RHO_SLACK
        self.rho_max = rmax * (1 + _RHO_SLACK) + _RHO_SLACK

    def select(self, inner: float, outer: float) -> np.ndarray:
        """Indices (into :attr:`coords`) of the blocks that may hold a voxel with inner < ρ ≤ outer."""
        return np.flatnonzero((self.rho_max > inner) & (self.rho_min <= outer))

    def shell_voxels(self, inner: float, outer: float) -> "tuple[np.ndarray, np.ndarray]":
        """The shell's domain voxels: (M, 3) int32 indices, block after block, and their centres (M, 3)."""
        g, B = self.grid, self.block
        sel = self.coords[self.select(inner, outer)]
        local = np.stack(np.meshgrid(*(np.arange(B),) * 3, indexing="ij"), -1).reshape(-1, 3)
        out_ijk, out_c = [], []
        for a in range(0, len(sel), 256):  # 256 blocks (128 Ki voxels) at a time
            ijk = (sel[a:a + 256, None, :] * B + local[None]).reshape(-1, 3)
            ijk = ijk[np.all(ijk < g.shape, axis=1)]
            ijk = ijk[g.mask[ijk[:, 0], ijk[:, 1], ijk[:, 2]]]
            c = g.origin + (ijk + 0.5) * g.spacing
            rho = voxel_rho(self.domain, self.geodesic, ijk, c)
            s = (rho > inner) & (rho <= outer)
            out_ijk.append(ijk[s].astype(np.int32))
            out_c.append(c[s])
        if not out_ijk:
            return np.zeros((0, 3), np.int32), np.zeros((0, 3))
        return np.concatenate(out_ijk), np.concatenate(out_c)


def voxel_rho(domain, geodesic, ijk: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """ρ of domain voxels (indices (M, 3), centres (M, 3)): the shell norm of the centres, or the voxels' g."""
    if geodesic is None:
        return shell_norm(domain, centres)
    return geodesic.g[ijk[:, 0], ijk[:, 1], ijk[:, 2]]


def in_balls(points: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Which points (M, 3) lie in at least one closed ball (centres (K, 3), radii (K,)); K at a time ≤ 64."""
    hit = np.zeros(len(points), dtype=bool)
    for a in range(0, len(centres), 64):
        c = centres[a:a + 64]
        d2 = ((points[:, 0, None] - c[None, :, 0]) ** 2 + (points[:, 1, None] - c[None, :, 1]) ** 2
              + (points[:, 2, None] - c[None, :, 2]) ** 2)
        r = radii[a:a + 64]
        hit |= np.any(d2 <= (r * r)[None, :], axis=1)
    return hit


def cube_sums(blocks: ShellBlocks, cubes: CubeGrid, inner: float, outer: float, ball_centres: np.ndarray,
              ball_radii: np.ndarray, c_star: float, read_q) -> CubeSums:
    """:class:`CubeSums` of the shell inner < ρ ≤ outer from its blocks, Q read with ``read_q(ijk)`` (NumPy)."""
    ijk, cen = blocks.shell_voxels(inner, outer)
    lab = cubes.cube_of(ijk)
    n = cubes.n_cubes
    counts = np.bincount(lab, minlength=n)
    coord_sums = np.stack([np.bincount(lab, weights=cen[:, d], minlength=n) for d in range(3)], axis=1)
    keep = ~in_balls(cen, ball_centres, ball_radii) if len(ball_radii) else np.ones(len(ijk), dtype=bool)
    q = read_q(ijk[keep])
    lk = lab[keep]
    return CubeSums(capped=np.bincount(lk, weights=np.minimum(c_star, q), minlength=n),
                    listed=np.bincount(lk, minlength=n),
                    short=np.bincount(lk, weights=(q < c_star).astype(np.float64), minlength=n),
                    coord_sums=coord_sums, counts=counts)


def arrival_geometry(grid: Grid, domain, p_star, radius: float, inner: float, outer: float, geodesic=None
                     ) -> "tuple[np.ndarray, np.ndarray]":
    """The shell's domain voxels within ``radius`` of ``p_star``, ordered by ρ, ties in C order: indices (M, 3) and
    centres (M, 3). A function of the layout and these numbers alone (no Q): what :class:`PlanCache` keeps."""
    ijk = grid.domain_ijk_in_ball(p_star, radius)
    cen = grid.origin + (ijk + 0.5) * grid.spacing
    rho = voxel_rho(domain, geodesic, ijk, cen)
    s = (rho > inner) & (rho <= outer)
    order = np.flatnonzero(s)[np.argsort(rho[s], kind="stable")]
    return ijk[order], cen[order]


class PlanCache:
    """The parts of a plan that do not read Q, kept by their inputs (issue 32 item 3, deviation 124): eq. 51's
    points (:func:`arrival_geometry`: a waypoint is a cube's centroid, so the same cubes recur) and the cubes a
    shell selects. Whoever holds one uses it for one layout (grid, domain, ρ); a batch of teams of one layout
    may share it. The arrays it returns are read-only; ``lookups``/``hits`` count its use. At most ``limit``
    entries of each kind (then it starts again empty)."""

    def __init__(self, limit: int = 4096) -> None:
        self.limit = int(limit)
        self._arrival: dict = {}
        self._select: dict = {}
        self.lookups = 0
        self.hits = 0

    def arrival(self, grid: Grid, domain, p_star, radius: float, inner: float, outer: float, geodesic=None
                ) -> "tuple[np.ndarray, np.ndarray]":
        """:func:`arrival_geometry`, computed once per (p_*, radius, inner, outer)."""
        p = np.asarray(p_star, dtype=np.float64).reshape(3)
        key = (p.tobytes(), float(radius), float(inner), float(outer))
        return self._get(self._arrival, key, lambda: arrival_geometry(grid, domain, p, radius, inner, outer,
                                                                        geodesic))

    def select(self, boxes: "CubeBoxes", side: float, inner: float, outer: float) -> np.ndarray:
        """``boxes.select(inner, outer)`` for the cube grid of edge ``side``, computed once per shell."""
        return self._get(self._select, (float(side), float(inner), float(outer)), lambda: boxes.select(inner, outer))

    def _get(self, table: dict, key, make):
        self.lookups += 1
        got = table.get(key)
        if got is not None:
            self.hits += 1
            return got
        if len(table) >= self.limit:
            table.clear()
        got = make()
        for a in (got if isinstance(got, tuple) else (got,)):
            a.setflags(write=False)
        table[key] = got
        return got

    def hit_rate(self) -> float | None:
        """Hits over lookups (None before the first)."""
        return self.hits / self.lookups if self.lookups else None


def arrival_points(grid: Grid, domain, p_star, radius: float, inner: float, outer: float,
                   ball_centres: np.ndarray, ball_radii: np.ndarray, c_star: float, read_q, geodesic=None,
                   cache: "PlanCache | None" = None) -> "tuple[np.ndarray, np.ndarray]":
    """What eq. 51 reads: the shell's domain voxels within ``radius`` of ``p_star`` — their centres (M, 3)
    and Q̂_i there (Q raised to C* in the avoidance balls) — ordered by ρ, ties in C order (the voxels from
    ``cache`` where one is given: the same arrays)."""
    ijk, cen = arrival_voxels(grid, domain, p_star, radius, inner, outer, geodesic, cache)
    return cen, augmented(read_q(ijk), cen, ball_centres, ball_radii, c_star)


def arrival_voxels(grid: Grid, domain, p_star, radius: float, inner: float, outer: float, geodesic=None,
                   cache: "PlanCache | None" = None) -> "tuple[np.ndarray, np.ndarray]":
    """:func:`arrival_points`' voxels (indices, centres) before Q is read: from ``cache`` where one is given."""
    if cache is None:
        return arrival_geometry(grid, domain, p_star, radius, inner, outer, geodesic)
    return cache.arrival(grid, domain, p_star, radius, inner, outer, geodesic)


def augmented(q: np.ndarray, centres: np.ndarray, ball_centres: np.ndarray, ball_radii: np.ndarray,
              c_star: float) -> np.ndarray:
    """Q̂_i from Q at voxel centres: Q raised to C* in the avoidance balls (eq. 24)."""
    if len(ball_radii):
        q = np.where(in_balls(centres, ball_centres, ball_radii), np.maximum(q, c_star), q)
    return q


@dataclass(frozen=True)
class CubeBoxes:
    """Each cube's voxel index range and the ρ range of its voxel centres: the kernel's candidates."""

    ranges: np.ndarray  #: (N_c, 6) int32: i0, i1, j0, j1, k0, k1 (half-open) of each cube's voxels
    rho_min: np.ndarray  #: (N_c,) widened lower bound of ρ over the cube's voxel centres
    rho_max: np.ndarray  #: (N_c,) widened upper bound

    @classmethod
    def of(cls, cubes: CubeGrid, domain, geodesic=None) -> "CubeBoxes":
        g = cubes.grid
        lat = np.argwhere(cubes.lattice >= 0)  # C order = cube index order
        lo = np.stack([np.searchsorted(cubes.axis_cubes[d], lat[:, d], side="left") for d in range(3)], axis=1)
        hi = np.stack([np.searchsorted(cubes.axis_cubes[d], lat[:, d], side="right") for d in range(3)], axis=1)
        if geodesic is None:
            rmin, rmax = shell_norm_bounds(domain, g.origin + (lo + 0.5) * g.spacing, g.origin + (hi - 0.5) * g.spacing)
        else:  # issue 23: the range of g over the cube's voxels
            rmin, rmax = geodesic.box_ranges(lo, hi)
        ranges = np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1], lo[:, 2], hi[:, 2]], axis=1).astype(np.int32)
        return cls(ranges, rmin * (1 - _RHO_SLACK) - _RHO_SLACK, rmax * (1 + _RHO_SLACK) + _RHO_SLACK)

    def select(self, inner: float, outer: float) -> np.ndarray:
        """The cubes that may hold a voxel of the shell inner < ρ ≤ outer."""
        return np.flatnonzero((self.rho_max > inner) & (self.rho_min <= outer))


def sums_from_kernel(cubes: CubeGrid, which: np.ndarray, out: np.ndarray) -> CubeSums:
    """:class:`CubeSums` from the kernel's (M, 7) rows for the cubes ``which`` (capped, listed, short, Σi, Σj, Σk,
    count; see :mod:`taichi_cov.kernels.planning`); every other cube has no shell voxel."""
    n, g = cubes.n_cubes, cubes.grid
    full = np.zeros((n, out.shape[1]))
    full[which] = out
    count = full[:, 6]
    coord_sums = count[:, None] * g.origin + g.spacing * (full[:, 3:6] + 0.5 * count[:, None])
    return CubeSums(capped=full[:, 0], listed=full[:, 1].astype(np.int64), short=full[:, 2],
                    coord_sums=coord_sums, counts=count.astype(np.int64))
