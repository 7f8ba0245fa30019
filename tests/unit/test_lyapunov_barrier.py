"""The Lyapunov-barrier waypoint tracker (eq. 52–57)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.lyapunov_barrier import (
    LyapunovBarrierTracker,
    TrackerInput,
    lyapunov,
    lyapunov_gradient,
    sigma,
    sigma_derivative,
    tracker_velocity,
    transfer_yaw,
    wrap_angle,
    yaw_command,
)
from taichi_cov.model.reference import rotation

R_SUM, R_Z, R_I = 0.5, 1.2, 2.0


def _fd(f, x, h):
    return (f(x + h) - f(x - h)) / (2.0 * h)


# --- σ_ij -------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["cubic", "quintic"])
def test_sigma_ends(kind):
    assert sigma(R_SUM, R_SUM, R_Z, R_I, kind) == 1.0
    assert sigma(R_Z, R_SUM, R_Z, R_I, kind) == 1.0
    assert sigma(R_I, R_SUM, R_Z, R_I, kind) == 0.0
    assert sigma(5.0, R_SUM, R_Z, R_I, kind) == 0.0
    d = np.linspace(R_Z, R_I, 201)
    s = sigma(d, R_SUM, R_Z, R_I, kind)
    assert np.all(np.diff(s) <= 1e-15) and np.all((s >= 0) & (s <= 1))


@pytest.mark.parametrize("kind", ["cubic", "quintic"])
def test_sigma_is_c1(kind):
    eps = 1e-7
    for knot in (R_Z, R_I):
        lo, hi = sigma(knot - eps, R_SUM, R_Z, R_I, kind), sigma(knot + eps, R_SUM, R_Z, R_I, kind)
        assert abs(hi - lo) < 1e-6
        dlo, dhi = sigma_derivative(knot - eps, R_SUM, R_Z, R_I, kind), sigma_derivative(knot + eps, R_SUM, R_Z, R_I, kind)
        assert abs(dlo) < 1e-5 and abs(dhi) < 1e-5
    d = np.linspace(R_Z + 1e-3, R_I - 1e-3, 50)
    np.testing.assert_allclose(sigma_derivative(d, R_SUM, R_Z, R_I, kind),
                               _fd(lambda x: sigma(x, R_SUM, R_Z, R_I, kind), d, 1e-6), atol=1e-6)


def test_paper_cubic_is_hermite_and_only_c1():
    """The paper's coefficients give the cubic Hermite step: σ'' jumps by −6/(R_i − R_z)² at R_z."""
    d = np.linspace(R_Z, R_I, 11)
    t = (d - R_Z) / (R_I - R_Z)
    np.testing.assert_allclose(sigma(d, R_SUM, R_Z, R_I), 1 - (3 * t ** 2 - 2 * t ** 3), atol=1e-12)
    h = 1e-4
    second = lambda x: (sigma_derivative(x + h, R_SUM, R_Z, R_I) - sigma_derivative(x, R_SUM, R_Z, R_I)) / h
    jump = -6.0 / (R_I - R_Z) ** 2
    assert abs(second(R_Z) - jump) < 1e-2 * abs(jump)  # just inside (R_z, R_i)
    assert second(R_Z - 2 * h) == 0.0  # on the plateau
    # the quintic option is C²: σ'' → 0 at both knots
    second_q = lambda x: (sigma_derivative(x + h, R_SUM, R_Z, R_I, "quintic")
                          - sigma_derivative(x, R_SUM, R_Z, R_I, "quintic")) / h
    assert abs(second_q(R_Z)) < 1e-2 * abs(jump)
    assert abs(second_q(R_I - h)) < 1e-2 * abs(jump)


def test_sigma_rejects_bad_radii():
    with pytest.raises(ValueError):
        sigma(1.0, 0.5, 2.0, 1.5)
    with pytest.raises(ValueError):
        sigma(1.0, 1.0, 1.0, 2.0)


# --- V_i and its gradient ---------------------------------------------------------------------

