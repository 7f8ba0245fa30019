"""All Taichi code: the sparse coverage field Q and the one-launch-per-step footprint kernel.

Layout: a pointer SNode over dense 8³ leaf blocks holding Q and the domain mask; only blocks
that touch the domain are activated, so memory follows the domain's volume. Each step one
kernel launch (for all agents) does, in order:

1. over (agent, chunk) pairs in parallel, each chunk a fixed run of voxels of the agent's tight
   footprint bounding box: S_i and its derivatives, ê_i and the a_ik integrands reduced into a
   per-chunk partial sum (no atomics, so the result does not depend on thread scheduling);
2. per agent in a fixed order, over its chunks in parallel: Q += S_i dt and the exact change of
   E and of the covered-voxel count (agents in sequence so overlapping footprints add in one order);
3. a serial pass summing the partials of each agent in chunk order.

The math is the same as :mod:`taichi_cov.reference`; tests compare the two.
"""


import math

import numpy as np
import taichi as ti

from geometry.grid import Grid

# per-agent float parameters (columns of the ``params`` array)
P_X, P_Y, P_Z, P_YAW, P_PITCH, P_R, P_ALPHA, P_MU, P_BODY, P_INNER, P_OUTER = range(11)
N_PARAMS = 11
# derived per-agent constants, filled by footprint_step: x̂_B, ∂x̂_B/∂Ψ, ∂x̂_B/∂Θ, cos α
D_HX, D_DYAW, D_DPITCH, D_COSA = 0, 3, 6, 9
N_DERIVED = 10
# per-agent integer parameters
I_LO, I_DIM, I_FIRST, I_NCHUNK, I_NNBR = 0, 3, 6, 7, 8
N_IPARAMS = 9
# per-agent outputs (columns of the ``out`` array)
O_E, O_EAUG, O_A0, O_AX, O_AY, O_AZ, O_AYAW, O_APITCH, O_NFOOT, O_DE, O_DCOV = range(11)
N_OUT = 11

BLOCK = 4  # 8³ leaf blocks trip a Taichi 1.7 CPU struct-for bug (2 cells per block skipped)


