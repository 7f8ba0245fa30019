"""MPC waypoint tracker (controllers/mpc.py): arrival, bounds, separation, fallback, reuse, pickling."""
from __future__ import annotations

import pickle
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("casadi")

from controllers.lyapunov_barrier import LyapunovBarrierTracker, wrap_angle  # noqa: E402
from controllers.mpc import MPCSettings, MPCTracker, _diagonal_frame  # noqa: E402
from taichi_cov.control import TrackerView  # noqa: E402
from taichi_cov.model.reference import rotation  # noqa: E402

SOLVERS = ("osqp", "ipopt")
DT = 0.1  # closed-loop Euler step [s]


def make_view(p, yaw, target, target_yaw=None, others=(), r_others=0.5, u_max=1.0, rate=1.0, roll=0.0, pitch=0.0):
    others = np.asarray(others, dtype=float).reshape(-1, 3)
    return TrackerView(position=np.asarray(p, float), yaw=float(yaw), target=np.asarray(target, float),
                       target_yaw=target_yaw, others=others, r_self=0.5,
                       r_others=np.broadcast_to(np.asarray(r_others, float), (len(others),)).copy(),
                       sensing_range=10.0, u_max=u_max, yaw_rate_max=rate, yaw_gain=1.0, r_z_fraction=0.5,
                       slow_radius=0.5, roll=roll, pitch=pitch)


def fly(tracker, p, yaw, target, target_yaw=None, others=(), steps=150, u_max=1.0, rate=1.0, others_vel=None):
    """Closed loop with explicit Euler; returns final p, yaw, commands (steps, 4), min neighbour distance."""
    p = np.asarray(p, float)
    others = np.asarray(others, float).reshape(-1, 3)
    cmds, dmin = [], np.inf
    for _ in range(steps):
        c = tracker.command(make_view(p, yaw, target, target_yaw, others, u_max=u_max, rate=rate))
        assert c.shape == (4,) and np.all(np.isfinite(c))
        cmds.append(c)
        p = p + DT * rotation(0.0, 0.0, yaw) @ c[:3]
        yaw = yaw + DT * c[3]
        if others_vel is not None:
            others = others + DT * np.asarray(others_vel, float)
        if len(others):
            dmin = min(dmin, float(np.min(np.linalg.norm(others - p, axis=1))))
    return p, yaw, np.array(cmds), dmin


def settings(solver, **kw):
    return {"solver": solver, "horizon": 6, "max_neighbours": 2, "call_dt": DT, **kw}


@pytest.mark.parametrize("solver", SOLVERS)
def test_reaches_waypoint_position_and_wrapped_yaw(solver):
    tr = MPCTracker(mpc=settings(solver))
    # yaw 3.0 → −3.0: the short way is +0.28 rad through ±π, not −6.0 rad
    p, yaw, cmds, _ = fly(tr, [0.0, 0.0, 5.0], 3.0, [3.0, 1.5, 6.0], target_yaw=-3.0, steps=80)
    assert np.linalg.norm(p - [3.0, 1.5, 6.0]) < 0.2
    assert abs(wrap_angle(yaw - (-3.0))) < 0.3
    assert np.all(cmds[:5, 3] > 0)  # turned through π
    assert tr.fallbacks == 0


@pytest.mark.parametrize("solver", SOLVERS)
def test_respects_speed_and_yaw_rate_bounds(solver):
    u_max, rate = 0.7, 0.4
    tr = MPCTracker(mpc=settings(solver))
    _, _, cmds, _ = fly(tr, [0.0, 0.0, 5.0], 0.0, [4.0, -3.0, 2.0], target_yaw=2.0, steps=60, u_max=u_max, rate=rate)
    assert np.max(np.linalg.norm(cmds[:, :3], axis=1)) <= u_max + 1e-6
    assert np.max(np.abs(cmds[:, 3])) <= rate + 1e-12
    assert np.max(np.linalg.norm(cmds[:, :3], axis=1)) > 0.9 * u_max  # the bound is used, not over-conservative


def test_qp_flies_at_full_speed_along_an_axis():
    """The rotated inscribed cube puts a corner on the waypoint direction: full U_max, not U_max/√3."""
    tr = MPCTracker(mpc=settings("osqp"))
    c = tr.command(make_view([0, 0, 5], 0.0, [10, 0, 5]))
    assert np.linalg.norm(c[:3]) == pytest.approx(1.0, abs=1e-3)
    for d in (np.array([1.0, 0, 0]), np.array([0, 0, -1.0]), np.array([-1.0, -1, 1]) / np.sqrt(3)):
        R = _diagonal_frame(d)
        assert R @ R.T == pytest.approx(np.eye(3), abs=1e-12)
        assert R @ d == pytest.approx(np.ones(3) / np.sqrt(3), abs=1e-12)


