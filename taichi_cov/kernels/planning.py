"""Waypoint planning's per-cube sums over a shell (eq. 48, the truncated waypoints), on the field's blocks.

One kernel launch per plan, one thread per candidate cube (the cubes whose ρ range meets the shell
inner < ρ ≤ outer). A thread visits the field's domain blocks that overlap its cube — a block whose
ρ range misses the shell is skipped whole — and, per domain voxel of the shell, adds

* always: 1 to the count and its voxel indices (i, j, k) to the index sums (the truncated
  waypoints: Σ centre = count · origin + spacing · (Σ index + count / 2), exact in f64);
* outside every avoidance ball (eq. 24): min(C*, Q) to ``capped``, 1 to ``listed``, and 1 to
  ``short`` where Q < C* (eq. 48).

Each cube is summed by one thread in a fixed order, so the result does not depend on scheduling.
The same sums in NumPy: :func:`taichi_cov.protocol.planning.cube_sums` (tests compare the two).
"""

import numpy as np
import taichi as ti

from geometry.blocks import BLOCK, BLOCK_SHIFT, BLOCK_VOXELS

from .block_field import _LAY

_M = BLOCK - 1  # a voxel's offset in its block: index & _M

#: columns of the kernel's output, per cube
_OUT = ("capped", "listed", "short", "si", "sj", "sk", "count")


