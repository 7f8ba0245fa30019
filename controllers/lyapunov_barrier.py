"""Lyapunov-barrier waypoint tracker (eq. 52–57) for global coverage, subdomain transfer and waypoint scan.

Pure NumPy, no state. All positions are world-frame (G) metres, angles in radians.

Deviations from the paper, each documented where it is applied:

* σ_ij (the bump of §3.2) uses the paper's cubic coefficients verbatim. That cubic is the
  cubic Hermite step: it is C¹ at R_z and R_i, but **not C²** as the paper claims — its second
  derivative jumps by ∓6/(R_i − R_z)² at both ends. ``kind="quintic"`` offers a C² alternative
  (quintic smoothstep); the default is the paper's cubic.
* c_4ij is clamped at a tiny positive floor (``c4_floor``) so the barrier never produces NaN/inf
  at or inside contact; below the floor the gradient keeps the repulsive direction −(p_i − p_j).
* eq. 55 flies at full speed U_max; :func:`tracker_velocity` scales the speed by
  min(1, ‖p_i − p_*‖ / slow_radius) (arrival softening) so an Euler-integrated agent does not chatter
  around p_* at U_max. slow_radius = 0 recovers eq. 55 exactly.
"""
from __future__ import annotations

import math
import sys
import threading
from typing import Any, Literal, Mapping

import numpy as np

from geometry import portable as pm
from taichi_cov.control import SettingsError, TrackerView, TrackerViews
from taichi_cov.model.kinematics import to_body, wrap_angle  # wrap_angle re-exported for plug-in authors
from taichi_cov.model.waypoints import transfer_yaw  # noqa: F401 - eq. 57 lives in the core; re-exported

#: default floor on c_4ij = ‖p_i − p_j‖² − (r_i + r_j)² [m²]
C4_FLOOR = 1e-12
#: below this ‖∇ν‖ the tracker treats the agent as at a critical point and commands zero velocity
GRAD_EPS = 1e-14

SigmaKind = Literal["cubic", "quintic"]


def _check_bump(r_sum, R_z, R_i) -> None:
    """Raise unless r_sum < R_z < R_i (element-wise)."""
    r_sum, R_z, R_i = np.broadcast_arrays(np.asarray(r_sum, float), np.asarray(R_z, float), np.asarray(R_i, float))
    if np.any(~(r_sum < R_z)) or np.any(~(R_z < R_i)):
        raise ValueError(f"bump needs r_i + r_j < R_z < R_i, got r_sum={r_sum}, R_z={R_z}, R_i={R_i}")


