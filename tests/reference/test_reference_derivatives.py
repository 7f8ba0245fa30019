"""Analytic derivatives of S_i against finite differences of the reference itself."""
import numpy as np
import pytest

from taichi_cov.model import reference as ref


@pytest.mark.parametrize("normalised", [False, True])
@pytest.mark.parametrize("seed", range(5))
def test_analytic_derivatives_match_finite_differences(seed, normalised):
    rng = np.random.default_rng(seed)
    sensor = ref.Sensor(rng.uniform(1, 3), rng.uniform(np.pi / 4, 1.5), rng.uniform(5, 50), normalised)
    pos = rng.normal(size=3)
    yaw, pitch = rng.uniform(-np.pi, np.pi), rng.uniform(-0.5, 0.5)
    pose = ref.Pose(pos, yaw, pitch)
    pts = pos + rng.normal(size=(4000, 3)) * sensor.sensing_range * 0.6
    S, gp, gyaw, gpitch = ref.sensing_with_gradient(pts, pose, sensor)
    # points well inside the footprint and off the centre line / β switch, where S is smooth
    d = pts - pos
    r = np.linalg.norm(d, axis=1)
    phi = np.arccos(np.clip(d @ ref.heading(yaw, pitch) / r, -1, 1))
    ok = (S > 1e-3) & (phi > 0.05) & (sensor.half_angle - phi > 0.02) & (r < 0.97 * sensor.sensing_range)
    ok &= np.abs(sensor.mu * r ** 2 - 1) > 0.05
    assert ok.sum() > 200
    eps = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        fd = (ref.sensing(pts, ref.Pose(pos + e, yaw, pitch), sensor)
              - ref.sensing(pts, ref.Pose(pos - e, yaw, pitch), sensor)) / (2 * eps)
        assert np.allclose(gp[ok, k], fd[ok], rtol=1e-4, atol=1e-6)
    fd = (ref.sensing(pts, ref.Pose(pos, yaw + eps, pitch), sensor)
          - ref.sensing(pts, ref.Pose(pos, yaw - eps, pitch), sensor)) / (2 * eps)
    assert np.allclose(gyaw[ok], fd[ok], rtol=1e-4, atol=1e-6)
    fd = (ref.sensing(pts, ref.Pose(pos, yaw, pitch + eps), sensor)
          - ref.sensing(pts, ref.Pose(pos, yaw, pitch - eps), sensor)) / (2 * eps)
    assert np.allclose(gpitch[ok], fd[ok], rtol=1e-4, atol=1e-6)


def test_sensing_is_zero_outside_the_sector_and_at_the_apex():
    sensor = ref.Sensor(1.0, np.pi / 3, 50.0)
    pose = ref.Pose(np.zeros(3), 0.0)
    pts = np.array([[0, 0, 0], [-0.5, 0, 0], [0.0, 0.9, 0.0], [1.01, 0, 0], [0.5, 0, 0]], float)
    S = ref.sensing(pts, pose, sensor)
    assert np.all(S[:4] == 0) and S[4] > 0
    assert np.all(ref.sensing(np.random.default_rng(0).normal(size=(1000, 3)), pose, sensor) <= 1.0)


def test_sensing_vanishes_continuously_toward_the_apex():
    """β = min{1, μ r²} makes S → 0 as r → 0 (the continuity argument of §2.1)."""
    sensor = ref.Sensor(1.0, np.pi / 3, 50.0)
    pose = ref.Pose(np.zeros(3), 0.0)
    r = np.array([1e-1, 1e-2, 1e-3, 1e-4])
    S = ref.sensing(np.stack([r, 0 * r, 0 * r], 1), pose, sensor)
    assert np.all(np.diff(S) < 0) and S[-1] < 1e-6


def test_normalised_c1_makes_the_footprint_independent_of_the_length_unit():
    """With C_1 / R² the sensing quality of a scaled scene is unchanged (eq. 3a as printed is not)."""
    pts = np.random.default_rng(1).uniform(-1, 1, (4000, 3))
    pose = ref.Pose(np.zeros(3), 0.3)
    for normalised, same in ((True, True), (False, False)):
        a = ref.sensing(pts, pose, ref.Sensor(1.0, np.pi / 3, 50.0, normalised))
        b = ref.sensing(pts * 100, ref.Pose(np.zeros(3), 0.3), ref.Sensor(100.0, np.pi / 3, 50.0 / 100 ** 2, normalised))
        assert np.allclose(a, b) == same


@pytest.mark.parametrize("normalised", [False, True])
def test_sensing_over_headings_equals_sensing_at_each_heading(normalised):
    """The batched-heading S of eq. 5 (used by eq. 51's search) is the reference S, heading by heading."""
    rng = np.random.default_rng(7)
    pos = rng.uniform(-1, 1, 3)
    pts = pos + rng.uniform(-2.5, 2.5, (3000, 3))
    pts[0] = pos  # r = 0 is outside the footprint
    sensor = ref.Sensor(2.0, 0.9, 50.0, normalised)
    yaws = rng.uniform(-np.pi, np.pi, 9)
    got = ref.sensing_over_headings(pts, pos, yaws, sensor)
    assert got.shape == (9, 3000)
    for k, psi in enumerate(yaws):
        want = ref.sensing(pts, ref.Pose(pos, float(psi)), sensor)
        assert np.count_nonzero(want) > 60
        np.testing.assert_allclose(got[k], want, rtol=1e-12, atol=1e-15)