@ti.data_oriented
class ShellCubeSums:
    """The per-cube sums kernel of one coverage field (compiled on first use, for the field's capacity class: it
    reads the layout's origin and spacing at run time, so it serves every layout the field is given).
    Get it with :meth:`of`, which keeps one with the field: pooled fields serve many simulations,
    and each kernel object compiles once."""

    @classmethod
    def of(cls, field) -> "ShellCubeSums":
        k = getattr(field, "_planning_sums", None)
        if k is None:
            k = cls(field)
            field._planning_sums = k
        return k

    def __init__(self, field) -> None:
        self.field = field
        self.use_scale = bool(field.use_scale)
        self.shell_scale = [float(v) for v in field.shell_scale]

    @ti.func
    def _rho(self, x, y, z):
        r = ti.f64(0.0)
        if ti.static(self.use_scale):
            s = ti.static(self.shell_scale)
            r = ti.max(ti.abs(x) * s[0], ti.abs(y) * s[1], ti.abs(z) * s[2])
        else:
            r = ti.sqrt(x * x + y * y + z * z)
        return r

    @ti.func
    def _grid(self):
        """The field's origin and spacing, read at run time (deviation 110: one compile for every layout)."""
        lay = ti.static(self.field.lay)
        L = ti.static(_LAY)
        # voxel i's centre as i·h + c0 with c0 = origin + h/2: the form fast math folded it to when origin and h
        # were constants (block_field._LAY.centre), so the sums keep their bits
        return (ti.Vector([lay[L.centre], lay[L.centre + 1], lay[L.centre + 2]]),
                ti.Vector([lay[L.spacing], lay[L.spacing + 1], lay[L.spacing + 2]]))

    @ti.func
    def _block_rho(self, bi, bj, bk):
        """(min, max) of ρ over the voxel centres of block (bi, bj, bk), widened by a few ulps' worth."""
        o, h = self._grid()
        lo = ti.Vector([ti.f64(bi * BLOCK) * h[0] + o[0], ti.f64(bj * BLOCK) * h[1] + o[1],
                        ti.f64(bk * BLOCK) * h[2] + o[2]])  # o: the centre of voxel 0 (_grid)
        hi = lo + ti.Vector([(BLOCK - 1) * h[0], (BLOCK - 1) * h[1], (BLOCK - 1) * h[2]])
        near = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
        far = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
        for d in ti.static(range(3)):
            if lo[d] > 0:
                near[d] = lo[d]
            elif hi[d] < 0:
                near[d] = -hi[d]
            far[d] = ti.max(ti.abs(lo[d]), ti.abs(hi[d]))
        rmin = self._rho(near[0], near[1], near[2])
        rmax = self._rho(far[0], far[1], far[2])
        return rmin * (1 - 1e-9) - 1e-9, rmax * (1 + 1e-9) + 1e-9

    @ti.kernel
    def _sums_many(self, ranges: ti.types.ndarray(dtype=ti.i32, ndim=2), req: ti.types.ndarray(dtype=ti.i32, ndim=1),
                   shells: ti.types.ndarray(dtype=ti.f64, ndim=2), ints: ti.types.ndarray(dtype=ti.i32, ndim=2),
                   balls: ti.types.ndarray(dtype=ti.f64, ndim=2), c_star: ti.f64, now: ti.f64,
                   out: ti.types.ndarray(dtype=ti.f64, ndim=2)):
        # the sums of cubes of several requests in one launch (deviation 142): cube m is request req[m]'s, whose
        # shell, slab and balls (rows ints[r, 1]:ints[r, 2] of balls) are read here; one thread a cube
        for m in range(ranges.shape[0]):
            r = req[m]
            inner = shells[r, 0]
            outer = shells[r, 1]
            slab = ints[r, 0]
            a0 = ints[r, 1]
            a1 = ints[r, 2]
            o, h = self._grid()
            capped = ti.f64(0.0)
            listed = ti.f64(0.0)
            short = ti.f64(0.0)
            si = ti.f64(0.0)
            sj = ti.f64(0.0)
            sk = ti.f64(0.0)
            count = ti.f64(0.0)
            i0, i1, j0, j1, k0, k1 = ranges[m, 0], ranges[m, 1], ranges[m, 2], ranges[m, 3], ranges[m, 4], ranges[m, 5]
            for bi, bj, bk in ti.ndrange((i0 >> BLOCK_SHIFT, ((i1 - 1) >> BLOCK_SHIFT) + 1),
                                         (j0 >> BLOCK_SHIFT, ((j1 - 1) >> BLOCK_SHIFT) + 1),
                                         (k0 >> BLOCK_SHIFT, ((k1 - 1) >> BLOCK_SHIFT) + 1)):
                b = self.field.block_table[bi, bj, bk]
                if b < 0:
                    continue
                rmin, rmax = self._block_rho(bi, bj, bk)
                if rmax <= inner or rmin > outer:
                    continue
                whole = rmin > inner and rmax <= outer  # every voxel centre of the block is in the shell
                # the avoidance balls that reach the block's box of voxel centres
                lo = ti.Vector([ti.f64(bi * BLOCK) * h[0] + o[0], ti.f64(bj * BLOCK) * h[1] + o[1],
                                ti.f64(bk * BLOCK) * h[2] + o[2]])
                hi = lo + ti.Vector([(BLOCK - 1) * h[0], (BLOCK - 1) * h[1], (BLOCK - 1) * h[2]])
                touching = 0
                for a in range(a0, a1):
                    d2 = ti.f64(0.0)
                    for d in ti.static(range(3)):
                        g = ti.max(lo[d] - balls[a, d], 0.0, balls[a, d] - hi[d])
                        d2 += g * g
                    if d2 <= balls[a, 3] * balls[a, 3] * (1 + 1e-9) + 1e-9:
                        touching += 1
                for i in range(ti.max(i0, bi * BLOCK), ti.min(i1, bi * BLOCK + BLOCK)):
                    x = ti.f64(i) * h[0] + o[0]
                    for j in range(ti.max(j0, bj * BLOCK), ti.min(j1, bj * BLOCK + BLOCK)):
                        y = ti.f64(j) * h[1] + o[1]
                        for k in range(ti.max(k0, bk * BLOCK), ti.min(k1, bk * BLOCK + BLOCK)):
                            e = b * BLOCK_VOXELS + (((i & _M) * BLOCK + (j & _M)) * BLOCK + (k & _M))
                            v = self.field.q[slab + e]  # slab: the environment's payload offset (issue 21)
                            if not self.field.is_inside(v):
                                continue
                            z = ti.f64(k) * h[2] + o[2]
                            if not whole:
                                rho = self._rho(x, y, z)
                                if rho <= inner or rho > outer:
                                    continue
                            count += 1.0
                            si += ti.f64(i)
                            sj += ti.f64(j)
                            sk += ti.f64(k)
                            in_ball = False
                            if touching > 0:
                                for a in range(a0, a1):
                                    dx = x - balls[a, 0]
                                    dy = y - balls[a, 1]
                                    dz = z - balls[a, 2]
                                    if dx * dx + dy * dy + dz * dz <= balls[a, 3] * balls[a, 3]:
                                        in_ball = True
                            if not in_ball:
                                q = ti.cast(self.field.decayed(-v, e, now), ti.f64)
                                capped += ti.min(c_star, q)
                                listed += 1.0
                                if q < c_star:
                                    short += 1.0
            out[m, 0] = capped
            out[m, 1] = listed
            out[m, 2] = short
            out[m, 3] = si
            out[m, 4] = sj
            out[m, 5] = sk
            out[m, 6] = count

    def __call__(self, ranges: np.ndarray, inner: float, outer: float, ball_centres: np.ndarray,
                 ball_radii: np.ndarray, c_star: float, env: int = 0) -> np.ndarray:
        """(M, 7) float64 per listed cube (voxel ranges (M, 6): i0, i1, j0, j1, k0, k1): capped, listed,
        short, Σi, Σj, Σk, count over its voxels of the shell inner < ρ ≤ outer (see the module doc), on
        environment ``env``'s Q (a field of several: :mod:`.env_slabs`)."""
        return self.many([(ranges, inner, outer, ball_centres, ball_radii, env)], c_star)[0]  # a launch of one

    def many(self, requests: "list[tuple]", c_star: float) -> "list[np.ndarray]":
        """:meth:`__call__` of several requests ((ranges, inner, outer, ball centres, ball radii, env) each) in one
        launch (deviation 142): each request's (M_r, 7) rows, bitwise its own call's (each cube is summed by
        one thread with the same operations in the same order)."""
        rows = [np.ascontiguousarray(r[0], dtype=np.int32).reshape(-1, 6) for r in requests]
        lens = np.array([len(r) for r in rows], dtype=np.int64)
        total = int(lens.sum())
        out = np.zeros((total, len(_OUT)), dtype=np.float64)
        if total == 0:
            return [out[:0] for _ in requests]
        n_balls = np.array([len(r[4]) for r in requests], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(n_balls)])
        balls = np.zeros((max(int(starts[-1]), 1), 4), dtype=np.float64)
        for r, a in zip(requests, starts[:-1]):
            k = len(r[4])
            if k:
                balls[a:a + k, :3] = r[3]
                balls[a:a + k, 3] = r[4]
        shells = np.array([[float(r[1]), float(r[2])] for r in requests], dtype=np.float64)
        ints = np.stack([np.array([int(r[5]) * self.field.payload_size for r in requests]), starts[:-1], starts[1:]],
                        axis=1).astype(np.int32)
        req = np.repeat(np.arange(len(requests), dtype=np.int32), lens)
        self._sums_many(np.concatenate(rows), req, shells, ints, balls, float(c_star), float(self.field.now), out)
        ends = np.cumsum(lens)
        return [out[e - n:e] for e, n in zip(ends, lens)]
