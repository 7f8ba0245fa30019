"""The Lyapunov-barrier tracker's batch (eq. 52–56) as one Taichi kernel launch: the compiled form of
:func:`controllers.lyapunov_barrier.commands_numpy`, which stays the reference.

Importing this module imports Taichi; :meth:`LyapunovBarrierTracker.command_batch` imports it only
once Taichi runs on the CPU or CUDA (SPIR-V backends have no 64-bit log, cos or sin).

One launch per call, one argument: a float64 matrix whose row 0 is a header (counts, c4 floor,
σ kind, level flight), rows 1..M the tracking agents (inputs, then the outputs u, v, w, s and a
fallback flag) and rows M+1..M+P the neighbour pairs (p_j, r_j, owner). The kernel is serial: the
work is far below the cost of waking Taichi's thread pool.

Bitwise the same numbers as the NumPy reference, on purpose:

* Taichi compiles with fast math on (``ti.init``'s default, which the Simulation keeps): LLVM may
  reassociate ``(a·b)·c`` or turn ``(a/b)·c`` into ``(a·c)/b``. Every intermediate passes through
  :func:`_fence` (``taichi_cov.kernels.exact.opaque``: an OR of its bits with a zero LLVM cannot see),
  so each operation is the reference's, in the reference's order — NumPy's ``einsum("ij,ij->i")`` over 3 columns sums
  ``(x₀² + x₂²) + x₁²`` (its SIMD pairing), :func:`_dot3` does the same;
* ``x ** 3`` is ``portable.cube``, (x·x)·x, in both; log, cos and sin are :mod:`geometry.portable`'s in the
  reference and :mod:`taichi_cov.kernels.portable_ti`'s here, the same operations behind fences: the
  same bits on every machine (issue 34), no libm, no libdevice;
* the yaw error's wrap to (−π, π] (``np.mod``) is computed on the host (Taichi has no exact fmod).

Non-finite inputs or results (NaN, inf: the fast-math kernel gives no guarantees there) and radii
that break r_i + r_j < R_z < R_i set the row's flag; the caller then runs the reference, which gives
the reference's numbers and raises the reference's errors.
"""

from collections import namedtuple
from typing import Optional

import numpy as np
import taichi as ti

from taichi_cov.control import TrackerViews
from taichi_cov.kernels import portable_ti as _pt
from taichi_cov.kernels.exact import finite as _finite, opaque as _fence
from taichi_cov.model.kinematics import level_flight, wrap_angle

#: the header row's columns: agents, pairs, c4 floor, σ kind (0 cubic, 1 quintic), all level (1/0),
#: a zero whose bits the kernel ORs into every intermediate (see _fence)
H = namedtuple("Header", "m p c4_floor kind level zero")(*range(6))
#: an agent row's columns (inputs, then outputs)
A = namedtuple("Agent", "position target r_self sensing_range u_max yaw_rate_max yaw_gain r_z_fraction "
                        "slow_radius roll pitch yaw yaw_error steer grad_sum out flag width")(
    0, 3, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 21, 25, 26)
#: a pair row's columns: p_j, r_j, the owner (row k of the agents)
PR = namedtuple("Pair", "others r_others owner")(0, 3, 4)
KINDS = {"cubic": 0, "quintic": 1}


@ti.func
def _dot3(x0, x1, x2, z):
    """x·x as NumPy's einsum("ij,ij->i") sums 3 columns: (x₀² + x₂²) + x₁²."""
    return _fence(_fence(_fence(x0 * x0, z) + _fence(x2 * x2, z), z) + _fence(x1 * x1, z), z)


@ti.func
def _cube(x, z):
    """portable.cube: (x·x)·x, as the reference (issue 34: no pow)."""
    return _pt.cube(x, z)


@ti.func
def _sigma_cubic(d, R_z, R_i, z):
    """σ_ij and dσ_ij/dd of the §3.2 cubic (``sigma``, ``sigma_derivative``)."""
    k = _cube(_fence(R_z - R_i, z), z)
    A_ = _fence(-2.0 / k, z)  # §3.2 bump coefficient A
    B_ = _fence(_fence(3.0 * _fence(R_z + R_i, z), z) / k, z)  # §3.2 bump coefficient B
    C_ = _fence(_fence(_fence(-6.0 * R_z, z) * R_i, z) / k, z)  # §3.2 bump coefficient C
    D_ = _fence(_fence(_fence(R_i * R_i, z) * _fence(_fence(3.0 * R_z, z) - R_i, z), z) / k, z)  # coefficient D
    dd = _fence(d * d, z)
    mid = _fence(_fence(_fence(_fence(A_ * _cube(d, z), z) + _fence(B_ * dd, z), z) + _fence(C_ * d, z), z) + D_, z)
    dmid = _fence(_fence(_fence(_fence(3.0 * A_, z) * dd, z) + _fence(_fence(2.0 * B_, z) * d, z), z) + C_, z)
    return mid, dmid