def _random_config(rng, m):
    """p_i, p_*, M neighbours all at least 0.05 m clear of contact with p_i and p_*."""
    r_i = rng.uniform(0.1, 0.3)
    r_o = rng.uniform(0.1, 0.3, m)
    p_i = rng.uniform(-2, 2, 3)
    p_t = rng.uniform(-2, 2, 3)
    others = []
    while len(others) < m:
        q = p_i + rng.uniform(-2.5, 2.5, 3)
        k = len(others)
        if (np.linalg.norm(q - p_i) > r_i + r_o[k] + 0.05) and (np.linalg.norm(q - p_t) > r_i + r_o[k] + 0.05):
            others.append(q)
    return p_i, p_t, np.array(others).reshape(m, 3), r_i, r_o


@pytest.mark.parametrize("kind", ["cubic", "quintic"])
def test_gradient_matches_finite_differences(kind):
    rng = np.random.default_rng(7)
    R_i = 2.0
    for trial in range(60):
        m = trial % 5
        p_i, p_t, others, r_i, r_o = _random_config(rng, m)
        R_z = (r_i + r_o) + 0.5 * (R_i - (r_i + r_o))
        g = lyapunov_gradient(p_i, p_t, others, r_i, r_o, R_i, R_z, kind=kind)
        h = 1e-6
        fd = np.array([(lyapunov(p_i + h * e, p_t, others, r_i, r_o, R_i, R_z, kind=kind)
                        - lyapunov(p_i - h * e, p_t, others, r_i, r_o, R_i, R_z, kind=kind)) / (2 * h)
                       for e in np.eye(3)])
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


def test_lyapunov_range_and_zero_at_target():
    rng = np.random.default_rng(3)
    for _ in range(200):
        p_i, p_t, others, r_i, r_o = _random_config(rng, 3)
        R_z = (r_i + r_o) + 0.4 * (2.0 - (r_i + r_o))
        V = lyapunov(p_i, p_t, others, r_i, r_o, 2.0, R_z)
        assert 0.0 <= V < 1.0
        assert lyapunov(p_t, p_t, others, r_i, r_o, 2.0, R_z) == 0.0
        np.testing.assert_array_equal(lyapunov_gradient(p_t, p_t, others, r_i, r_o, 2.0, R_z), np.zeros(3))


def test_no_neighbours_is_nominal():
    p, t = np.array([1.0, 2.0, 3.0]), np.zeros(3)
    nu = 14.0
    assert lyapunov(p, t, np.zeros((0, 3)), 0.2, np.zeros(0), 2.0, 1.0) == pytest.approx(nu / (1 + nu))
    np.testing.assert_allclose(lyapunov_gradient(p, t, np.zeros((0, 3)), 0.2, np.zeros(0), 2.0, 1.0),
                               2 * p / (1 + nu) ** 2)


# --- tracker velocity -------------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=9, max_size=9),
       st.floats(0.0, 1.0), st.floats(0.1, 3.0))
def test_tracker_speed_bounded_and_finite(xs, slow, u_max):
    p_i, p_t, p_j = np.array(xs[:3]), np.array(xs[3:6]), np.array(xs[6:9])
    v = tracker_velocity(p_i, p_t, p_j[None], 0.2, np.array([0.2]), 2.0, 1.0, u_max, slow_radius=slow)
    assert np.all(np.isfinite(v))
    assert np.linalg.norm(v) <= u_max * (1 + 1e-12)


