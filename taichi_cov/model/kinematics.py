"""3-D rigid-body kinematics (eq. 1–2) with body-frame inputs u, v, w, s and q = r = 0."""
from __future__ import annotations

import numpy as np

from .reference import rotation
from geometry import portable as pm


def rotation_batch(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R_1 of eq. 1 for N agents, shape (N, 3, 3): body vectors to the global frame (``reference.rotation``)."""
    return rotation(np.asarray(roll), np.asarray(pitch), np.asarray(yaw))


def saturate(cmd: np.ndarray, u_max: np.ndarray, yaw_rate_max: np.ndarray) -> np.ndarray:
    """Scale (u, v, w) to |·| ≤ U_max and clip s to ±yaw-rate limit; NaN commands become zero."""
    cmd = np.where(np.isfinite(cmd), cmd, 0.0)
    lin = cmd[:, :3]
    speed = np.linalg.norm(lin, axis=1)
    scale = np.where(speed > u_max, u_max / np.maximum(speed, 1e-300), 1.0)
    out = np.empty_like(cmd)
    out[:, :3] = lin * scale[:, None]
    out[:, 3] = np.clip(cmd[:, 3], -yaw_rate_max, yaw_rate_max)
    return out


def level_flight(roll: np.ndarray, pitch: np.ndarray) -> bool:
    """True when every agent flies level (Φ = Θ = 0: eq. 2 with q = r = 0 keeps them so)."""
    return not (roll.any() or pitch.any())


def to_world(v: np.ndarray, roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R_1 v for N body-frame vectors (N, 3) (eq. 1). Level flight skips the zero terms of R_1: the same
    numbers (up to the sign of an exact zero)."""
    if level_flight(roll, pitch):
        sy, cy = pm.sincos(yaw)
        out = np.empty((len(yaw), 3))
        out[:, 0] = cy * v[:, 0] - sy * v[:, 1]
        out[:, 1] = sy * v[:, 0] + cy * v[:, 1]
        out[:, 2] = v[:, 2]
        return out
    return np.einsum("nij,nj->ni", rotation_batch(roll, pitch, yaw), v)


def to_body(v: np.ndarray, roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R_1ᵀ v for N world-frame vectors (N, 3); level flight as in :func:`to_world`."""
    if level_flight(roll, pitch):
        sy, cy = pm.sincos(yaw)
        out = np.empty((len(yaw), 3))
        out[:, 0] = cy * v[:, 0] + sy * v[:, 1]
        out[:, 1] = cy * v[:, 1] - sy * v[:, 0]
        out[:, 2] = v[:, 2]
        return out
    return np.einsum("nji,nj->ni", rotation_batch(roll, pitch, yaw), v)


def world_velocity(cmd: np.ndarray, roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """ṗ = R_1 [u v w]ᵀ (eq. 1)."""
    return to_world(cmd[:, :3], roll, pitch, yaw)


def euler_rates(s: np.ndarray, roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """(Φ̇, Θ̇, Ψ̇) = R_2 [0 0 s]ᵀ (eq. 2 with q = r = 0), shape (N, 3)."""
    (sf, cf), cp = pm.sincos(roll), pm.cos(pitch)
    return np.stack([cf * pm.tan(pitch) * s, -sf * s, cf / cp * s], -1)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap to (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a), 2 * np.pi)


def body_integrals(out: np.ndarray, roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray, vol: float) -> np.ndarray:
    """a_i0..a_i5 (eq. 16–21) as volume integrals from the kernel's raw sums (FOOTPRINT_DTYPE records) of agents
    whose attitudes are given; R_1ᵀ in its level-flight form when all of them fly level. Shape (N, 6)."""
    cp = pm.cos(pitch)
    sf, cf = pm.sincos(roll)
    a = np.zeros((len(out), 6))
    a[:, 0] = out["a0"]
    a[:, 1:4] = to_body(out["a_position"], roll, pitch, yaw)  # R_1ᵀ A
    a[:, 4] = out["a_yaw"] * sf / cp + out["a_pitch"] * cf  # eq. 20
    a[:, 5] = out["a_yaw"] * cf / cp - out["a_pitch"] * sf  # eq. 21
    return a * vol
