"""The motion stage: the "act" half of a step for the whole team in one kernel launch.

After the controllers, :meth:`MotionStage.launch` does what ``Simulation._move``,
``_safe_positions``, ``HybridProtocol.after_move``, ``_track_distances`` and ``_neighbours`` do in
NumPy (those stay the reference, and the path on backends without 64-bit cos and sin):

1. saturation (``kinematics.saturate``: NaN/inf → 0), the energy (eq. 49 integrand), the world
   velocity of eq. 1 (level flight or the general R_1) plus the gust the host passes in, zero when
   not airborne; eq. 2 (level: Ψ̇ = s; else the Euler rates) and ``wrap_angle``;
2. the domain clamp's fast path: the hemisphere {|p| ≤ R_D, z ≥ 0} is tested (a point outside:
   status :data:`NEEDS_CLAMP`, the host runs ``domain.clamp`` on the same candidates and resumes at
   phase 1); the cuboid is clipped here (as ``np.clip``); any other domain always needs the host;
3. the discrete safety guard's fast path: an airborne pair closer than r_i + r_j gives status
   :data:`TOO_CLOSE` (the host runs the NumPy slow path from the same inputs and resumes at phase 2);
4. with the final positions: ``after_move`` (speed, Γ_i, the ζ4 swept yaw, mode times), the pair
   distances, the next step's neighbour reach (d ≤ 2R_i + r_i + r_j, i ≠ j; the host ands in who is
   airborne then) and collision tracking (the least airborne pair distance, onsets).

Disturbances stay on the host (their generators): actuation noise and the gust velocity come in
as columns. The kernel takes ONE packed float64 matrix (N, W): columns by name (:data:`_C`), then
the variable blocks (mode times, the (N, N) distances, reach and collision flags) whose offsets,
like the scalars (dt, domain, flags), sit in row 0's parameter columns (:data:`_P`): one compiled
kernel for every team size and domain, one ndarray argument per launch.

Arithmetic follows the NumPy reference operation by operation, so on the CPU the results are
bitwise the same (cos, sin and tan are geometry.portable's, in kernels .portable_ti's: issue 34): ``np.linalg.norm`` of rows sums
(x² + y²) + z²; the general R_1 v is ``einsum``'s ((0 + R_0 v_0) + R_2 v_2) + R_1 v_1; the eq. 49
sum is :func:`~taichi_cov.model.waypoints.actuation_increments`'s (u + w) + (v + s) order. Taichi compiles with
fast math (no NaNs assumed), so NaN, inf and the sign of zero are tested on the bits; and a Python float
in a kernel is an f32 constant (default_fp), so every inexact constant and float variable is ``ti.f64``.
"""

import math

import numpy as np
import taichi as ti

from .exact import finite as _finite, is_nan as _is_nan, is_zero as _is_zero, opaque as _k
from .exact import wrap_angle as _wrap
from . import portable_ti as _pt
from .records import _table

#: launch results (row 0, column ``_O.status``)
DONE, NEEDS_CLAMP, TOO_CLOSE = 0, 1, 2
#: domain kinds the kernel knows (``_P.kind``): anything else is clamped by the host
OTHER, HEMISPHERE, CUBOID = 0, 1, 2

#: per-agent columns; ``new`` holds the candidate positions, then the final ones
_C = _table(cmd=4, noise=4, gust=3, pos=3, roll=1, pitch=1, yaw=1, air=1, mode=1,
            u_max=1, s_max=1, body=1, R=1,
            energy=1, gamma=1, swept=1,  # updated in place: energy, Γ_i since take-off, the ζ4 swept yaw
            applied=4, new=3, roll_new=1, pitch_new=1, yaw_new=1, speed=1)
#: parameters, in row 0 after the per-agent columns
_P = _table(phase=1, dt=1, nan=1, zero=1, kind=1, lo=3, hi=3, radius=1, hybrid=1, noise=1, gust=1, scan_mode=1, gamma=4,
            c_mode_time=1, c_dist=1, c_reach=1, c_coll=1)