@ti.func
def _sigma_quintic(d, R_z, R_i, z):
    """σ_ij and dσ_ij/dd of the C² quintic replacement (``sigma``, ``sigma_derivative``)."""
    L = _fence(R_i - R_z, z)
    t = _fence(_fence(d - R_z, z) / L, z)
    poly = _fence(_fence(10.0 - _fence(15.0 * t, z), z) + _fence(_fence(6.0 * t, z) * t, z), z)
    mid = _fence(1.0 - _fence(_cube(t, z) * poly, z), z)  # C² replacement of the §3.2 cubic
    u = _fence(1.0 - t, z)
    dmid = _fence(_fence(_fence(_fence(-30.0 * t, z) * t, z) * _fence(u * u, z), z) / L, z)
    return mid, dmid


@ti.func
def _pair(buf: ti.template(), r, m, floor, quintic, z):
    """Neighbour pair r's terms of ∇ν_i (eq. 52–53), added to its owner's sums in pair order."""
    owner = buf[r, PR.owner]
    if not (_finite(owner) and owner >= 0.0 and owner < m):  # never from TrackerViews; no write out of range
        owner = 0.0
        buf[1, A.flag] = 1.0
    a = 1 + ti.cast(owner, ti.i32)
    ok = _finite(buf[r, PR.r_others])
    r_sum = _fence(buf[a, A.r_self] + buf[r, PR.r_others], z)
    R_i = buf[a, A.sensing_range]
    R_z = _fence(r_sum + _fence(buf[a, A.r_z_fraction] * _fence(R_i - r_sum, z), z), z)
    ok &= _finite(r_sum) & _finite(R_i) & _finite(R_z) & ti.i32(r_sum < R_z) & ti.i32(R_z < R_i)
    diff = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
    dt = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
    for c in ti.static(range(3)):
        ok &= _finite(buf[r, PR.others + c])
        diff[c] = _fence(buf[a, A.position + c] - buf[r, PR.others + c], z)
        dt[c] = _fence(buf[a, A.target + c] - buf[r, PR.others + c], z)
    d2 = _dot3(diff[0], diff[1], diff[2], z)
    d = ti.sqrt(d2)
    rs2 = _fence(r_sum * r_sum, z)
    c4 = ti.max(_fence(d2 - rs2, z), floor)  # c_4ij, floored
    c4_star = ti.max(_fence(_dot3(dt[0], dt[1], dt[2], z) - rs2, z), floor)  # c_4ij at p_*
    q = _fence(_fence(-_pt.log(c4, z), z) + _pt.log(c4_star, z), z)  # eq. 53: q_ij = b_ij(p_i) − b_ij(p_*)
    mid = ti.f64(0.0)
    dmid = ti.f64(0.0)
    if quintic:
        mid, dmid = _sigma_quintic(d, R_z, R_i, z)
    else:
        mid, dmid = _sigma_cubic(d, R_z, R_i, z)
    sg = ti.f64(1.0) if d <= R_z else (ti.f64(0.0) if d >= R_i else mid)  # σ_ij (§3.2)
    dsg = dmid if (d > R_z and d < R_i) else ti.f64(0.0)
    w_unit = _fence(_fence(dsg * q, z) * q, z)
    w_barrier = _fence(_fence(sg * 2.0, z) * q, z)
    for c in ti.static(range(3)):
        unit = _fence(diff[c] / d, z) if d > 0.0 else ti.f64(0.0)
        # ∂σ/∂p_i q² + σ 2q ∂q/∂p_i, with ∂q/∂p_i = −2 (p_i − p_j) / c_4ij
        term = _fence(_fence(w_unit * unit, z) + _fence(w_barrier * _fence(_fence(-2.0 * diff[c], z) / c4, z), z), z)
        ok &= _finite(term)
        buf[a, A.grad_sum + c] = _fence(buf[a, A.grad_sum + c] + term, z)
    if ok == 0:
        buf[a, A.flag] = 1.0


