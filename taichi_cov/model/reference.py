"""Plain NumPy reference of the sensing and coverage equations (eq. 3–8, 12, 16–21, 24–29, 38).

Small and readable on purpose: the Taichi kernels in :mod:`taichi_cov.kernels` are tested
against these functions. Everything is float64. Agent derivatives are with respect to the
agent's own state (x_i, y_i, z_i, Ψ_i, Θ_i); the body is held level (Φ_i = Θ_i = 0 unless given).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geometry import portable as pm

#: below this sin(φ) the angular derivatives are set to zero (the centre line, a set of measure zero)
SIN_PHI_EPS = 1e-9


@dataclass(frozen=True)
class Pose:
    """Agent position and 3-2-1 Euler angles [rad]."""

    position: np.ndarray
    yaw: float
    pitch: float = 0.0
    roll: float = 0.0


@dataclass(frozen=True)
class Sensor:
    """Spherical-sector footprint parameters of eq. 3–5."""

    sensing_range: float  # R_i
    half_angle: float  # α_i
    mu: float  # μ_i
    c1_normalised: bool = False  # use c_1i / R_i² (dimensionless) in eq. 5; see README


def _dot3(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """m @ v for (..., 3) rows and a 3-vector, summed (m0 v0 + m1 v1) + m2 v2 whatever the BLAS (issue 34)."""
    return m[..., 0] * v[0] + m[..., 1] * v[1] + m[..., 2] * v[2]


def rotation(roll, pitch, yaw) -> np.ndarray:
    """R_1 of eq. 1: body-frame vectors to the global frame G (3-2-1 Euler angles).

    Scalars give (3, 3); arrays of shape S give (*S, 3, 3) (``kinematics.rotation_batch`` is this).
    """
    (sf, cf), (st, ct), (sp, cp) = pm.sincos(roll), pm.sincos(pitch), pm.sincos(yaw)  # the same bits everywhere
    return np.stack([
        np.stack([ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp], -1),
        np.stack([ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp], -1),
        np.stack([-st, sf * ct, cf * ct], -1),
    ], -2)


def heading(yaw: float, pitch: float = 0.0) -> np.ndarray:
    """x̂_B resolved in G (the footprint's centre line)."""
    (sy, cy), (sp, cp) = pm.sincos(yaw), pm.sincos(pitch)
    return np.array([cy * cp, sy * cp, -sp])


def sensing(points: np.ndarray, pose: Pose, sensor: Sensor) -> np.ndarray:
    """S_i at each point (eq. 5); zero outside the footprint."""
    return sensing_with_gradient(points, pose, sensor)[0]


def sensing_with_gradient(points: np.ndarray, pose: Pose, sensor: Sensor):
    """S_i and its analytic derivatives: (S, dS/dp_i (n,3), dS/dΨ_i, dS/dΘ_i)."""
    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    d = P - np.asarray(pose.position, dtype=np.float64)
    r2 = np.einsum("ij,ij->i", d, d)
    r = np.sqrt(r2)
    R2 = sensor.sensing_range ** 2
    xb = heading(pose.yaw, pose.pitch)
    (sy, cy), (sp, cp) = pm.sincos(pose.yaw), pm.sincos(pose.pitch)
    dxb_dyaw = np.array([-sy * cp, cy * cp, 0.0])
    dxb_dpitch = np.array([-cy * sp, -sy * sp, -cp])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(r[:, None] > 0, d / np.where(r > 0, r, 1.0)[:, None], 0.0)
    c = np.clip(_dot3(u, xb), -1.0, 1.0)
    # eq. 3a with β = min{1, μ r²} (see README: the printed minus sign on the z term is read as a slip)
    small = sensor.mu * r2 < 1.0
    c1 = np.where(small, r2 * (sensor.mu * R2 - 1.0), R2 - r2)
    dc1_dp = np.where(small[:, None], -2.0 * d * (sensor.mu * R2 - 1.0), 2.0 * d)
    if sensor.c1_normalised:
        c1, dc1_dp = c1 / R2, dc1_dp / R2
    phi = pm.acos(c)  # eq. 4
    c2 = sensor.half_angle - phi  # eq. 3b
    inside = (c1 > 0) & (c2 > 0) & (r > 0)
    C1 = np.where(inside, c1, 0.0)
    C2 = np.where(inside, c2, 0.0)
    tot = np.where(inside, C1 + C2, 1.0)
    S = np.where(inside, C1 * C2 / tot, 0.0)  # eq. 5
    dS_dC1 = np.where(inside, (C2 / tot) ** 2, 0.0)
    dS_dC2 = np.where(inside, (C1 / tot) ** 2, 0.0)
    sphi = np.sqrt(np.maximum(0.0, 1.0 - c * c))
    ok = inside & (sphi > SIN_PHI_EPS)
    inv = np.where(ok, 1.0 / np.where(ok, sphi, 1.0), 0.0)
    rinv = np.where(ok, 1.0 / np.where(ok, r, 1.0), 0.0)
    # c = u·x̂ ; ∂c/∂p_i = −(x̂ − c u)/r ; ∂c2/∂q = (∂c/∂q)/sin φ
    dc2_dp = -(xb[None, :] - c[:, None] * u) * (rinv * inv)[:, None]
    dc2_dyaw = _dot3(u, dxb_dyaw) * inv
    dc2_dpitch = _dot3(u, dxb_dpitch) * inv
    grad_p = dS_dC1[:, None] * dc1_dp + dS_dC2[:, None] * dc2_dp
    grad_p = np.where(inside[:, None], grad_p, 0.0)
    return S, grad_p, dS_dC2 * dc2_dyaw, dS_dC2 * dc2_dpitch


def sensing_over_headings(points: np.ndarray, position, yaws, sensor: Sensor) -> np.ndarray:
    """S_i (eq. 5) at each point for a level pose at each heading in ``yaws``: shape (len(yaws), n).

    The same equations as :func:`sensing` with Θ = Φ = 0; c_1i and the unit vectors do not depend
    on Ψ, so they are computed once (eq. 51's grid search over headings needs only this).
    """
    return sensing_at_headings(level_geometry(points, position, sensor), yaws, sensor)


def level_geometry(points: np.ndarray, position, sensor: Sensor) -> tuple:
    """What :func:`sensing_over_headings` computes before the headings (c_1i, the unit vectors, r > 0): a
    search over headings at one position computes it once (``waypoints.arrival_yaw``'s refinement), with the
    same bits as computing it per call (deviation 122)."""
    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    d = P - np.asarray(position, dtype=np.float64).reshape(3)
    r2 = np.einsum("ij,ij->i", d, d)
    r = np.sqrt(r2)
    R2 = sensor.sensing_range ** 2
    small = sensor.mu * r2 < 1.0
    c1 = np.where(small, r2 * (sensor.mu * R2 - 1.0), R2 - r2)  # eq. 3a
    if sensor.c1_normalised:
        c1 = c1 / R2
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(r[:, None] > 0, d / np.where(r > 0, r, 1.0)[:, None], 0.0)
    return c1, np.ascontiguousarray(u[:, 0]), np.ascontiguousarray(u[:, 1]), (c1 > 0) & (r > 0)


def sensing_at_headings(geometry: tuple, yaws, sensor: Sensor) -> np.ndarray:
    """:func:`sensing_over_headings` from its :func:`level_geometry`: shape (len(yaws), n)."""
    c1, ux, uy, ahead = geometry
    psi = np.atleast_1d(np.asarray(yaws, dtype=np.float64))
    spsi, cpsi = pm.sincos(psi)
    c = np.clip(cpsi[:, None] * ux[None, :] + spsi[:, None] * uy[None, :], -1.0, 1.0)
    alpha = sensor.half_angle
    if _CONE_MARGIN <= alpha < math.pi - 2.0 * _CONE_MARGIN:
        # deviation 122: a direction with cos below cos(α + margin) has acos(c) > α by far more than acos's 1 ulp,
        # so it is outside (S = 0) whatever acos gives; the acos and eq. 5 run on the others only
        cand = ahead[None, :] & (c > float(pm.cos(alpha + _CONE_MARGIN)))
    else:
        cand = np.broadcast_to(ahead[None, :], c.shape)
    row, col = np.nonzero(cand)
    c2 = alpha - pm.acos(c[row, col])  # eq. 3b, 4
    inside = c2 > 0
    C1 = np.where(inside, c1[col], 0.0)
    C2 = np.where(inside, c2, 0.0)
    out = np.zeros(c.shape)
    out[row, col] = np.where(inside, C1 * C2 / np.where(inside, C1 + C2, 1.0), 0.0)  # eq. 5
    return out


def sensing_at_own_headings(geometry: tuple, sin_yaw: np.ndarray, cos_yaw: np.ndarray, sensor: Sensor) -> np.ndarray:
    """:func:`sensing_at_headings` with a heading of each point's own (its sine and cosine, (n,) each): (n,).
    Element by element the same operations as :func:`sensing_at_headings` at that point's heading, so the same
    bits (deviation 140: the refinements of several eq. 51 searches, each at its own heading, in one call)."""
    c1, ux, uy, ahead = geometry
    c = np.clip(cos_yaw * ux + sin_yaw * uy, -1.0, 1.0)
    alpha = sensor.half_angle
    if _CONE_MARGIN <= alpha < math.pi - 2.0 * _CONE_MARGIN:  # deviation 122, as in sensing_at_headings
        cand = ahead & (c > float(pm.cos(alpha + _CONE_MARGIN)))
    else:
        cand = ahead
    col = np.flatnonzero(cand)
    c2 = alpha - pm.acos(c[col])  # eq. 3b, 4
    inside = c2 > 0
    C1 = np.where(inside, c1[col], 0.0)
    C2 = np.where(inside, c2, 0.0)
    out = np.zeros(c.shape)
    out[col] = np.where(inside, C1 * C2 / np.where(inside, C1 + C2, 1.0), 0.0)  # eq. 5
    return out


#: the angle beyond the cone past which :func:`sensing_at_headings` skips a direction's acos (deviation 122)
_CONE_MARGIN = 1e-6


def h(w: np.ndarray) -> np.ndarray:
    """h(w) = max{0, w}³ (eq. 8)."""
    return pm.cube(np.maximum(0.0, w))


def h1(w: np.ndarray) -> np.ndarray:
    """h'(w) = 3 max{0, w}²."""
    return 3.0 * np.maximum(0.0, w) ** 2


def h2(w: np.ndarray) -> np.ndarray:
    """h''(w) = 6 max{0, w}."""
    return 6.0 * np.maximum(0.0, w)


def coverage_error(Q: np.ndarray, mask: np.ndarray, c_star: float, voxel_volume: float) -> float:
    """E(t) = ∫_D h(C* − Q) (eq. 8), a volume integral over the domain voxels."""
    return float(h(c_star - Q[mask]).sum() * voxel_volume)


def sensed_count(Q: np.ndarray, mask: np.ndarray) -> int:
    """Domain voxels ever sensed, Q > 0 (the ``sensed_fraction`` numerator)."""
    return int((Q[mask] > 0).sum())


def shell_rho(points: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """Radius-like coordinate of the energy-aware partition: Euclidean, or axis-scaled ∞-norm."""
    P = np.atleast_2d(points)
    if scale is None:
        return np.linalg.norm(P, axis=1)
    return np.max(np.abs(P) * np.asarray(scale)[None, :], axis=1)


def augmentation_weight(points: np.ndarray, i: int, positions: np.ndarray, sensing_range: np.ndarray,
                        body_radius: np.ndarray, shell: tuple[float, float],
                        shell_scale: np.ndarray | None = None) -> np.ndarray:
    """True where agent i's augmented map Q̂_i equals Q, False where it is raised to ≥ C*.

    Raised: inside another agent's avoidance ball of radius R_i + r_i + r_j (eq. 24–25) and
    outside agent i's subdomain inner < ρ ≤ outer (masks M2, M3 of eq. 29, 38).
    """
    P = np.atleast_2d(points)
    keep = np.ones(len(P), dtype=bool)
    for j in range(len(positions)):
        if j == i:
            continue
        rb = sensing_range[i] + body_radius[i] + body_radius[j]
        keep &= np.linalg.norm(P - positions[j], axis=1) > rb
    rho = shell_rho(P, shell_scale)
    keep &= (rho > shell[0]) & (rho <= shell[1])
    return keep


def footprint_integrals(points: np.ndarray, Q: np.ndarray, weight: np.ndarray, pose: Pose, sensor: Sensor,
                        c_star: float, voxel_volume: float, sensed=None) -> dict[str, float]:
    """ê_i (eq. 12) and a_i0..a_i5 (eq. 16–21) as volume integrals over the given domain voxels.

    ``Q`` is the coverage level at ``points``; ``weight`` is False where Q̂_i ≥ C* (augmentation).
    ``e_hat`` uses Q (agent i's share of Ė, eq. 12); ``e_hat_aug`` and the a_ik use Q̂_i (eq. 26, 39).
    ``sensed`` is :func:`sensing_with_gradient` at these points, when the caller has it already.
    """
    S, gp, gyaw, gpitch = sensing_with_gradient(points, pose, sensor) if sensed is None else sensed
    deficit = np.where(weight, c_star - Q, 0.0)
    w1, w2 = h1(deficit), h2(deficit)
    A = (w1[:, None] * gp).sum(axis=0)
    a_yaw, a_pitch = (w1 * gyaw).sum(), (w1 * gpitch).sum()
    R1 = rotation(pose.roll, pose.pitch, pose.yaw)
    body = _dot3(R1.T, A)  # eq. 17–19: projections on the body axes
    (sf, cf), sec = pm.sincos(pose.roll), 1.0 / pm.cos(pose.pitch)
    v = voxel_volume
    return {
        "e_hat": float(-(h1(c_star - Q) * S).sum() * v),
        "e_hat_aug": float(-(w1 * S).sum() * v),
        "a0": float((w2 * S * S).sum() * v),  # eq. 16
        "a1": float(body[0] * v), "a2": float(body[1] * v), "a3": float(body[2] * v),
        "a4": float((a_yaw * sf * sec + a_pitch * cf) * v),  # eq. 20
        "a5": float((a_yaw * cf * sec - a_pitch * sf) * v),  # eq. 21
        "footprint_voxels": int((S > 0).sum()),
    }


def coverage_update(Q: np.ndarray, mask: np.ndarray, centres: np.ndarray, poses: list[Pose],
                    sensors: list[Sensor], dt: float) -> np.ndarray:
    """Q(t + dt) = Q(t) + dt Σ_i S_i (eq. 6–7, explicit Euler), on the domain voxels only."""
    out = Q.copy()
    pts = centres[mask]
    total = np.zeros(len(pts))
    for pose, sensor in zip(poses, sensors):
        total += sensing(pts, pose, sensor)
    out[mask] += dt * total
    return out


def decay_factor(rate, dt: float) -> np.ndarray:
    """e^{−δ dt}: the exact decay of dQ/dt = −δ Q over dt (δ a number or an array of per-voxel rates)."""
    return pm.exp(-np.asarray(rate, dtype=np.float64) * dt)


def coverage_update_decay(Q: np.ndarray, mask: np.ndarray, centres: np.ndarray, poses: list[Pose],
                          sensors: list[Sensor], dt: float, rate) -> np.ndarray:
    """One step of dQ/dt = Σ_i S_i − δ Q (the persistent model): Q(t + dt) = Q(t) e^{−δ dt} + dt Σ_i S_i.

    The decay over the step is exact and the sensing is explicit Euler at the step's poses (as eq. 6–7
    without decay); ``rate`` is δ [1/s], a number or an array on Q's shape. δ = 0 is :func:`coverage_update`.
    """
    f = decay_factor(rate, dt)
    decayed = Q.copy()
    decayed[mask] *= f[mask] if f.ndim else f
    return coverage_update(decayed, mask, centres, poses, sensors, dt)


def steady_state_level(sensing_per_second: float, rate: float, volume: float) -> float:
    """The mean level of a uniform steady state of dQ/dt = S − δ Q: ∫S dV / (δ V) (sensing replaces decay)."""
    return float(sensing_per_second / (rate * volume))


def sensing_integral(sensor: Sensor, points_per_range: int = 40) -> float:
    """∫ S_i dV over the whole footprint (eq. 5) of one agent [m³ per s of sensing, in Q's units]: a midpoint
    sum on a cubic grid of spacing R / ``points_per_range`` around the apex (level pose; S does not
    depend on the pose's orientation, so this is every pose's integral when the footprint fits the domain)."""
    R = float(sensor.sensing_range)
    h = R / int(points_per_range)
    ax = (np.arange(-points_per_range, points_per_range) + 0.5) * h
    total = 0.0
    for x in ax[ax > -h]:  # the sector lies in x > 0 for α < 90°; slabs keep the memory small
        X, Y, Z = np.meshgrid([x], ax, ax, indexing="ij")
        pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
        total += float(sensing(pts, Pose(np.zeros(3), 0.0), sensor).sum())
    return total * (h * h * h)