@pytest.mark.parametrize("solver", SOLVERS)
def test_keeps_separation_from_static_neighbour_on_path(solver):
    tr = MPCTracker(mpc=settings(solver))
    obstacle = [[3.0, 0.0, 5.0]]
    p, _, _, dmin = fly(tr, [0.0, 0.0, 5.0], 0.0, [6.0, 0.0, 5.0], others=obstacle, steps=150)
    assert dmin >= 0.5 + 0.5
    assert tr.fallbacks == 0
    assert np.linalg.norm(p - [6.0, 0.0, 5.0]) < 0.2  # went round it (keep right), no deadlock


@pytest.mark.parametrize("solver", SOLVERS)
def test_head_on_crossing_no_collision(solver):
    a, b = MPCTracker(mpc=settings(solver)), MPCTracker(mpc=settings(solver))
    pa, pb = np.array([-4.0, 0.0, 5.0]), np.array([4.0, 0.0, 5.0])
    dmin = np.inf
    for _ in range(140):
        ca_ = a.command(make_view(pa, 0.0, [4.0, 0.0, 5.0], others=[pb]))
        cb_ = b.command(make_view(pb, 0.0, [-4.0, 0.0, 5.0], others=[pa]))
        pa, pb = pa + DT * ca_[:3], pb + DT * cb_[:3]
        dmin = min(dmin, float(np.linalg.norm(pa - pb)))
    assert dmin >= 1.0
    assert np.linalg.norm(pa - [4.0, 0.0, 5.0]) < 0.2 and np.linalg.norm(pb - [-4.0, 0.0, 5.0]) < 0.2


def test_body_frame_command_and_no_yaw_steering():
    tr = MPCTracker(mpc=settings("osqp"))
    c = tr.command(make_view([0, 0, 5], np.pi / 2, [5, 0, 5], target_yaw=None, roll=0.1, pitch=-0.2))
    world = rotation(0.1, -0.2, np.pi / 2) @ c[:3]
    assert world / np.linalg.norm(world) == pytest.approx([1, 0, 0], abs=1e-3)
    assert c[3] == 0.0


def _barrier(view):
    return LyapunovBarrierTracker().command(view)


def test_solver_exception_falls_back_to_barrier(monkeypatch):
    tr = MPCTracker(mpc=settings("osqp"))
    view = make_view([0, 0, 5], 0.0, [3, 1, 5], target_yaw=1.0, others=[[1.5, 0.5, 5.0]])
    tr.command(view)

    def boom(_view):
        raise RuntimeError("injected")

    monkeypatch.setattr(tr, "_solve", boom)
    c = tr.command(view)
    assert c == pytest.approx(_barrier(view))
    assert tr.fallbacks == 1 and "injected" in tr.last_error


def test_failing_solves_fall_back():
    tr = MPCTracker(mpc=settings("osqp", solver_options={"osqp": {"max_iter": 1}}))
    view = make_view([0, 0, 5], 0.0, [3, 1, 5], target_yaw=1.0, others=[[1.5, 0.5, 5.0]])
    for k in range(3):
        assert tr.command(view) == pytest.approx(_barrier(view))
        assert tr.fallbacks == k + 1


def test_a_tracker_that_cannot_be_built_is_refused_before_the_run():
    from taichi_cov.control import registry as plugins
    from taichi_cov.errors import ScenarioError, SettingsError

    with pytest.raises(SettingsError, match="solver_options.no_such_option: not an allowed osqp option"):
        MPCTracker(mpc=settings("osqp", solver_options={"no_such_option": 1}))
    with pytest.raises(ScenarioError, match=r"settings\.mpc .*rejected by plug-in 'mpc'.*no_such_option"):
        plugins.build("mpc", "tracker", None, {"mpc": {"solver_options": {"no_such_option": 1}}}, "s.toml")


def test_ipopt_iteration_limit_falls_back():
    tr = MPCTracker(mpc=settings("ipopt", solver_options={"ipopt": {"max_iter": 0}}))
    view = make_view([0, 0, 5], 0.0, [3, 1, 5], target_yaw=1.0, others=[[1.5, 0.5, 5.0]])
    assert tr.command(view) == pytest.approx(_barrier(view))
    assert tr.fallbacks == 1


def test_non_finite_solution_falls_back():
    tr = MPCTracker(mpc=settings("osqp"))
    view = make_view([0, 0, 5], 0.0, [3, 1, 5])
    tr.command(view)
    real = tr._solver

    class NaNSolver:
        def __call__(self, **kw):
            out = real(**kw)
            return {**out, "x": out["x"] * np.nan}

        def stats(self):
            return {"success": True, "return_status": "solved"}

    tr._solver = NaNSolver()
    c = tr.command(view)
    assert np.all(np.isfinite(c)) and c == pytest.approx(_barrier(view))
    assert tr.fallbacks == 1


def test_infeasible_separation_falls_back():
    """Already inside r_i + r_j + margin with a margin no step can recover: infeasible → barrier."""
    tr = MPCTracker(mpc=settings("osqp", margin=2.0))
    view = make_view([0, 0, 5], 0.0, [3, 0, 5], others=[[1.05, 0.0, 5.0]])
    c = tr.command(view)
    assert c == pytest.approx(_barrier(view)) and tr.fallbacks == 1


