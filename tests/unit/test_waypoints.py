"""Global-coverage waypoint choice (eq. 49–51)."""
from __future__ import annotations

import numpy as np
import pytest

from taichi_cov.model.reference import Sensor
from taichi_cov.model.waypoints import actuation_increment, actuation_increments, arrival_yaw, choose_waypoint, waypoint_costs

CENTROIDS = np.array([[1.0, 0, 0], [4.0, 0, 0], [0, -4.0, 0]])


def test_prefers_near_cube_at_equal_weight():
    w = np.array([2.0, 2.0, 2.0])
    assert choose_waypoint(np.zeros(3), CENTROIDS, w, 0.0, 1.0, 1.0) == 0
    assert choose_waypoint(np.array([4.0, 0.5, 0]), CENTROIDS, w, 0.0, 1.0, 1.0) == 1


def test_prefers_less_covered_cube_at_equal_distance():
    W = np.array([[2.0, 0, 0], [-2.0, 0, 0], [0, 2.0, 0]])
    assert choose_waypoint(np.zeros(3), W, np.array([5.0, 1.0, 3.0]), 0.0, 1.0, 1.0) == 1


def test_effort_shifts_choice_toward_near_cubes():
    W = np.array([[1.0, 0, 0], [6.0, 0, 0]])
    C = np.array([10.0, 0.0])  # the far cube is uncovered, the near one mostly covered
    assert choose_waypoint(np.zeros(3), W, C, 0.0, 1.0, 1.0) == 1  # cost 11 vs 6
    assert choose_waypoint(np.zeros(3), W, C, 3.0, 1.0, 1.0) == 0  # Γ = 3: cost 14 vs 24


def test_fully_covered_cube_never_chosen():
    w = np.array([np.inf, 100.0, 100.0])
    for gamma in (0.0, 10.0, 1e6):
        assert choose_waypoint(np.array([1.0, 0, 0]), CENTROIDS, w, gamma, 1.0, 1.0) != 0
    assert np.isinf(waypoint_costs(np.zeros(3), CENTROIDS, w, 0.0, 1.0, 1.0)[0])


def test_all_covered_returns_minus_one():
    assert choose_waypoint(np.zeros(3), CENTROIDS, np.full(3, np.inf), 0.0, 1.0, 1.0) == -1
    assert choose_waypoint(np.zeros(3), np.zeros((0, 3)), np.zeros(0), 0.0, 1.0, 1.0) == -1


def test_allowed_mask():
    w = np.array([1.0, 1.0, 1.0])
    allowed = np.array([False, True, True])
    assert choose_waypoint(np.zeros(3), CENTROIDS, w, 0.0, 1.0, 1.0, allowed=allowed) == 1
    assert choose_waypoint(np.zeros(3), CENTROIDS, np.array([1.0, np.inf, np.inf]), 0.0, 1.0, 1.0,
                           allowed=allowed) == -1


def test_bad_inputs():
    with pytest.raises(ValueError):
        choose_waypoint(np.zeros(3), CENTROIDS, np.ones(2), 0.0, 1.0, 1.0)
    with pytest.raises(ValueError):
        choose_waypoint(np.zeros(3), CENTROIDS, np.array([1.0, np.nan, 1.0]), 0.0, 1.0, 1.0)


def test_gamma_grows_with_effort():
    gamma = np.array([1.0, 2.0, 3.0, 0.5])
    assert actuation_increment(0, 0, 0, 0, gamma, 0.1) == 0.0
    assert actuation_increment(1.0, -1.0, 0.5, -2.0, gamma, 0.1) == pytest.approx(0.1 * (1 + 2 + 1.5 + 1.0))
    rng = np.random.default_rng(1)
    acc, hist = 0.0, []
    for _ in range(100):
        acc += actuation_increment(*rng.normal(size=4), gamma, 0.05)
        hist.append(acc)
    assert np.all(np.diff(hist) >= 0) and hist[-1] > 0
    small = sum(actuation_increment(0.1, 0, 0, 0, gamma, 0.05) for _ in range(10))
    big = sum(actuation_increment(1.0, 0, 0, 0, gamma, 0.05) for _ in range(10))
    assert big == pytest.approx(10 * small)


# --- eq. 51 -------------------------------------------------------------------------------------

#: a near-hemispherical footprint (α ≈ 83°): only one heading fits it inside a half-space, so
#: the eq. 51 argmax is unique (with α = π/4 every |Ψ| ≤ π/4 − … ties on the half-field)
SENSOR = Sensor(sensing_range=1.5, half_angle=1.45, mu=100.0)
C_STAR = 1.0
P_STAR = np.array([0.5, 0.0, 1.0])