def _dot(a, b):
    """a · b of 3-vectors summed (a0 b0 + a1 b1) + a2 b2, not by the BLAS (whose order depends on the CPU)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cubic_coefficients(R_z, R_i):
    """A, B, C, D of the σ_ij cubic (§3.2, below eq. 53)."""
    k = pm.cube(R_z - R_i)
    A = -2.0 / k  # §3.2 bump coefficient A
    B = 3.0 * (R_z + R_i) / k  # §3.2 bump coefficient B
    C = -6.0 * R_z * R_i / k  # §3.2 bump coefficient C
    D = R_i ** 2 * (3.0 * R_z - R_i) / k  # §3.2 bump coefficient D
    return A, B, C, D


def sigma(d, r_sum, R_z, R_i, kind: SigmaKind = "cubic") -> np.ndarray | float:
    """σ_ij(d): 1 for d ≤ R_z, a smooth step on (R_z, R_i), 0 for d ≥ R_i (§3.2).

    The paper's cubic (``kind="cubic"``, default) is only C¹: σ'' jumps at R_z and R_i.
    ``kind="quintic"`` is 1 − (10t³ − 15t⁴ + 6t⁵), t = (d − R_z)/(R_i − R_z), which is C².
    d < r_sum (interpenetration) also returns 1. Arrays broadcast.
    """
    _check_bump(r_sum, R_z, R_i)
    d = np.asarray(d, dtype=np.float64)
    R_z = np.asarray(R_z, dtype=np.float64)
    R_i = np.asarray(R_i, dtype=np.float64)
    if kind == "cubic":
        A, B, C, D = _cubic_coefficients(R_z, R_i)
        mid = A * pm.cube(d) + B * d ** 2 + C * d + D  # §3.2 σ_ij, R_z < d < R_i
    elif kind == "quintic":
        t = (d - R_z) / (R_i - R_z)
        mid = 1.0 - pm.cube(t) * (10.0 - 15.0 * t + 6.0 * t * t)  # C² replacement of the §3.2 cubic
    else:
        raise ValueError(f"sigma kind must be 'cubic' or 'quintic', got {kind!r}")
    out = np.where(d <= R_z, 1.0, np.where(d >= R_i, 0.0, mid))
    return float(out) if out.ndim == 0 else out


def sigma_derivative(d, r_sum, R_z, R_i, kind: SigmaKind = "cubic") -> np.ndarray | float:
    """dσ_ij/dd; zero outside (R_z, R_i)."""
    _check_bump(r_sum, R_z, R_i)
    d = np.asarray(d, dtype=np.float64)
    R_z = np.asarray(R_z, dtype=np.float64)
    R_i = np.asarray(R_i, dtype=np.float64)
    if kind == "cubic":
        A, B, C, _ = _cubic_coefficients(R_z, R_i)
        mid = 3.0 * A * d ** 2 + 2.0 * B * d + C  # d/dd of the §3.2 cubic
    elif kind == "quintic":
        L = R_i - R_z
        t = (d - R_z) / L
        mid = -30.0 * t * t * (1.0 - t) ** 2 / L
    else:
        raise ValueError(f"sigma kind must be 'cubic' or 'quintic', got {kind!r}")
    out = np.where((d > R_z) & (d < R_i), mid, 0.0)
    return float(out) if out.ndim == 0 else out


def _pair_terms(p_i, p_target, others, r_i, r_others, R_i, R_z, c4_floor, kind):
    """Per-neighbour quantities: diff (M,3), d, c4 (floored), q (eq. 53), σ, σ'."""
    p_i = np.asarray(p_i, dtype=np.float64).reshape(3)
    p_t = np.asarray(p_target, dtype=np.float64).reshape(3)
    P = np.asarray(others, dtype=np.float64).reshape(-1, 3)
    r_sum = float(r_i) + np.broadcast_to(np.asarray(r_others, dtype=np.float64), (len(P),))
    R_z = np.broadcast_to(np.asarray(R_z, dtype=np.float64), (len(P),))
    diff = p_i[None, :] - P
    d2 = np.einsum("ij,ij->i", diff, diff)
    d = np.sqrt(d2)
    dt = p_t[None, :] - P
    c4 = np.maximum(d2 - r_sum ** 2, c4_floor)  # c_4ij, floored
    c4_star = np.maximum(np.einsum("ij,ij->i", dt, dt) - r_sum ** 2, c4_floor)  # c_4ij at p_*
    q = -pm.log(c4) + pm.log(c4_star)  # eq. 53: q_ij = b_ij(p_i) − b_ij(p_*), b = −ln c_4ij
    if len(P):
        s = np.asarray(sigma(d, r_sum, R_z, R_i, kind), dtype=np.float64)
        ds = np.asarray(sigma_derivative(d, r_sum, R_z, R_i, kind), dtype=np.float64)
    else:
        s = ds = np.zeros(0)
    return p_i, p_t, diff, d, c4, q, s, ds