@ti.func
def _agent(buf: ti.template(), a, pairs, level, z):
    """Agent row a's (u, v, w, s): eq. 55 with arrival softening, R_1ᵀ, eq. 56 (``commands_numpy``)."""
    ok = ti.i32(1)
    for c in ti.static(range(A.grad_sum)):  # every input column
        ok &= _finite(buf[a, c])
    e = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
    g = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
    for c in ti.static(range(3)):
        e[c] = _fence(buf[a, A.position + c] - buf[a, A.target + c], z)
        g[c] = _fence(2.0 * e[c], z)  # ∇V_i0 (eq. 52)
        if pairs:
            g[c] = _fence(g[c] + buf[a, A.grad_sum + c], z)
    n = ti.sqrt(_dot3(g[0], g[1], g[2], z))
    dist = ti.sqrt(_dot3(e[0], e[1], e[2], z))
    slow = buf[a, A.slow_radius]
    scale = ti.f64(1.0)
    if slow > 0.0:
        scale = ti.min(ti.f64(1.0), _fence(dist / slow, z))
    vel = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
    if _finite(n) and n >= ti.f64(1e-14):  # GRAD_EPS
        factor = _fence(_fence(buf[a, A.u_max] * scale, z) / n, z)
        for c in ti.static(range(3)):
            vel[c] = _fence(-g[c] * factor, z)  # eq. 55 (world frame)
    roll, pitch, yaw = buf[a, A.roll], buf[a, A.pitch], buf[a, A.yaw]
    sp, cp = _pt.sincos(yaw, z)
    body = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
    if level:  # R_1ᵀ v of kinematics.to_body, level flight
        body[0] = _fence(_fence(cp * vel[0], z) + _fence(sp * vel[1], z), z)
        body[1] = _fence(_fence(cp * vel[1], z) - _fence(sp * vel[0], z), z)
        body[2] = vel[2]
    else:  # R_1ᵀ v with R_1 of reference.rotation, summed as einsum("nji,nj->ni")
        sf, cf = _pt.sincos(roll, z)
        st, ct = _pt.sincos(pitch, z)
        sfst, cfst = _fence(sf * st, z), _fence(cf * st, z)
        R = ti.Matrix([
            [_fence(ct * cp, z), _fence(_fence(sfst * cp, z) - _fence(cf * sp, z), z),
             _fence(_fence(cfst * cp, z) + _fence(sf * sp, z), z)],
            [_fence(ct * sp, z), _fence(_fence(sfst * sp, z) + _fence(cf * cp, z), z),
             _fence(_fence(cfst * sp, z) - _fence(sf * cp, z), z)],
            [-st, _fence(sf * ct, z), _fence(cf * ct, z)]], dt=ti.f64)
        for i in ti.static(range(3)):
            body[i] = _fence(_fence(_fence(R[0, i] * vel[0], z) + _fence(R[1, i] * vel[1], z), z)
                             + _fence(R[2, i] * vel[2], z), z)
    s_cmd = ti.f64(0.0)
    if buf[a, A.steer] != 0.0:
        rate = buf[a, A.yaw_rate_max]
        psi_dot = ti.min(ti.max(_fence(buf[a, A.yaw_gain] * buf[a, A.yaw_error], z), -rate), rate)  # eq. 56
        s_cmd = ti.min(ti.max(_fence(_fence(psi_dot * _pt.cos(pitch, z), z) / _pt.cos(roll, z), z), -rate), rate)
    for c in ti.static(range(3)):
        buf[a, A.out + c] = body[c]
        ok &= _finite(body[c])
    buf[a, A.out + 3] = s_cmd
    ok &= _finite(s_cmd) & _finite(n)
    if ok == 0:
        buf[a, A.flag] = 1.0


@ti.kernel
def _tracker_kernel(buf: ti.types.ndarray(dtype=ti.f64, ndim=2)):
    """The batch in place on ``buf`` (layout: module docstring): pair terms, then each agent's command."""
    ti.loop_config(serialize=True)
    for _ in range(1):  # one serial task: pairs in order, then agents
        m = ti.cast(buf[0, H.m], ti.i32)
        p = ti.cast(buf[0, H.p], ti.i32)
        floor = buf[0, H.c4_floor]
        quintic = buf[0, H.kind] != 0.0
        level = buf[0, H.level] != 0.0
        z = ti.bit_cast(buf[0, H.zero], ti.u64)
        for r in range(1 + m, 1 + m + p):
            _pair(buf, r, m, floor, quintic, z)
        for a in range(1, 1 + m):
            _agent(buf, a, p > 0, level, z)


def tracker_commands(vs: TrackerViews, kind: str, c4_floor: float) -> Optional[np.ndarray]:
    """(M, 4) commands of :func:`controllers.lyapunov_barrier.commands_numpy` for the views ``vs``
    (a TrackerViews, r_z_fraction already checked), or None where a row's flag asks for the reference."""
    m, p = len(vs), len(vs.owner)
    buf = np.zeros((1 + m + p, A.width))
    buf[0, :5] = (m, p, c4_floor, KINDS[kind], float(level_flight(vs.roll, vs.pitch)))
    ag = buf[1:1 + m]
    ag[:, A.position:A.position + 3] = vs.position
    ag[:, A.target:A.target + 3] = vs.target
    for name in ("r_self", "sensing_range", "u_max", "yaw_rate_max", "yaw_gain", "r_z_fraction", "slow_radius",
                 "roll", "pitch", "yaw", "steer"):
        ag[:, getattr(A, name)] = getattr(vs, name)
    with np.errstate(invalid="ignore"):  # inf: flagged by the kernel; the reference then warns as it does
        ag[:, A.yaw_error] = wrap_angle(vs.target_yaw - vs.yaw)  # eq. 56's Ψ_* − Ψ, wrapped (np.mod: host)
    if p:
        pr = buf[1 + m:]
        pr[:, PR.others:PR.others + 3] = vs.others
        pr[:, PR.r_others] = vs.r_others
        pr[:, PR.owner] = vs.owner
    _tracker_kernel(buf)
    if ag[:, A.flag].any():
        return None
    return ag[:, A.out:A.out + 4].copy()
