"""A plain Numba kernel of the footprint step's outputs: the anchor ``benchmarks/footprint.py`` times ours against.

Same outputs as :meth:`taichi_cov.kernels.CoverageField.footprint_step` (Q += S_i dt in agent order, ê_i on Q and
on Q̂_i, a_i0, the world-frame position sums and the yaw/pitch sums of eq. 16–21, footprint voxels, ΔE, Δcovered,
Δsensed) on a dense f32 Q, written the straightforward way: per agent a parallel loop over the x-planes of its
footprint box with every voxel's sphere/cone tests, np.arccos and the eight sums (Numba's reductions), S dt into
a box-shaped scratch; then a serial pass adding the scratch to Q in agent order with the exact ΔE. ``numba`` is a
benchmark extra (``pip install taichi-cov[bench]``), never a dependency.
"""
from __future__ import annotations

import numpy as np
import numba as nb

OUT_WORDS = 14  # e_hat, e_hat_aug, a0, a_position (3), a_yaw, a_pitch, n_footprint, delta_E, delta_cov, delta_sen


@nb.njit(parallel=True, fastmath=True, cache=False)
def _integrals(Q, mask, org, sp, lo, dims, pos, hd, dyaw, dpitch, alpha, mu, R, nbc, nbr, nbn, inner, outer,
               cstar, dt, scratch, out):
    for a in range(pos.shape[0]):
        nx, ny, nz = dims[a, 0], dims[a, 1], dims[a, 2]
        ax, ay, az = pos[a, 0], pos[a, 1], pos[a, 2]
        hx, hy, hz = np.float32(hd[a, 0]), np.float32(hd[a, 1]), np.float32(hd[a, 2])
        R2 = np.float32(R[a] * R[a])
        muk = np.float32(mu[a] * R2 - 1.0)
        al = np.float32(alpha[a])
        m = np.float32(mu[a])
        e_t = 0.0
        e_a = 0.0
        a0 = 0.0
        gx = 0.0
        gy = 0.0
        gz = 0.0
        syaw = 0.0
        spitch = 0.0
        cnt = 0
        for ii in nb.prange(nx):
            i = lo[a, 0] + ii
            px = org[0] + (i + 0.5) * sp[0]
            dx = np.float32(px - ax)
            for jj in range(ny):
                j = lo[a, 1] + jj
                py = org[1] + (j + 0.5) * sp[1]
                dy = np.float32(py - ay)
                for kk in range(nz):
                    k = lo[a, 2] + kk
                    s_dt = np.float32(0.0)
                    if mask[i, j, k]:
                        pz = org[2] + (k + 0.5) * sp[2]
                        dz = np.float32(pz - az)
                        r2 = dx * dx + dy * dy + dz * dz
                        if r2 < R2 and r2 > 0:
                            r = np.sqrt(r2)
                            dot = dx * hx + dy * hy + dz * hz
                            c = min(dot / r, np.float32(1.0))
                            c2 = al - np.arccos(c)
                            c1 = R2 - r2
                            k1c = np.float32(2.0)
                            if m * r2 < 1:
                                c1 = r2 * muk
                                k1c = -2 * muk
                            if c1 > 0 and c2 > 0:
                                itot = 1 / (c1 + c2)
                                S = c1 * c2 * itot
                                s_dt = np.float32(S * dt)
                                cnt += 1
                                qv = Q[i, j, k]
                                if qv < cstar:
                                    w = np.float32(1.0)
                                    rho2 = px * px + py * py + pz * pz
                                    if rho2 <= inner[a] * abs(inner[a]) or rho2 > outer[a] * abs(outer[a]):
                                        w = np.float32(0.0)
                                    for l in range(nbn[a]):
                                        ex = px - nbc[a, l, 0]
                                        ey = py - nbc[a, l, 1]
                                        ez = pz - nbc[a, l, 2]
                                        if ex * ex + ey * ey + ez * ez <= nbr[a, l] * nbr[a, l]:
                                            w = np.float32(0.0)
                                    dtrue = np.float32(cstar) - qv
                                    dfa = dtrue * w
                                    w1 = 3 * dfa * dfa
                                    e_t -= 3 * dtrue * dtrue * S
                                    e_a -= w1 * S
                                    a0 += 6 * dfa * S * S
                                    f1 = c2 * itot
                                    f2 = c1 * itot
                                    s1 = f1 * f1 * k1c
                                    q2 = r2 - dot * dot
                                    f = np.float32(0.0)
                                    cr = np.float32(0.0)
                                    if q2 > np.float32(1e-18) * r2:
                                        f = f2 * f2 / np.sqrt(q2)
                                        cr = c / r
                                    gw = w1 * (s1 + f * cr)
                                    fw = w1 * f
                                    gx += gw * dx - fw * hx
                                    gy += gw * dy - fw * hy
                                    gz += gw * dz - fw * hz
                                    syaw += fw * (dx * dyaw[a, 0] + dy * dyaw[a, 1])
                                    spitch += fw * (dx * dpitch[a, 0] + dy * dpitch[a, 1] + dz * dpitch[a, 2])
                    scratch[a, ii, jj, kk] = s_dt
        out[a, 0] = e_t
        out[a, 1] = e_a
        out[a, 2] = a0
        out[a, 3] = gx
        out[a, 4] = gy
        out[a, 5] = gz
        out[a, 6] = syaw
        out[a, 7] = spitch
        out[a, 8] = cnt