def _nu_and_gradient(p_i, p_target, others, r_i, r_others, R_i, R_z, c4_floor, kind):
    """ν_i and ∂ν_i/∂p_i."""
    if len(others) == 0:  # no neighbour: ν_i = V_i0 (eq. 52), the same numbers as the general path
        e = np.asarray(p_i, dtype=np.float64).reshape(3) - np.asarray(p_target, dtype=np.float64).reshape(3)
        return float(_dot(e, e)), 2.0 * e
    p_i, p_t, diff, d, c4, q, s, ds = _pair_terms(p_i, p_target, others, r_i, r_others, R_i, R_z, c4_floor, kind)
    e = p_i - p_t
    nu = float(_dot(e, e) + np.sum(s * q * q))  # ν_i = V_i0 (eq. 52) + Σ_j σ_ij q_ij²
    with np.errstate(divide="ignore", invalid="ignore"):
        unit = np.where(d[:, None] > 0, diff / np.where(d > 0, d, 1.0)[:, None], 0.0)
    # ∂q/∂p_i = −2 (p_i − p_j) / c_4ij ; ∂σ/∂p_i = σ' (p_i − p_j)/d
    grad = 2.0 * e + np.sum((ds * q * q)[:, None] * unit + (s * 2.0 * q)[:, None] * (-2.0 * diff / c4[:, None]),
                            axis=0)
    return nu, grad


def lyapunov(p_i, p_target, others, r_i: float, r_others, R_i: float, R_z, *,
             c4_floor: float = C4_FLOOR, kind: SigmaKind = "cubic") -> float:
    """V_i = ν_i / (1 + ν_i) (eq. 54), ν_i = ‖p_i − p_*‖² + Σ_j σ_ij q_ij² (eq. 52–53).

    ``others`` (M,3) and ``r_others`` (M,) are the neighbours; ``R_z`` is a float or (M,) per pair.
    """
    nu, _ = _nu_and_gradient(p_i, p_target, others, r_i, r_others, R_i, R_z, c4_floor, kind)
    return nu / (1.0 + nu)  # eq. 54


def lyapunov_gradient(p_i, p_target, others, r_i: float, r_others, R_i: float, R_z, *,
                      c4_floor: float = C4_FLOOR, kind: SigmaKind = "cubic") -> np.ndarray:
    """Analytic ∂V_i/∂p_i (3,) = ∇ν_i / (1 + ν_i)²."""
    nu, g = _nu_and_gradient(p_i, p_target, others, r_i, r_others, R_i, R_z, c4_floor, kind)
    return g / (1.0 + nu) ** 2  # d/dν of eq. 54


def tracker_velocity(p_i, p_target, others, r_i: float, r_others, R_i: float, R_z, u_max: float, *,
                     slow_radius: float, c4_floor: float = C4_FLOOR, kind: SigmaKind = "cubic") -> np.ndarray:
    """World-frame velocity of eq. 55: −∇V_i U_max / ‖∇V_i‖, never NaN/inf.

    Deviation (arrival softening): the speed is U_max · min(1, ‖p_i − p_*‖ / slow_radius); with
    slow_radius ≥ U_max·dt an explicit-Euler step cannot overshoot p_* through the nominal term.
    slow_radius = 0 gives eq. 55 unchanged. Zero is returned where ‖∇ν_i‖ vanishes (at p_*).
    The direction is taken from ∇ν_i, parallel to ∇V_i (dV/dν > 0) but free of underflow.
    """
    nu, g = _nu_and_gradient(p_i, p_target, others, r_i, r_others, R_i, R_z, c4_floor, kind)
    n = math.sqrt(float(_dot(g, g)))
    if not math.isfinite(n) or n < GRAD_EPS:
        return np.zeros(3)
    e = np.asarray(p_i, float).reshape(3) - np.asarray(p_target, float).reshape(3)
    dist = math.sqrt(float(_dot(e, e)))
    scale = 1.0 if slow_radius <= 0.0 else min(1.0, dist / slow_radius)
    return -g * (float(u_max) * scale / n)  # eq. 55 (world frame, before R_1^{-1})




def yaw_command(psi: float, psi_target: float, gain: float, rate_max: float) -> float:
    """Ψ̇ command of eq. 56: gain · wrap(Ψ_* − Ψ), saturated at ±rate_max (R_23,3 = 1 when level)."""
    return float(np.clip(gain * wrap_angle(psi_target - psi), -rate_max, rate_max))  # eq. 56