#: results, in row 0 after the parameters: status, level flight, airborne pairs, their least distance, onsets
_O = _table(status=1, level=1, pairs=1, min_d=1, onsets=1)
P0 = _C.width
O0 = P0 + _P.width
FIXED = O0 + _O.width



@ti.func
def _mul(a, b, zb):
    return _k(a * b, zb)


@ti.func
def _norm(x, y, z, zb):
    """np.linalg.norm of a row: sqrt((x² + y²) + z²)."""
    return ti.sqrt(_k(_mul(x, x, zb) + _mul(y, y, zb), zb) + _mul(z, z, zb))


@ti.func
def _gamma_sum(u, v, w, s, g0, g1, g2, g3, zb):
    """waypoints.actuation_increments' sum: (γ_u|u| + γ_w|w|) + (γ_v|v| + γ_s|s|)."""
    return _k(_k(_mul(ti.abs(u), g0, zb) + _mul(ti.abs(w), g2, zb), zb)
              + _k(_mul(ti.abs(v), g1, zb) + _mul(ti.abs(s), g3, zb), zb), zb)


@ti.func
def _plus_zero(x):
    """0.0 + x: x, with −0.0 turned into +0.0 (fast math may drop an explicit 0.0 + x)."""
    r = x
    if _is_zero(x):
        r = ti.bit_cast(ti.u64(0), ti.f64)
    return r