@pytest.mark.parametrize("solver", SOLVERS)
def test_problem_built_once_and_reused(solver, monkeypatch):
    import casadi

    calls = []
    for name in ("qpsol", "nlpsol"):
        real = getattr(casadi, name)
        monkeypatch.setattr(casadi, name, lambda *a, _r=real, **k: calls.append(a[0]) or _r(*a, **k))
    tr = MPCTracker(mpc=settings(solver))
    assert tr.builds == 1 and len(calls) == 1  # built by the constructor
    fly(tr, [0, 0, 5], 0.0, [2, 2, 5], others=[[1.0, 2.5, 5.0], [3.0, 0.0, 5.0], [9.0, 9.0, 9.0]], steps=30)
    assert tr.builds == 1 and len(calls) == 1
    assert len(tr.solve_times) == 30 and all(t > 0 for t in tr.solve_times)


def test_more_neighbours_than_slots_uses_nearest():
    tr = MPCTracker(mpc=settings("osqp", max_neighbours=1))
    far = [[-50.0, 0, 5], [3.0, 0, 5], [40.0, 30, 5]]
    _, _, _, _ = fly(tr, [0, 0, 5], 0.0, [6, 0, 5], others=far, steps=30)
    assert tr.fallbacks == 0


def test_pickle_round_trip_rebuilds_where_used():
    tr = MPCTracker(mpc=settings("osqp", horizon=5))
    view = make_view([0, 0, 5], 0.0, [3, 1, 5], target_yaw=0.5, others=[[1.5, 2.0, 5.0]])
    c1 = tr.command(view)
    clone = pickle.loads(pickle.dumps(tr))
    assert clone._solver is None and clone.settings == tr.settings
    c2 = clone.command(view)
    assert clone.builds == 2 and tr.builds == 1
    assert np.all(np.isfinite(c2)) and np.linalg.norm(c2[:3]) == pytest.approx(np.linalg.norm(c1[:3]), rel=0.1)
    fresh = pickle.loads(pickle.dumps(MPCTracker()))  # before the first command too
    assert fresh.command(view).shape == (4,)


def test_settings_from_spec_argument_and_validation():
    spec = SimpleNamespace(mpc={"horizon": 4, "solver": "ipopt"})
    assert MPCTracker(spec).settings == MPCSettings(horizon=4, solver="ipopt")
    assert MPCTracker(spec, mpc=MPCSettings(horizon=3)).settings.horizon == 3
    assert MPCTracker().settings == MPCSettings()
    assert MPCSettings().solver == "osqp" and MPCSettings().horizon == 10 and MPCSettings().dt == 0.2
    s = MPCSettings(solver_options={"osqp": {"eps_abs": 1e-4}})
    assert s.options() == {"osqp": {"eps_abs": 1e-4}} and hash(s) == hash(MPCSettings.from_mapping(s.to_dict()))
    with pytest.raises(ValueError, match="unknown key.*horizn"):
        MPCSettings.from_mapping({"horizn": 5})
    with pytest.raises(ValueError, match="solver"):
        MPCSettings(solver="cplex")
    with pytest.raises(ValueError, match="horizon"):
        MPCSettings(horizon=0)
    with pytest.raises(Exception):
        MPCSettings().horizon = 3  # frozen


def test_neighbour_velocity_from_finite_differences():
    tr = MPCTracker(mpc=settings("osqp", call_dt=0.1))
    tr.command(make_view([0, 0, 5], 0.0, [5, 0, 5], others=[[3.0, 3.0, 5.0], [-3.0, 0.0, 5.0]]))
    est = tr._neighbour_velocities(np.array([[-3.0, 0.05, 5.0], [3.1, 3.0, 5.0]]), None)  # order swapped
    assert est == pytest.approx(np.array([[0.0, 0.5, 0.0], [1.0, 0.0, 0.0]]))
    assert tr._neighbour_velocities(np.array([[30.0, 0.0, 5.0]]), None) == pytest.approx(np.zeros((1, 3)))  # no match
    # a view that carries its time is used instead of call_dt
    base = make_view([0, 0, 5], 0.0, [5, 0, 5], others=[[3.0, 3.0, 5.0]])
    tr2 = MPCTracker(mpc=settings("osqp", call_dt=0.1))
    tr2.command(SimpleNamespace(**{**base.__dict__, "time": 1.0}))
    assert tr2._neighbour_velocities(np.array([[3.0, 3.5, 5.0]]), 1.5) == pytest.approx(np.array([[0.0, 1.0, 0.0]]))
    off = MPCTracker(mpc=settings("osqp", predict_neighbours=False))
    off.command(base)
    assert off._neighbour_velocities(np.array([[3.1, 3.0, 5.0]]), None) == pytest.approx(np.zeros((1, 3)))