@nb.njit(fastmath=True, cache=False)
def _update(Q, lo, dims, cstar, scratch, out):
    for a in range(lo.shape[0]):
        de = 0.0
        dc = 0.0
        ds = 0.0
        for ii in range(dims[a, 0]):
            for jj in range(dims[a, 1]):
                for kk in range(dims[a, 2]):
                    s = scratch[a, ii, jj, kk]
                    if s > 0:
                        i, j, k = lo[a, 0] + ii, lo[a, 1] + jj, lo[a, 2] + kk
                        old = Q[i, j, k]
                        new = old + s
                        Q[i, j, k] = new
                        wo = max(0.0, cstar - old)
                        wn = max(0.0, cstar - new)
                        de += wn * wn * wn - wo * wo * wo
                        if old < cstar and new >= cstar:
                            dc += 1
                        if old <= 0 and new > 0:
                            ds += 1
        out[a, 9] = de
        out[a, 10] = dc
        out[a, 11] = ds


class NumbaFootprint:
    """The plain Numba step on a dense f32 copy of Q; ``step(dt)`` returns the (N, OUT_WORDS) outputs."""

    def __init__(self, grid, Q0: np.ndarray, c_star: float, params: np.ndarray, active: np.ndarray,
                 neighbours: np.ndarray) -> None:
        from taichi_cov import kernels as K

        self.Q = np.ascontiguousarray(Q0, dtype=np.float32)
        self.mask = np.ascontiguousarray(grid.mask)
        self.org = np.asarray(grid.origin, np.float64)
        self.sp = np.asarray(grid.spacing, np.float64)
        self.lo, self.dims = (np.ascontiguousarray(x, np.int64) for x in K.footprint_boxes(grid, params, active))
        yaw, pitch = params["yaw"], params["pitch"]
        cy, sy, cp, spi = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
        self.hd = np.stack([cy * cp, sy * cp, -spi], 1)
        self.dyaw = np.stack([-sy * cp, cy * cp], 1)
        self.dpitch = np.stack([-cy * spi, -sy * spi, -cp], 1)
        n = len(params)
        self.nbc = np.zeros((n, max(n, 1), 3))
        self.nbr = np.zeros((n, max(n, 1)))
        self.nbn = np.zeros(n, np.int64)
        for a in range(n):
            for b in np.flatnonzero(neighbours[a]):
                m = self.nbn[a]
                self.nbc[a, m] = params["position"][b]
                self.nbr[a, m] = params["sensing_range"][a] + params["body_radius"][a] + params["body_radius"][b]
                self.nbn[a] += 1
        self.p = {k: np.ascontiguousarray(params[k]) for k in ("position", "half_angle", "mu", "sensing_range",
                                                              "shell_inner", "shell_outer")}
        self.c_star = float(c_star)
        self.scratch = np.zeros((n, *np.maximum(self.dims.max(axis=0), 1)), np.float32)
        self.out = np.zeros((n, OUT_WORDS))

    def step(self, dt: float) -> np.ndarray:
        p = self.p
        _integrals(self.Q, self.mask, self.org, self.sp, self.lo, self.dims, p["position"], self.hd, self.dyaw,
                   self.dpitch, p["half_angle"], p["mu"], p["sensing_range"], self.nbc, self.nbr, self.nbn,
                   p["shell_inner"], p["shell_outer"], self.c_star, dt, self.scratch, self.out)
        _update(self.Q, self.lo, self.dims, self.c_star, self.scratch, self.out)
        return self.out