@ti.func
def _act(io: ti.template(), r0, n, dt, zb):
    """Saturation, energy, eq. 1 velocity and the candidate positions, eq. 2 and the wrap; the domain."""
    level = 1
    for i in range(n):
        if not (_is_zero(io[r0 + i, _C.roll]) and _is_zero(io[r0 + i, _C.pitch])):
            level = 0
    io[r0, O0 + _O.level] = level
    noise = io[r0, P0 + _P.noise] != 0.0
    gust = io[r0, P0 + _P.gust] != 0.0
    kind = ti.cast(io[r0, P0 + _P.kind], ti.i32)
    g0, g1, g2, g3 = io[r0, P0 + _P.gamma], io[r0, P0 + _P.gamma + 1], io[r0, P0 + _P.gamma + 2], io[r0, P0 + _P.gamma + 3]
    r_dom = io[r0, P0 + _P.radius]
    status = DONE
    for i in range(n):
        # kinematics.saturate
        u, v, w, s = ti.f64(0.0), ti.f64(0.0), ti.f64(0.0), ti.f64(0.0)
        if _finite(io[r0 + i, _C.cmd]):
            u = io[r0 + i, _C.cmd]
        if _finite(io[r0 + i, _C.cmd + 1]):
            v = io[r0 + i, _C.cmd + 1]
        if _finite(io[r0 + i, _C.cmd + 2]):
            w = io[r0 + i, _C.cmd + 2]
        if _finite(io[r0 + i, _C.cmd + 3]):
            s = io[r0 + i, _C.cmd + 3]
        speed = _norm(u, v, w, zb)
        u_max = io[r0 + i, _C.u_max]
        if speed > u_max:
            scale = u_max / ti.max(speed, ti.f64(1e-300))
            u, v, w = _mul(u, scale, zb), _mul(v, scale, zb), _mul(w, scale, zb)
        s_max = io[r0 + i, _C.s_max]
        if s < -s_max:
            s = -s_max
        elif s > s_max:
            s = s_max
        io[r0 + i, _C.applied], io[r0 + i, _C.applied + 1], io[r0 + i, _C.applied + 2], io[r0 + i, _C.applied + 3] = u, v, w, s
        io[r0 + i, _C.energy] += _mul(_gamma_sum(u, v, w, s, g0, g1, g2, g3, zb), dt, zb)  # eq. 49
        if noise:  # issue 17: the vehicle flies the command plus the host's noise
            u, v, w, s = (u + io[r0 + i, _C.noise], v + io[r0 + i, _C.noise + 1], w + io[r0 + i, _C.noise + 2],
                          s + io[r0 + i, _C.noise + 3])
        roll, pitch, yaw = io[r0 + i, _C.roll], io[r0 + i, _C.pitch], io[r0 + i, _C.yaw]
        sp, cp = _pt.sincos(yaw, zb)  # geometry.portable's, as kinematics' (issue 34)
        vx, vy, vz = ti.f64(0.0), ti.f64(0.0), ti.f64(0.0)
        roll_new, pitch_new, yaw_rate = roll, pitch, s
        if level:  # eq. 1 with Φ = Θ = 0
            vx = _mul(cp, u, zb) - _mul(sp, v, zb)
            vy = _mul(sp, u, zb) + _mul(cp, v, zb)
            vz = w
        else:  # eq. 1: R_1 [u v w]ᵀ (reference.rotation), then eq. 2
            sf, cf = _pt.sincos(roll, zb)
            st, ct = _pt.sincos(pitch, zb)
            sfst, cfst = _mul(sf, st, zb), _mul(cf, st, zb)
            r01 = _k(_mul(sfst, cp, zb) - _mul(cf, sp, zb), zb)
            r02 = _k(_mul(cfst, cp, zb) + _mul(sf, sp, zb), zb)
            r11 = _k(_mul(sfst, sp, zb) + _mul(cf, cp, zb), zb)
            r12 = _k(_mul(cfst, sp, zb) - _mul(sf, cp, zb), zb)
            vx = _k(_plus_zero(_mul(_mul(ct, cp, zb), u, zb)) + _mul(r02, w, zb), zb) + _mul(r01, v, zb)
            vy = _k(_plus_zero(_mul(_mul(ct, sp, zb), u, zb)) + _mul(r12, w, zb), zb) + _mul(r11, v, zb)
            vz = _k(_plus_zero(_mul(-st, u, zb)) + _mul(_mul(cf, ct, zb), w, zb), zb) + _mul(_mul(sf, ct, zb), v, zb)
            roll_new = roll + _mul(_mul(_mul(cf, _pt.tan(pitch, zb), zb), s, zb), dt, zb)
            pitch_new = pitch + _mul(_mul(-sf, s, zb), dt, zb)
            yaw_rate = _mul(_k(cf / ct, zb), s, zb)
        air = io[r0 + i, _C.air] != 0.0
        if gust:
            vx, vy, vz = _k(vx, zb) + io[r0 + i, _C.gust], _k(vy, zb) + io[r0 + i, _C.gust + 1], _k(vz, zb) + io[r0 + i, _C.gust + 2]
        if not air:
            vx, vy, vz = 0.0, 0.0, 0.0
            yaw_rate = 0.0
        io[r0 + i, _C.roll_new], io[r0 + i, _C.pitch_new] = roll_new, pitch_new
        io[r0 + i, _C.yaw_new] = _wrap(yaw + _mul(yaw_rate, dt, zb), io[r0, P0 + _P.nan])
        x = io[r0 + i, _C.pos] + _mul(_k(vx, zb), dt, zb)
        y = io[r0 + i, _C.pos + 1] + _mul(_k(vy, zb), dt, zb)
        z = io[r0 + i, _C.pos + 2] + _mul(_k(vz, zb), dt, zb)
        if air:
            if kind == HEMISPHERE:  # Hemisphere.clamp moves nothing unless a point is outside
                norm = _norm(x, y, z, zb)
                if (norm > r_dom and not _is_nan(norm)) or (z < 0.0 and not _is_nan(z)):
                    status = NEEDS_CLAMP
            elif kind == CUBOID:  # Cuboid.clamp: np.clip(p, lo, hi)
                x = _clip(x, io[r0, P0 + _P.lo], io[r0, P0 + _P.hi])
                y = _clip(y, io[r0, P0 + _P.lo + 1], io[r0, P0 + _P.hi + 1])
                z = _clip(z, io[r0, P0 + _P.lo + 2], io[r0, P0 + _P.hi + 2])
            else:
                status = NEEDS_CLAMP
        else:
            x, y, z = io[r0 + i, _C.pos], io[r0 + i, _C.pos + 1], io[r0 + i, _C.pos + 2]
        io[r0 + i, _C.new], io[r0 + i, _C.new + 1], io[r0 + i, _C.new + 2] = x, y, z
    return status