def test_tracker_at_contact_and_at_target():
    r = 0.25
    p_j = np.zeros(3)
    p_i = np.array([2 * r + 1e-12, 0.0, 0.0])
    target = np.array([-3.0, 0.0, 0.2])
    for p in (p_i, np.array([2 * r, 0, 0]), np.array([0.3, 0, 0]), p_j):  # at, and inside, contact
        v = tracker_velocity(p, target, p_j[None], r, np.array([r]), 2.0, 1.0, 1.0, slow_radius=0.05)
        assert np.all(np.isfinite(v)) and np.linalg.norm(v) <= 1.0 + 1e-12
    v = tracker_velocity(p_i, target, p_j[None], r, np.array([r]), 2.0, 1.0, 1.0, slow_radius=0.05)
    assert v[0] > 0.9  # pushed straight out of contact
    np.testing.assert_array_equal(
        tracker_velocity(target, target, p_j[None], r, np.array([r]), 2.0, 1.0, 1.0, slow_radius=0.05), np.zeros(3))
    # target occupied by the neighbour: still finite
    v = tracker_velocity(np.array([1.0, 0, 0]), p_j, p_j[None], r, np.array([r]), 2.0, 1.0, 1.0, slow_radius=0.05)
    assert np.all(np.isfinite(v))


def test_arrival_softening():
    t = np.zeros(3)
    far = tracker_velocity(np.array([1.0, 0, 0]), t, np.zeros((0, 3)), 0.2, np.zeros(0), 2.0, 1.0, 2.0,
                           slow_radius=0.1)
    near = tracker_velocity(np.array([0.05, 0, 0]), t, np.zeros((0, 3)), 0.2, np.zeros(0), 2.0, 1.0, 2.0,
                            slow_radius=0.1)
    pure = tracker_velocity(np.array([0.05, 0, 0]), t, np.zeros((0, 3)), 0.2, np.zeros(0), 2.0, 1.0, 2.0,
                            slow_radius=0.0)
    np.testing.assert_allclose(far, [-2.0, 0, 0])
    np.testing.assert_allclose(near, [-1.0, 0, 0])
    np.testing.assert_allclose(pure, [-2.0, 0, 0])  # eq. 55 unchanged


def _swap(offset: float, dt: float = 0.05, steps: int = 800, r: float = 0.25, R_i: float = 2.0):
    """Two agents swap ends of a 6 m segment head-on (lateral offset ±offset), plain Euler."""
    p = np.array([[-3.0, offset, 0.0], [3.0, -offset, 0.0]])
    goal = np.array([[3.0, offset, 0.0], [-3.0, -offset, 0.0]])
    tracker = LyapunovBarrierTracker()
    d_min = np.inf
    for _ in range(steps):
        vel = []
        for i in range(2):
            j = 1 - i
            state = TrackerInput(position=p[i], yaw=0.3 * i, target=goal[i], target_yaw=None, others=p[j:j + 1],
                                 r_self=r, r_others=np.array([r]), sensing_range=R_i, u_max=1.0,
                                 yaw_rate_max=1.0, yaw_gain=1.0, r_z_fraction=0.5, slow_radius=1.0 * dt)
            cmd = tracker.command(state)
            assert cmd[3] == 0.0 and np.all(np.isfinite(cmd))
            vel.append(rotation(0.0, 0.0, 0.3 * i) @ cmd[:3])  # back to the world frame
        p = p + dt * np.array(vel)
        d_min = min(d_min, float(np.linalg.norm(p[0] - p[1])))
    return d_min, np.linalg.norm(p - goal, axis=1)


def test_closed_loop_swap_avoids_collision_and_arrives():
    # exactly head-on is a symmetric critical point of V_i (both stall on the x axis); the
    # paper calls such alignments improbable, so the agents are offset ±5 cm laterally
    d_min, miss = _swap(0.05)
    assert d_min > 0.5
    assert np.all(miss < 0.2)


def test_closed_loop_exact_head_on_never_collides():
    # on the exact x axis the pair sits on a critical point of V_i: in exact arithmetic both stall
    # (~1.1 m apart); rounding from the body-frame rotation may or may not break the tie, so only
    # safety is asserted here
    d_min, _ = _swap(0.0, steps=300)
    assert d_min > 0.5


# --- yaw ----------------------------------------------------------------------------------------