TrackerInput = TrackerView  # the tracker role's view, defined in the core


class LyapunovBarrierTracker:
    """Body-frame (u, v, w, s) from eq. 55–56 (ζ1 global coverage, ζ2 transfer, ζ3 waypoint scan).

    For ζ3 the caller zeroes s; for ζ4 the caller issues its own constant s. ``compiled`` (keyword only,
    not a settings key) picks the batch's implementation: see :meth:`command_batch`.
    """

    role = "tracker"
    #: ``command_batch`` is a function of the views alone, row by row (given the batch's level-flight flag): a
    #: batch of simulations may call it once for all of their tracking agents (``taichi_cov.step.teams``)
    pure_batch = True

    #: the keys a ``[settings.lyapunov_barrier]`` table may hold
    SETTINGS = ("kind", "c4_floor")

    def __init__(self, spec: object = None, settings: Mapping[str, Any] | None = None, *,
                 kind: SigmaKind | None = None, c4_floor: float | None = None,
                 compiled: bool | None = None) -> None:
        table = dict(settings or {})
        unknown = sorted(set(table) - set(self.SETTINGS))
        if unknown:
            raise SettingsError(f"unknown key(s) {', '.join(unknown)}; allowed keys: {', '.join(self.SETTINGS)}")
        kind = table.get("kind", "cubic") if kind is None else kind
        c4_floor = table.get("c4_floor", C4_FLOOR) if c4_floor is None else c4_floor
        if kind not in ("cubic", "quintic"):
            raise SettingsError(f"kind = {kind!r}: must be \"cubic\" (the paper's) or \"quintic\"")
        if isinstance(c4_floor, bool) or not isinstance(c4_floor, (int, float)) or not (
                math.isfinite(c4_floor) and c4_floor > 0):
            raise SettingsError(f"c4_floor = {c4_floor!r}: must be a finite number > 0 [m²]")
        if not (compiled is None or isinstance(compiled, bool)):
            raise ValueError(f"compiled = {compiled!r}: must be None (compiled where Taichi runs on the CPU or CUDA), "
                             "True or False")
        self.kind = kind
        self.c4_floor = float(c4_floor)
        #: None: the compiled batch where available; False: always NumPy; True: compiled, or a RuntimeError
        self.compiled = compiled

    def command(self, state: TrackerInput) -> np.ndarray:
        """(u, v, w, s): world velocity of eq. 55 rotated by R_1^T, s from eq. 56 (a batch of one)."""
        return self.command_batch(TrackerViews.of([state]))[0]

    def command_batch(self, states: "TrackerViews | list[TrackerInput]") -> np.ndarray:
        """(M, 4): eq. 55–56 for M agents at once, every neighbour pair in one array (sums per agent
        in pair order). Compiled (one Taichi launch, the same numbers) where Taichi runs on the CPU or
        CUDA and ``compiled`` allows it, else :func:`commands_numpy`."""
        vs = TrackerViews.of(states)
        if len(vs) == 0:
            return np.zeros((0, 4))
        frac = vs.r_z_fraction
        if np.any(~((frac > 0.0) & (frac < 1.0))):
            raise ValueError(f"r_z_fraction must lie in (0, 1), got {frac[~((frac > 0.0) & (frac < 1.0))][0]}")
        if self.compiled is not False and _compiled_available(self.compiled):
            from . import _barrier_kernel

            out = _barrier_kernel.tracker_commands(vs, self.kind, self.c4_floor)
            if out is not None:  # None: a non-finite number or bad radii; the reference decides (and raises)
                return out
        return commands_numpy(vs, self.kind, self.c4_floor)