@ti.data_oriented
class CoverageField:
    """Q(t, p̃) (eq. 6–7) on a sparse Taichi field, with the footprint kernel for ``n_agents``."""

    def __init__(self, grid: Grid, c_star: float, n_agents: int, max_range: float,
                 dtype: str = "f32", shell_scale: "np.ndarray | None" = None, chunk: int = 256) -> None:
        self.grid = grid
        self.c_star = float(c_star)
        self.n_agents = int(n_agents)
        self.chunk = int(chunk)
        self.real = ti.f32 if dtype == "f32" else ti.f64
        self.origin = [float(v) for v in grid.origin]
        self.spacing = [float(v) for v in grid.spacing]
        self.shape = grid.shape
        self.use_scale = shell_scale is not None
        sc = np.ones(3) if shell_scale is None else np.asarray(shell_scale, dtype=np.float64)
        self.shell_scale = [float(v) for v in sc]
        nblocks = tuple(-(-n // BLOCK) for n in self.shape)
        for n in nblocks:
            if n * BLOCK > 2 ** 31 // 2:
                raise ValueError("grid axis too long for Taichi's 32-bit indices")
        if math.prod(n * BLOCK for n in nblocks) >= 2 ** 31:
            raise ValueError(
                f"grid of {self.shape} voxels exceeds Taichi's 32-bit field index limit (2^31 cells); "
                "use a coarser grid.spacing or a smaller domain")
        self.q = ti.field(self.real)
        self.m = ti.field(ti.u8)
        self.blocks = ti.root.pointer(ti.ijk, nblocks)
        self.blocks.dense(ti.ijk, BLOCK).place(self.q, self.m)
        # scratch: the bounding box of one footprint has at most this many voxels
        per_axis = [int(math.ceil(2 * max_range / h)) + 2 for h in self.spacing]
        self.max_box = int(np.prod(per_axis))
        self.max_chunks_per_agent = -(-self.max_box // self.chunk)
        self.max_chunks = self.max_chunks_per_agent * self.n_agents
        self.partial = ti.field(ti.f64, shape=(self.max_chunks, N_OUT))
        self.sbuf = ti.field(self.real, shape=self.max_chunks * self.chunk)
        self._activate(grid.mask.astype(np.uint8))

    # ------------------------------------------------------------------ set-up and I/O
    @ti.kernel
    def _activate(self, mask: ti.types.ndarray(dtype=ti.u8, ndim=3)):
        # one thread per leaf block: parallel writes into one not-yet-active pointer block lose data
        nb = ti.static([-(-n // BLOCK) for n in self.shape])
        for bi, bj, bk in ti.ndrange(nb[0], nb[1], nb[2]):
            for di, dj, dk in ti.ndrange(BLOCK, BLOCK, BLOCK):
                i = bi * BLOCK + di
                j = bj * BLOCK + dj
                k = bk * BLOCK + dk
                if i < self.shape[0] and j < self.shape[1] and k < self.shape[2]:
                    if mask[i, j, k] != 0:
                        self.m[i, j, k] = ti.u8(1)
                        self.q[i, j, k] = 0.0

    @ti.kernel
    def _to_dense(self, out: ti.types.ndarray(ndim=3)):
        for i, j, k in self.q:
            if self.m[i, j, k] != 0:
                out[i, j, k] = self.q[i, j, k]

    @ti.kernel
    def _from_dense(self, src: ti.types.ndarray(ndim=3)):
        for i, j, k in self.q:
            if self.m[i, j, k] != 0:
                self.q[i, j, k] = src[i, j, k]

    @ti.kernel
    def _totals(self, out: ti.types.ndarray(dtype=ti.f64, ndim=1)):
        e = ti.f64(0.0)
        cov = ti.f64(0.0)
        n = ti.f64(0.0)
        for i, j, k in self.q:
            if self.m[i, j, k] != 0:
                w = ti.max(0.0, ti.f64(self.c_star) - ti.cast(self.q[i, j, k], ti.f64))
                e += w * w * w
                n += 1.0
                if ti.cast(self.q[i, j, k], ti.f64) >= ti.f64(self.c_star):
                    cov += 1.0
        out[0] = e
        out[1] = cov
        out[2] = n

    def to_numpy(self) -> np.ndarray:
        """Q as a dense float64 array on the grid's shape (0 outside the domain)."""
        out = np.zeros(self.shape, dtype=np.float64 if self.real == ti.f64 else np.float32)
        self._to_dense(out)
        return out.astype(np.float64)

    def load(self, q: np.ndarray) -> None:
        """Set Q on the domain voxels from a dense array (checkpoints, tests)."""
        src = np.ascontiguousarray(q, dtype=np.float64 if self.real == ti.f64 else np.float32)
        self._from_dense(src)

    def totals(self) -> "tuple[float, int, int]":
        """A full pass: (Σ h(C* − Q) over the domain voxels, covered count, domain count)."""
        out = np.zeros(3, dtype=np.float64)
        self._totals(out)
        return float(out[0]), int(out[1]), int(out[2])

    def memory_bytes(self) -> int:
        """Bytes held by the active leaf blocks (Q and mask), excluding the pointer table."""
        itemsize = 4 if self.real == ti.f32 else 8
        nblocks = int(np.count_nonzero(self._active_blocks()))
        return nblocks * BLOCK ** 3 * (itemsize + 1)

    def _active_blocks(self) -> np.ndarray:
        m = self.grid.mask
        nb = [-(-n // BLOCK) for n in self.shape]
        pad = np.zeros([n * BLOCK for n in nb], dtype=bool)
        pad[: m.shape[0], : m.shape[1], : m.shape[2]] = m
        return pad.reshape(nb[0], BLOCK, nb[1], BLOCK, nb[2], BLOCK).any(axis=(1, 3, 5))

    # ------------------------------------------------------------------ the footprint step
    def footprint_step(self, params: np.ndarray, active: np.ndarray, neighbours: "list[np.ndarray]",
                       dt: float) -> np.ndarray:
        """Advance Q by dt and return per-agent integrals at Q(t) (columns ``O_*``, unscaled sums).

        ``params`` is (N, N_PARAMS) float64; ``active`` marks agents that sense this step;
        ``neighbours[i]`` lists the agents whose avoidance balls augment agent i's map.
        """
        n = self.n_agents
        lo, dims = footprint_boxes(self.grid, params, active)
        nvox = dims.prod(axis=1)
        nchunk = -(-nvox // self.chunk)
        first = np.concatenate([[0], np.cumsum(nchunk)[:-1]])
        iparams = np.zeros((n, N_IPARAMS), dtype=np.int32)
        iparams[:, I_LO:I_LO + 3] = lo
        iparams[:, I_DIM:I_DIM + 3] = dims
        iparams[:, I_FIRST] = first
        iparams[:, I_NCHUNK] = nchunk
        nbr = np.zeros((n, max(n, 1)), dtype=np.int32)
        for i, js in enumerate(neighbours):
            iparams[i, I_NNBR] = len(js)
            nbr[i, : len(js)] = js
        chunk_agent = np.repeat(np.arange(n, dtype=np.int32), nchunk)
        total = int(nchunk.sum())
        if total == 0:
            return np.zeros((n, N_OUT))
        out = np.zeros((n, N_OUT), dtype=np.float64)
        self.step(np.ascontiguousarray(params, dtype=np.float64), derived_constants(params), iparams, nbr, chunk_agent, out, total, float(dt))
        return out

    @ti.func
    def _sample(self, params: ti.template(), derived: ti.template(), iparams: ti.template(), nbr: ti.template(),
                a: ti.i32, i: ti.i32, j: ti.i32, k: ti.i32):
        """S_i, its derivatives and the augmented weight at voxel (i, j, k) of agent a's box."""
        real = self.real
        S = real(0.0)
        gx = real(0.0)
        gy = real(0.0)
        gz = real(0.0)
        gyaw = real(0.0)
        gpitch = real(0.0)
        weight = real(0.0)
        qv = real(0.0)
        inside_domain = 0
        if self.m[i, j, k] != 0:
            inside_domain = 1
            qv = self.q[i, j, k]
            px = real(ti.f64(self.origin[0]) + (ti.cast(i, ti.f64) + 0.5) * ti.f64(self.spacing[0]))
            py = real(ti.f64(self.origin[1]) + (ti.cast(j, ti.f64) + 0.5) * ti.f64(self.spacing[1]))
            pz = real(ti.f64(self.origin[2]) + (ti.cast(k, ti.f64) + 0.5) * ti.f64(self.spacing[2]))
            ax = real(params[a, P_X])
            ay = real(params[a, P_Y])
            az = real(params[a, P_Z])
            dxv = px - ax
            dyv = py - ay
            dzv = pz - az
            r2 = dxv * dxv + dyv * dyv + dzv * dzv
            R = real(params[a, P_R])
            R2 = R * R
            hx = real(derived[a, D_HX])
            hy = real(derived[a, D_HX + 1])
            hz = real(derived[a, D_HX + 2])
            if r2 > 0 and r2 < R2:
                r = ti.sqrt(r2)
                c = (dxv * hx + dyv * hy + dzv * hz) / r
                alpha = real(params[a, P_ALPHA])
                if c > real(derived[a, D_COSA]):  # cheap rejection before arccos
                    c = ti.min(c, real(1.0))
                    mu = real(params[a, P_MU])
                    c1 = R2 - r2
                    k1 = real(2.0)  # ∂c1/∂p = k1 · d
                    if mu * r2 < 1:  # β = μ r² < 1 (eq. 3a)
                        c1 = r2 * (mu * R2 - 1)
                        k1 = -2 * (mu * R2 - 1)
                    phi = ti.acos(c)  # eq. 4
                    c2 = alpha - phi  # eq. 3b
                    if c1 > 0 and c2 > 0:
                        tot = c1 + c2
                        S = c1 * c2 / tot  # eq. 5
                        s1 = (c2 / tot) * (c2 / tot)
                        s2 = (c1 / tot) * (c1 / tot)
                        sphi = ti.sqrt(ti.max(real(0.0), 1 - c * c))
                        gx = s1 * k1 * dxv
                        gy = s1 * k1 * dyv
                        gz = s1 * k1 * dzv
                        if sphi > 1e-9:
                            f = s2 / (r * sphi)
                            ux = dxv / r
                            uy = dyv / r
                            uz = dzv / r
                            gx -= f * (hx - c * ux)  # ∂c2/∂p = −(x̂ − c û)/(r sin φ)
                            gy -= f * (hy - c * uy)
                            gz -= f * (hz - c * uz)
                            dyaw = (ux * real(derived[a, D_DYAW]) + uy * real(derived[a, D_DYAW + 1])
                                    + uz * real(derived[a, D_DYAW + 2]))
                            dpitch = (ux * real(derived[a, D_DPITCH]) + uy * real(derived[a, D_DPITCH + 1])
                                      + uz * real(derived[a, D_DPITCH + 2]))
                            gyaw = s2 * dyaw / sphi
                            gpitch = s2 * dpitch / sphi
                        # augmented map (eq. 24–25, 29, 38): weight 0 where Q̂_i ≥ C*
                        weight = real(1.0)
                        rho = real(0.0)
                        if ti.static(self.use_scale):
                            rho = ti.max(ti.abs(px) * ti.f64(self.shell_scale[0]), ti.abs(py) * ti.f64(self.shell_scale[1]),
                                         ti.abs(pz) * ti.f64(self.shell_scale[2]))
                        else:
                            rho = ti.sqrt(px * px + py * py + pz * pz)
                        if rho <= real(params[a, P_INNER]) or rho > real(params[a, P_OUTER]):
                            weight = real(0.0)
                        for n in range(iparams[a, I_NNBR]):
                            b = nbr[a, n]
                            rb = R + real(params[a, P_BODY]) + real(params[b, P_BODY])
                            ex = px - real(params[b, P_X])
                            ey = py - real(params[b, P_Y])
                            ez = pz - real(params[b, P_Z])
                            if ex * ex + ey * ey + ez * ez <= rb * rb:
                                weight = real(0.0)
        return S, gx, gy, gz, gyaw, gpitch, weight, qv, inside_domain

    @ti.func
    def _unflatten(self, iparams: ti.template(), a: ti.i32, flat: ti.i32):
        """Voxel index of position ``flat`` in agent a's box (x slowest, z fastest)."""
        dy = iparams[a, I_DIM + 1]
        dz = iparams[a, I_DIM + 2]
        rem = flat % (dy * dz)
        return iparams[a, I_LO] + flat // (dy * dz), iparams[a, I_LO + 1] + rem // dz, iparams[a, I_LO + 2] + rem % dz

    @ti.func
    def _next(self, iparams: ti.template(), a: ti.i32, i: ti.i32, j: ti.i32, k: ti.i32):
        """The voxel after (i, j, k) in agent a's box, without integer division."""
        k += 1
        if k == iparams[a, I_LO + 2] + iparams[a, I_DIM + 2]:
            k = iparams[a, I_LO + 2]
            j += 1
            if j == iparams[a, I_LO + 1] + iparams[a, I_DIM + 1]:
                j = iparams[a, I_LO + 1]
                i += 1
        return i, j, k

    @ti.kernel
    def step(self, params: ti.types.ndarray(dtype=ti.f64, ndim=2), derived: ti.types.ndarray(dtype=ti.f64, ndim=2),
             iparams: ti.types.ndarray(dtype=ti.i32, ndim=2),
             nbr: ti.types.ndarray(dtype=ti.i32, ndim=2), chunk_agent: ti.types.ndarray(dtype=ti.i32, ndim=1),
             out: ti.types.ndarray(dtype=ti.f64, ndim=2), total_chunks: ti.i32, dt: ti.f64):
        cstar = ti.f64(self.c_star)
        CH = ti.static(self.chunk)
        # 1. integrals at Q(t), one partial sum per (agent, chunk)
        for t in range(total_chunks):
            a = chunk_agent[t]
            base = (t - iparams[a, I_FIRST]) * CH
            nvox = iparams[a, I_DIM] * iparams[a, I_DIM + 1] * iparams[a, I_DIM + 2]
            e_true = ti.f64(0.0)
            e_aug = ti.f64(0.0)
            a0 = ti.f64(0.0)
            ax = ti.f64(0.0)
            ay = ti.f64(0.0)
            az = ti.f64(0.0)
            ayaw = ti.f64(0.0)
            apitch = ti.f64(0.0)
            nfoot = ti.f64(0.0)
            i, j, k = self._unflatten(iparams, a, base)
            for l in range(CH):
                flat = base + l
                s_dt = ti.f64(0.0)
                if flat < nvox:
                    S, gx, gy, gz, gyaw, gpitch, weight, qv, ind = self._sample(params, derived, iparams, nbr, a,
                                                                                i, j, k)
                    if S > 0:
                        dtrue = ti.max(0.0, ti.cast(cstar - qv, ti.f64))
                        dfa = dtrue * ti.cast(weight, ti.f64)
                        w1 = 3.0 * dfa * dfa  # h'
                        Sd = ti.cast(S, ti.f64)
                        e_true -= 3.0 * dtrue * dtrue * Sd  # eq. 12
                        e_aug -= w1 * Sd
                        a0 += 6.0 * dfa * Sd * Sd  # eq. 16, h''
                        ax += w1 * gx
                        ay += w1 * gy
                        az += w1 * gz
                        ayaw += w1 * gyaw
                        apitch += w1 * gpitch
                        nfoot += 1.0
                        s_dt = Sd * dt
                    i, j, k = self._next(iparams, a, i, j, k)
                self.sbuf[t * CH + l] = s_dt
            self.partial[t, O_E] = e_true
            self.partial[t, O_EAUG] = e_aug
            self.partial[t, O_A0] = a0
            self.partial[t, O_AX] = ax
            self.partial[t, O_AY] = ay
            self.partial[t, O_AZ] = az
            self.partial[t, O_AYAW] = ayaw
            self.partial[t, O_APITCH] = apitch
            self.partial[t, O_NFOOT] = nfoot
        # 2. Q += S_i dt, agent by agent in a fixed order; exact ΔE and Δcovered per chunk
        for a in ti.static(range(self.n_agents)):
            for c in range(iparams[a, I_NCHUNK]):
                t = iparams[a, I_FIRST] + c
                base = c * CH
                nvox = iparams[a, I_DIM] * iparams[a, I_DIM + 1] * iparams[a, I_DIM + 2]
                de = ti.f64(0.0)
                dcov = ti.f64(0.0)
                i, j, k = self._unflatten(iparams, a, base)
                for l in range(CH):
                    flat = base + l
                    s = self.sbuf[t * CH + l]
                    if flat < nvox and s > 0:
                        old = self.q[i, j, k]
                        new = old + self.real(s)
                        self.q[i, j, k] = new
                        wo = ti.max(0.0, ti.cast(cstar - old, ti.f64))
                        wn = ti.max(0.0, ti.cast(cstar - new, ti.f64))
                        de += wn * wn * wn - wo * wo * wo
                        if old < cstar and new >= cstar:
                            dcov += 1.0
                    i, j, k = self._next(iparams, a, i, j, k)
                self.partial[t, O_DE] = de
                self.partial[t, O_DCOV] = dcov
        # 3. per-agent sums in chunk order
        ti.loop_config(serialize=True)
        for a in range(self.n_agents):
            for col in ti.static(range(N_OUT)):
                out[a, col] = 0.0
            for c in range(iparams[a, I_NCHUNK]):
                t = iparams[a, I_FIRST] + c
                for col in ti.static(range(N_OUT)):
                    out[a, col] += self.partial[t, col]


def derived_constants(params: np.ndarray) -> np.ndarray:
    """Per-agent constants hoisted out of the voxel loop: x̂_B, ∂x̂_B/∂Ψ, ∂x̂_B/∂Θ, cos α."""
    yaw, pitch = params[:, P_YAW], params[:, P_PITCH]
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    d = np.zeros((len(params), N_DERIVED))
    d[:, D_HX:D_HX + 3] = np.stack([cy * cp, sy * cp, -sp], 1)
    d[:, D_DYAW:D_DYAW + 3] = np.stack([-sy * cp, cy * cp, 0 * cp], 1)
    d[:, D_DPITCH:D_DPITCH + 3] = np.stack([-cy * sp, -sy * sp, -cp], 1)
    d[:, D_COSA] = np.cos(params[:, P_ALPHA])
    return d


def footprint_boxes(grid: Grid, params: np.ndarray, active: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
    """Tight voxel-index bounding box (lo (N,3), dims (N,3)) of each agent's spherical sector.

    Along an axis e the sector reaches R·cos(max(0, ∠(e, x̂_B) − α)) (and the apex, 0).
    Inactive agents get an empty box.
    """
    yaw, pitch = params[:, P_YAW], params[:, P_PITCH]
    xb = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)], axis=1)
    ang = np.arccos(np.clip(xb, -1.0, 1.0))  # angle to +e for each axis
    alpha = params[:, P_ALPHA][:, None]
    R = params[:, P_R][:, None]
    hi_ext = R * np.cos(np.minimum(np.maximum(0.0, ang - alpha), np.pi / 2))
    lo_ext = R * np.cos(np.minimum(np.maximum(0.0, (np.pi - ang) - alpha), np.pi / 2))
    pos = params[:, :3]
    lo = np.ceil((pos - lo_ext - grid.origin) / grid.spacing - 0.5).astype(np.int64)
    hi = np.floor((pos + hi_ext - grid.origin) / grid.spacing - 0.5).astype(np.int64)
    lo = np.clip(lo, 0, np.asarray(grid.shape) - 1)
    hi = np.clip(hi, -1, np.asarray(grid.shape) - 1)
    dims = np.maximum(0, hi - lo + 1)
    dims[~active] = 0
    return lo.astype(np.int32), dims.astype(np.int32)