def test_transfer_yaw_points_at_origin():
    rng = np.random.default_rng(0)
    for p in rng.uniform(-5, 5, (50, 3)):
        psi = transfer_yaw(p)
        heading = np.array([np.cos(psi), np.sin(psi)])
        np.testing.assert_allclose(heading, -p[:2] / np.linalg.norm(p[:2]), atol=1e-12)
    assert transfer_yaw(np.zeros(3)) == 0.0
    assert transfer_yaw(np.array([0.0, 0.0, 4.0])) == 0.0
    assert transfer_yaw(np.array([1.0, 0.0, 0.0])) == pytest.approx(np.pi)


def test_yaw_command_wraps_and_saturates():
    # from +170° to −170° the short way is +20°
    assert yaw_command(np.deg2rad(170), np.deg2rad(-170), 1.0, 10.0) == pytest.approx(np.deg2rad(20))
    assert yaw_command(np.deg2rad(-170), np.deg2rad(170), 1.0, 10.0) == pytest.approx(np.deg2rad(-20))
    assert yaw_command(0.0, 3.0, 2.0, 0.5) == 0.5
    assert yaw_command(0.0, -3.0, 2.0, 0.5) == -0.5
    assert yaw_command(1.0, 1.0 + 4 * np.pi, 1.0, 1.0) == pytest.approx(0.0, abs=1e-12)
    assert wrap_angle(-np.pi) == np.pi and wrap_angle(3 * np.pi) == pytest.approx(np.pi)


def test_tracker_command_frames_and_yaw():
    yaw = 0.7
    state = TrackerInput(position=np.array([1.0, 0, 0]), yaw=yaw, target=np.zeros(3), target_yaw=yaw + 0.1,
                         others=np.zeros((0, 3)), r_self=0.2, r_others=np.zeros(0), sensing_range=2.0, u_max=1.5,
                         yaw_rate_max=1.0, yaw_gain=2.0, r_z_fraction=0.5, slow_radius=0.0)
    cmd = LyapunovBarrierTracker().command(state)
    np.testing.assert_allclose(rotation(0, 0, yaw) @ cmd[:3], [-1.5, 0, 0], atol=1e-12)
    assert cmd[3] == pytest.approx(0.2)


@pytest.mark.parametrize("kind", ["cubic", "quintic"])
def test_batched_commands_equal_one_call_per_agent(kind):
    """command_batch (used by the supervisor for every tracking agent at once) is command, agent by agent."""
    from taichi_cov.control import TrackerView

    rng = np.random.default_rng(5)
    tr = LyapunovBarrierTracker(kind=kind)
    views = []
    for m in range(12):
        k = int(rng.integers(0, 4))
        p = rng.uniform(-3, 3, 3)
        others = p + rng.uniform(-2.0, 2.0, (k, 3))
        others[np.linalg.norm(others - p, axis=1) < 0.8] += 1.0  # keep pairs apart (r_i + r_j = 0.6)
        views.append(TrackerView(
            position=p, yaw=float(rng.uniform(-3, 3)), target=rng.uniform(-3, 3, 3),
            target_yaw=None if m % 3 == 0 else float(rng.uniform(-3, 3)), others=others, r_self=0.3,
            r_others=np.full(k, 0.3), sensing_range=2.5, u_max=1.0, yaw_rate_max=1.0, yaw_gain=1.5,
            r_z_fraction=0.5, slow_radius=0.4 if m % 2 else 0.0, pitch=float(rng.uniform(-0.2, 0.2)),
            roll=float(rng.uniform(-0.2, 0.2))))
    views.append(replace(views[1], target=views[1].position.copy()))  # at the target: zero velocity
    got = tr.command_batch(views)
    want = np.array([tr.command(v) for v in views])
    assert np.any(np.abs(want[:, :3]) > 0.1) and np.any(want[:, 3] != 0)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    assert tr.command_batch([]).shape == (0, 4)
    with pytest.raises(ValueError, match="r_z_fraction"):
        tr.command_batch([replace(views[0], r_z_fraction=1.0)])