def _compiled_available(required: bool | None) -> bool:
    """True when Taichi is initialised on a backend with 64-bit log, cos and sin (CPU, CUDA) and this is the
    main thread (Taichi 1.7 compiles there only; the plug-in checker calls from threads); with ``required``
    a RuntimeError says why it is not."""
    ti = sys.modules.get("taichi")  # never imported here: a process without Taichi has no runtime
    why = None
    if ti is None or ti.lang.impl.get_runtime().prog is None:
        why = "Taichi is not initialised"
    elif threading.current_thread() is not threading.main_thread():
        why = "Taichi kernels run on the main thread only"
    elif ti.lang.impl.current_cfg().arch not in (ti.x64, ti.arm64, ti.cuda):
        why = f"the {ti.lang.impl.current_cfg().arch.name} backend has no 64-bit log, cos or sin"
    if why is not None and required:
        raise RuntimeError(f"compiled = True: {why}; run Taichi on the CPU or CUDA, or leave compiled unset")
    return why is None


def commands_numpy(vs: TrackerViews, kind: SigmaKind, c4_floor: float) -> np.ndarray:
    """(M, 4) tracker commands of eq. 55–56 in NumPy (``r_z_fraction`` checked by the caller): the
    reference of the compiled batch (``_barrier_kernel``) and the path without Taichi."""
    m = len(vs)
    frac = vs.r_z_fraction
    P, T, own = vs.position, vs.target, vs.owner
    r_self, R_i = vs.r_self, vs.sensing_range
    e = P - T
    nu = np.einsum("ij,ij->i", e, e)  # V_i0 (eq. 52)
    grad = 2.0 * e
    if len(own):
        O = vs.others
        r_sum = r_self[own] + vs.r_others
        R_z = r_sum + frac[own] * (R_i[own] - r_sum)
        diff = P[own] - O
        d2 = np.einsum("ij,ij->i", diff, diff)
        d = np.sqrt(d2)
        dt = T[own] - O
        c4 = np.maximum(d2 - r_sum ** 2, c4_floor)  # c_4ij, floored
        c4_star = np.maximum(np.einsum("ij,ij->i", dt, dt) - r_sum ** 2, c4_floor)
        q = -pm.log(c4) + pm.log(c4_star)  # eq. 53
        sg = np.asarray(sigma(d, r_sum, R_z, R_i[own], kind), dtype=np.float64)
        dsg = np.asarray(sigma_derivative(d, r_sum, R_z, R_i[own], kind), dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            unit = np.where(d[:, None] > 0, diff / np.where(d > 0, d, 1.0)[:, None], 0.0)
        pair = (dsg * q * q)[:, None] * unit + (sg * 2.0 * q)[:, None] * (-2.0 * diff / c4[:, None])
        nu = nu + np.bincount(own, weights=sg * q * q, minlength=m)  # + Σ_j σ_ij q_ij²
        grad = grad + np.stack([np.bincount(own, weights=pair[:, k], minlength=m) for k in range(3)], axis=1)
    n = np.sqrt(np.einsum("ij,ij->i", grad, grad))
    dist = np.sqrt(np.einsum("ij,ij->i", e, e))
    slow, u_max = vs.slow_radius, vs.u_max
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(slow <= 0.0, 1.0, np.minimum(1.0, dist / np.where(slow > 0.0, slow, 1.0)))
        ok = np.isfinite(n) & (n >= GRAD_EPS)
        vel = np.where(ok[:, None], -grad * (u_max * scale / np.where(ok, n, 1.0))[:, None], 0.0)  # eq. 55
    roll, pitch, yaw = vs.roll, vs.pitch, vs.yaw
    body = to_body(vel, roll, pitch, yaw)  # R_1^T v
    out = np.zeros((m, 4))
    out[:, :3] = body
    steer = vs.steer
    if steer.any():
        rate = vs.yaw_rate_max
        psi_dot = np.clip(vs.yaw_gain * wrap_angle(vs.target_yaw - yaw), -rate, rate)  # eq. 56
        s_cmd = np.clip(psi_dot * pm.cos(pitch) / pm.cos(roll), -rate, rate)
        out[:, 3] = np.where(steer, s_cmd, 0.0)
    return out