def _field():
    """Voxel centres (0.1 m) in a cube around P_STAR, symmetric about it."""
    ax = np.arange(-16, 17) * 0.1
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1) + P_STAR


def _angdiff(a, b):
    return abs((a - b + np.pi) % (2 * np.pi) - np.pi)


def test_arrival_yaw_faces_uncovered_half():
    pts = _field()
    q = np.where(pts[:, 0] < P_STAR[0], C_STAR, 0.0)  # covered behind, uncovered ahead (+x)
    assert _angdiff(arrival_yaw(pts, q, C_STAR, P_STAR, SENSOR), 0.0) < 0.05
    q = np.where(pts[:, 0] > P_STAR[0], C_STAR, 0.0)  # swapped: uncovered toward −x
    assert _angdiff(arrival_yaw(pts, q, C_STAR, P_STAR, SENSOR), np.pi) < 0.05
    q = np.where(pts[:, 1] > P_STAR[1], C_STAR, 0.0)  # uncovered toward −y
    assert _angdiff(arrival_yaw(pts, q, C_STAR, P_STAR, SENSOR), -np.pi / 2) < 0.05


def test_arrival_yaw_fully_covered_keeps_default():
    pts = _field()
    q = np.full(len(pts), 2 * C_STAR)
    assert arrival_yaw(pts, q, C_STAR, P_STAR, SENSOR) == 0.0
    assert arrival_yaw(pts, q, C_STAR, P_STAR, SENSOR, default=1.25) == 1.25


@pytest.mark.parametrize("target", [0.3, 2.0, -2.9])
def test_arrival_yaw_refines_off_grid(target):
    """An uncovered blob 1 m away at heading `target` (between 5° grid nodes), mirror-symmetric about it."""
    ax = np.arange(-5, 6) * 0.04
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    blob = np.stack([X.ravel() + 1.0, Y.ravel(), Z.ravel()], axis=1)
    c, s = np.cos(target), np.sin(target)
    pts = blob @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + P_STAR
    q = np.zeros(len(pts))
    got = arrival_yaw(pts, q, C_STAR, P_STAR, Sensor(1.5, np.pi / 4, 100.0))
    assert _angdiff(got, target) < 2e-3


def test_actuation_increments_are_the_per_agent_increments():
    rng = np.random.default_rng(2)
    cmd = rng.normal(size=(7, 4))
    gamma = (0.1, 0.2, 0.3, 0.4)
    want = [actuation_increment(*c, gamma, 0.2) for c in cmd]
    np.testing.assert_allclose(actuation_increments(cmd, gamma, 0.2), want, rtol=1e-15)
    with pytest.raises(ValueError, match="≥ 0"):
        actuation_increments(cmd, (-1, 0, 0, 0), 0.2)


def test_the_arrival_yaw_sums_in_blocks_of_points_with_the_same_result(monkeypatch):
    """Eq. 51's sums run ARRIVAL_CHUNK points at a time (bounded memory on fine grids); the heading they pick
    is the one of a single sum over all points."""
    import taichi_cov.model.waypoints as W
    from taichi_cov.model.reference import Sensor

    rng = np.random.default_rng(3)
    pts = rng.uniform(-3, 3, (5000, 3)) + [0, 0, 3]
    q = rng.uniform(0, 2, 5000)
    sensor = Sensor(3.0, 0.6, 1.0, False)
    whole = W.arrival_yaw(pts, q, 1.0, [0.3, -0.2, 3.1], sensor)
    monkeypatch.setattr(W, "ARRIVAL_CHUNK", 777)
    assert W.arrival_yaw(pts, q, 1.0, [0.3, -0.2, 3.1], sensor) == pytest.approx(whole, abs=1e-6)


def test_transfer_yaws_of_a_few_agents_are_the_bits_of_the_array_path():
    """Deviation 145: up to _FEW positions take a scalar path; the bits are the array path's (axis points too)."""
    from geometry import portable as pm
    from taichi_cov.model import waypoints as W
    from taichi_cov.model.kinematics import wrap_angle

    rng = np.random.default_rng(57)
    p = rng.normal(0, 5, (400, 3))
    p[::7, :2] = 0.0
    p[3::11, 0] = -0.0
    p[5::13, 1] = 0.0
    at_axis = (p[:, 0] == 0.0) & (p[:, 1] == 0.0)
    want = np.where(at_axis, 0.0, wrap_angle(pm.atan2(-p[:, 1], -p[:, 0])))
    cuts = np.cumsum([0] + [1, 2, 3, 4] * 40)  # 400 positions in pieces of 1 to 4
    got = np.concatenate([W.transfer_yaws(p[a:b]) for a, b in zip(cuts[:-1], cuts[1:])])
    assert got.tobytes() == want.tobytes()
    assert W.transfer_yaws(np.zeros((0, 3))).shape == (0,)