@ti.func
def _clip(x, lo, hi):
    """np.clip(x, lo, hi) with array bounds (lo <= hi): min(max(x, lo), hi) where max(x, lo) is x only if
    x > lo (so −0.0 at lo = 0.0 becomes +0.0), min(x, hi) x only if x < hi; NaN stays."""
    r = x
    if not _is_nan(x):
        if not x > lo:
            r = lo
        if not r < hi:
            r = hi
    return r


@ti.func
def _distance(io: ti.template(), r0, i, j, zb):
    """simulation.pair_distances: sqrt((dx² + dy²) + dz²) of the new positions, dx = x_i − x_j."""
    return _norm(io[r0 + i, _C.new] - io[r0 + j, _C.new], io[r0 + i, _C.new + 1] - io[r0 + j, _C.new + 1],
                 io[r0 + i, _C.new + 2] - io[r0 + j, _C.new + 2], zb)


@ti.func
def _guard(io: ti.template(), r0, n, zb):
    """The safety guard's test: TOO_CLOSE when an airborne pair is not farther apart than r_i + r_j."""
    status = DONE
    for i in range(n):
        if io[r0 + i, _C.air] != 0.0:
            for j in range(i + 1, n):
                if io[r0 + j, _C.air] != 0.0:
                    d = _distance(io, r0, i, j, zb)
                    if _is_nan(d) or d <= io[r0 + i, _C.body] + io[r0 + j, _C.body]:
                        status = TOO_CLOSE
    return status


@ti.func
def _finish(io: ti.template(), r0, n, dt, zb):
    """With the final positions: after_move, pair distances, neighbour reach, collision tracking."""
    c_dist = ti.cast(io[r0, P0 + _P.c_dist], ti.i32)
    c_reach = ti.cast(io[r0, P0 + _P.c_reach], ti.i32)
    c_coll = ti.cast(io[r0, P0 + _P.c_coll], ti.i32)
    n_air = 0
    for i in range(n):
        if io[r0 + i, _C.air] != 0.0:
            n_air += 1
    pairs = n_air >= 2
    min_d = ti.f64(0.0)  # no inf literal: fast math assumes no infinities
    have = 0
    onsets = 0
    for i in range(n):
        io[r0 + i, c_dist + i] = 0.0
        io[r0 + i, c_reach + i] = 0.0
        io[r0 + i, c_coll + i] = 0.0
        air_i = io[r0 + i, _C.air] != 0.0
        r_i = io[r0 + i, _C.body]
        reach_i = _k(_mul(2.0, io[r0 + i, _C.R], zb) + r_i, zb)
        for j in range(i + 1, n):
            d = _distance(io, r0, i, j, zb)
            io[r0 + i, c_dist + j] = d
            io[r0 + j, c_dist + i] = d
            r_j = io[r0 + j, _C.body]
            io[r0 + i, c_reach + j] = 1.0 if d <= reach_i + r_j else 0.0  # _neighbours, before "j airborne"
            io[r0 + j, c_reach + i] = 1.0 if d <= _k(_mul(2.0, io[r0 + j, _C.R], zb) + r_j, zb) + r_i else 0.0
            now = ti.f64(0.0)
            if pairs and air_i and io[r0 + j, _C.air] != 0.0:
                if have == 0 or d < min_d:
                    min_d, have = d, 1
                if d < r_i + r_j:
                    now = 1.0
                    if io[r0 + i, c_coll + j] == 0.0:
                        onsets += 1
            io[r0 + i, c_coll + j] = now
            io[r0 + j, c_coll + i] = 0.0
    io[r0, O0 + _O.pairs] = 1.0 if pairs else 0.0
    io[r0, O0 + _O.min_d] = min_d
    io[r0, O0 + _O.onsets] = onsets
    if io[r0, P0 + _P.hybrid] != 0.0:  # HybridProtocol.after_move
        g0, g1, g2, g3 = io[r0, P0 + _P.gamma], io[r0, P0 + _P.gamma + 1], io[r0, P0 + _P.gamma + 2], \
            io[r0, P0 + _P.gamma + 3]
        c_time = ti.cast(io[r0, P0 + _P.c_mode_time], ti.i32)
        scan = io[r0, P0 + _P.scan_mode]
        for i in range(n):
            io[r0 + i, _C.speed] = _norm(io[r0 + i, _C.new] - io[r0 + i, _C.pos], io[r0 + i, _C.new + 1] - io[r0 + i, _C.pos + 1],
                                    io[r0 + i, _C.new + 2] - io[r0 + i, _C.pos + 2], zb) / dt
            if io[r0 + i, _C.air] != 0.0:
                u, v, w, s = io[r0 + i, _C.applied], io[r0 + i, _C.applied + 1], io[r0 + i, _C.applied + 2], io[r0 + i, _C.applied + 3]
                io[r0 + i, _C.gamma] += _mul(dt, _gamma_sum(u, v, w, s, g0, g1, g2, g3, zb), zb)
                if io[r0 + i, _C.mode] == scan:
                    io[r0 + i, _C.swept] += _mul(ti.abs(s), dt, zb)
            m = ti.cast(io[r0 + i, _C.mode], ti.i32)
            io[r0 + i, c_time + m] += dt


@ti.func
def _team(io: ti.template(), r0, n):
    """The motion stage of the team in rows r0 … r0 + n − 1 (its parameters and results in row r0)."""
    dt = io[r0, P0 + _P.dt]
    phase = ti.cast(io[r0, P0 + _P.phase], ti.i32)
    zb = ti.bit_cast(io[r0, P0 + _P.zero], ti.u64)
    status = DONE
    if phase == 0:
        status = _act(io, r0, n, dt, zb)
    if status == DONE and phase <= 1:
        status = _guard(io, r0, n, zb)
    if status == DONE:
        _finish(io, r0, n, dt, zb)
    io[r0, O0 + _O.status] = status


@ti.kernel
def _motion(io: ti.types.ndarray(dtype=ti.f64, ndim=2)):
    ti.loop_config(serialize=True)  # one serial task: a few hundred operations per agent
    for _ in range(1):
        _team(io, 0, io.shape[0])


@ti.kernel
def _motion_teams(io: ti.types.ndarray(dtype=ti.f64, ndim=2), n: ti.i32, run: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """:func:`_motion` of every team b with run[b] ≠ 0, team b in rows b·n … b·n + n − 1 (issue 21)."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        for b in range(run.shape[0]):
            if run[b] != 0:
                _team(io, b * n, n)


class MotionStage:
    """The packed matrix of the motion stage for a team of ``n`` and its launches (see the module doc).

    ``domain``: a ``geometry.domains`` Hemisphere or Cuboid is handled in the kernel (``kind`` by class
    name, so no geometry import is needed), anything else by the host. ``gamma``: eq. 49's γ.
    ``hybrid``: also do ``HybridProtocol.after_move`` (``n_modes`` mode-time columns, ``scan_mode`` the
    code of ζ4)."""

    def __init__(self, n: int, dt: float, u_max: np.ndarray, yaw_rate_max: np.ndarray, body: np.ndarray,
                 sensing_range: np.ndarray, gamma, domain, noise: bool, gust: bool, hybrid: bool,
                 n_modes: int, scan_mode: int) -> None:
        self.n = n
        self.hybrid = bool(hybrid)
        c_time = FIXED
        self.c_time, self.c_dist = c_time, c_time + n_modes
        self.c_reach, self.c_coll = self.c_dist + n, self.c_dist + 2 * n
        self.io = io = np.zeros((n, self.c_coll + n), dtype=np.float64)
        io[:, _C.u_max], io[:, _C.s_max], io[:, _C.body], io[:, _C.R] = u_max, yaw_rate_max, body, sensing_range
        par = io[0, P0:O0]
        par[_P.dt] = dt
        par[_P.nan] = math.nan
        kind = type(domain).__name__
        if kind == "Hemisphere":
            par[_P.kind] = HEMISPHERE
            par[_P.radius] = float(domain.radius) - 0.0  # Hemisphere.clamp's r = R_D − margin
        elif kind == "Cuboid":
            par[_P.kind] = CUBOID
            lo, hi = domain.bounds
            par[_P.lo:_P.lo + 3] = lo + 0.0  # Cuboid.clamp's bounds at margin 0
            par[_P.hi:_P.hi + 3] = hi - 0.0
        else:
            par[_P.kind] = OTHER
        par[_P.hybrid], par[_P.noise], par[_P.gust] = float(hybrid), float(noise), float(gust)
        par[_P.scan_mode] = scan_mode
        par[_P.gamma:_P.gamma + 4] = np.asarray(gamma, dtype=np.float64).reshape(4)
        par[_P.c_mode_time], par[_P.c_dist] = self.c_time, self.c_dist
        par[_P.c_reach], par[_P.c_coll] = self.c_reach, self.c_coll
        self._out = io[0, O0:FIXED]  # a view: the results of the last launch
        #: the (N, N) distances of the last committed positions (a copy: the simulation's distance cache)
        self.distances: np.ndarray | None = None
        #: the last launch's collision tracking is still to be committed (``Simulation._track_distances``)
        self.tracking = False
        self.fallbacks = {"clamp": 0, "guard": 0}  #: launches the host had to finish (counters)

    def launch(self, st, cmd: np.ndarray, noise: "np.ndarray | None", gust: "np.ndarray | None",
               in_collision: np.ndarray) -> int:
        """Fill the matrix from the state ``st`` (an AgentState) and the (N, 4) commands; run from phase 0."""
        self.fill(st, cmd, noise, gust, in_collision)
        return self.resume(0)

    def fill(self, st, cmd: np.ndarray, noise: "np.ndarray | None", gust: "np.ndarray | None",
             in_collision: np.ndarray) -> None:
        """Fill the matrix for a launch from phase 0 (:meth:`resume`, or the batch's :meth:`MotionBatch.launch`)."""
        io = self.io
        io[:, _C.cmd:_C.cmd + 4] = cmd
        io[:, _C.pos:_C.pos + 3] = st.position
        io[:, _C.roll] = st.roll
        io[:, _C.pitch] = st.pitch
        io[:, _C.yaw] = st.yaw
        io[:, _C.air] = st.airborne
        io[:, _C.energy] = st.energy
        if noise is not None:
            io[:, _C.noise:_C.noise + 4] = noise
        if gust is not None:
            io[:, _C.gust:_C.gust + 3] = gust
        if self.hybrid:
            io[:, _C.mode] = st.mode
            io[:, _C.gamma] = st.gamma_acc
            io[:, _C.swept] = st.yaw_swept
            io[:, self.c_time:self.c_dist] = st.mode_time
        io[:, self.c_coll:] = in_collision
        io[0, P0 + _P.phase] = 0

    def resume(self, phase: int, new: "np.ndarray | None" = None) -> int:
        """Run from ``phase`` (1: the guard's test on ``new``; 2: the final positions ``new``); the status."""
        self.prepare(phase, new)
        _motion(self.io)
        return self.status()

    def prepare(self, phase: int, new: "np.ndarray | None" = None) -> None:
        """Set up a launch from ``phase`` with the positions ``new`` (:meth:`resume`, or a batch's launch)."""
        if new is not None:
            self.io[:, _C.new:_C.new + 3] = new
        self.io[0, P0 + _P.phase] = phase

    def status(self) -> int:
        """The last launch's status (and the host fallbacks it asks for, counted)."""
        status = int(self._out[_O.status])
        if status == NEEDS_CLAMP:
            self.fallbacks["clamp"] += 1
        elif status == TOO_CLOSE:
            self.fallbacks["guard"] += 1
        return status

    @property
    def candidates(self) -> np.ndarray:
        """(N, 3): the positions the launch stopped at (the unclamped ones for NEEDS_CLAMP, the clamped
        ones for TOO_CLOSE); a view."""
        return self.io[:, _C.new:_C.new + 3]

    def commit(self, st) -> np.ndarray:
        """Write the finished launch into ``st``; return the applied (saturated) commands (N, 4)."""
        io = self.io
        st.position[:] = io[:, _C.new:_C.new + 3]
        if not self._out[_O.level]:
            st.roll[:] = io[:, _C.roll_new]
            st.pitch[:] = io[:, _C.pitch_new]
        st.yaw[:] = io[:, _C.yaw_new]
        st.energy[:] = io[:, _C.energy]
        if self.hybrid:
            st.last_speed[:] = io[:, _C.speed]
            st.gamma_acc[:] = io[:, _C.gamma]
            st.yaw_swept[:] = io[:, _C.swept]
            st.mode_time[:] = io[:, self.c_time:self.c_dist]
        self.distances = io[:, self.c_dist:self.c_reach].copy()
        self.tracking = True
        return io[:, _C.applied:_C.applied + 4].copy()

    def track(self) -> "tuple[bool, float, int, np.ndarray]":
        """The last launch's collision tracking, once: airborne pairs exist, their least distance, the
        onsets, the new (N, N) in-collision matrix (pairs i < j)."""
        self.tracking = False
        out = self._out
        return bool(out[_O.pairs]), float(out[_O.min_d]), int(out[_O.onsets]), self.io[:, self.c_coll:] != 0.0

    def neighbours(self, airborne: np.ndarray) -> np.ndarray:
        """(N, N) bool of ``Simulation._neighbours`` for the committed positions and ``airborne`` now."""
        return (self.io[:, self.c_reach:self.c_coll] != 0.0) & airborne[None, :]


class MotionBatch:
    """The motion stages of B teams of one scenario in one matrix: one launch for all of them (issue 21).

    Each team's :class:`MotionStage` keeps working on its rows (a view, :meth:`attach`), so filling, the
    host's fallbacks (a single-team :meth:`MotionStage.resume`) and committing are unchanged; the batch only
    runs phase 0 of the teams that asked for it in one launch."""

    def __init__(self, n_envs: int) -> None:
        self.n_envs = int(n_envs)
        self.io: "np.ndarray | None" = None  # (n_envs · n, width), made for the first team attached
        self.n = 0
        self._attached: list = [None] * self.n_envs  # the stage on each team's rows

    def attach(self, stage: MotionStage, env: int) -> None:
        """Move ``stage``'s matrix into rows env·n … env·n + n − 1 (once per stage)."""
        if self._attached[env] is stage:
            return
        if self.io is None:
            self.n = stage.n
            self.io = np.zeros((self.n_envs * stage.n, stage.io.shape[1]), dtype=np.float64)
        rows = self.io[env * self.n:(env + 1) * self.n]
        if stage.io.shape != rows.shape:
            raise ValueError(f"motion stage of shape {stage.io.shape}: the batch's teams are {rows.shape}")
        rows[:] = stage.io
        stage.io = rows
        stage._out = rows[0, O0:FIXED]
        self._attached[env] = stage

    def launch(self, envs: "list[int]") -> None:
        """The (filled or prepared) teams ``envs`` from their phases, in one launch; each reads its status with
        :meth:`MotionStage.status`."""
        run = np.zeros(self.n_envs, dtype=np.int32)
        run[envs] = 1
        _motion_teams(self.io, self.n, run)
