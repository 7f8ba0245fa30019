"""The paper's control laws against their equations, and MPC beside the paper's tracker."""
import numpy as np
import pytest

from controllers.gradient import GradientLaw
from controllers.lyapunov_barrier import LyapunovBarrierTracker, lyapunov, tracker_velocity
from taichi_cov import load_scenario
from taichi_cov.model import reference as ref
from taichi_cov.control import LocalView
from taichi_cov.step.simulation import Simulation


def test_gradient_law_command_is_gain_times_reference_integrals(arch):
    """u, v, w, s = k · (a_i1, a_i2, a_i3, a_i5) with a_ik from the NumPy reference (eq. 23/26)."""
    from dataclasses import replace

    base = load_scenario("experiment")
    starts = ((0.5, 0, 1), (-0.4, 0.5, 1.2), (-0.3, -0.6, 0.8))
    agents = tuple(replace(a, position=p, yaw=y) for a, p, y in zip(base.agents, starts, (0.0, 2.0, -2.0)))
    sc = base.with_overrides(protocol="local", dtype="f64", agents=agents)
    sim = Simulation(sc, arch=arch)
    sim.step(40)  # some coverage so the integrals are not trivial
    Q, pos, yaw = sim.coverage, sim.pos.copy(), sim.yaw.copy()
    sim.step(1)  # the kernel's integrals are taken at the state saved above
    sim.yaw = yaw  # body axes of that state (the step has turned the agents since)
    a_kernel = sim.local_integrals(sim.integrals)
    pts = sim.grid.centres()[sim.grid.mask]
    R = np.array([a.sensing_range for a in sc.agents])
    body = np.array([a.body_radius for a in sc.agents])
    for i, spec in enumerate(sc.agents):
        w = ref.augmentation_weight(pts, i, pos, R, body, (-1.0, 1e30))
        r = ref.footprint_integrals(pts, Q[sim.grid.mask], w, ref.Pose(pos[i], yaw[i]),
                                    ref.Sensor(spec.sensing_range, spec.half_angle, spec.mu), sc.c_star, sim.vol)
        a_ref = np.array([r["a0"], r["a1"], r["a2"], r["a3"], r["a4"], r["a5"]])
        view = LocalView(i, 0.0, pos[i], float(yaw[i]), a_kernel[i], 0.0, 0.0, pos, sim.voltage, spec)
        cmd = GradientLaw(spec).command(view)
        want = np.array([spec.k_u * a_ref[1], spec.k_v * a_ref[2], spec.k_w * a_ref[3], spec.k_s * a_ref[5]])
        assert np.abs(want).max() > 0
        assert np.allclose(cmd, want, rtol=1e-8, atol=1e-12 * np.abs(want).max())


@pytest.mark.parametrize("seed", range(5))
def test_barrier_tracker_is_the_normalised_negative_gradient_of_eq_54(seed):
    rng = np.random.default_rng(seed)
    p, target = rng.uniform(-5, 5, 3), rng.uniform(-5, 5, 3)
    others = p + rng.uniform(-4, 4, (3, 3))
    r_o = np.full(3, 0.4)
    others = others[np.linalg.norm(others - p, axis=1) > 1.0]
    R_i, R_z, u_max = 5.0, 2.0, 1.3
    eps = 1e-6
    grad = np.array([(lyapunov(p + e, target, others, 0.4, r_o[:len(others)], R_i, R_z)
                      - lyapunov(p - e, target, others, 0.4, r_o[:len(others)], R_i, R_z)) / (2 * eps)
                     for e in np.eye(3) * eps])
    v = tracker_velocity(p, target, others, 0.4, r_o[:len(others)], R_i, R_z, u_max, slow_radius=0.0)
    assert np.allclose(v, -u_max * grad / np.linalg.norm(grad), atol=1e-5)  # eq. 55


def _fly(tracker, p, target, others=(), steps=300, dt=0.1):
    from taichi_cov.control import TrackerView

    p = np.asarray(p, float)
    others = np.asarray(others, float).reshape(-1, 3)
    dmin, vmax = np.inf, 0.0
    for _ in range(steps):
        view = TrackerView(position=p, yaw=0.0, target=np.asarray(target, float), target_yaw=None, others=others,
                           r_self=0.5, r_others=np.full(len(others), 0.5), sensing_range=10.0, u_max=1.0,
                           yaw_rate_max=1.0, yaw_gain=1.0, r_z_fraction=0.5, slow_radius=0.2)
        c = tracker.command(view)
        vmax = max(vmax, float(np.linalg.norm(c[:3])))
        p = p + dt * c[:3]  # yaw stays 0: body = world frame
        if len(others):
            dmin = min(dmin, float(np.linalg.norm(others - p, axis=1).min()))
    return p, dmin, vmax


@pytest.mark.parametrize("problem", [((0, 0, 5), (8, 3, 6), ()), ((0, 0, 5), (8, 0.3, 5), ((4, 0, 5),)),
                                     ((-3, 2, 4), (5, -4, 7), ((1, -1, 5.5), (3, -2, 6)))])
def test_mpc_and_the_paper_tracker_both_reach_the_waypoint_safely(problem):
    from controllers.mpc import MPCTracker

    start, target, others = problem
    for tracker in (LyapunovBarrierTracker(), MPCTracker(mpc={"horizon": 10, "max_neighbours": 2, "call_dt": 0.1})):
        p, dmin, vmax = _fly(tracker, start, target, others)
        assert np.linalg.norm(p - np.asarray(target, float)) < 0.2  # ε2
        assert vmax <= 1.0 + 1e-6  # |velocity| ≤ U_max
        assert dmin > 1.0  # r_i + r_j


def test_head_on_crossing_of_two_mpc_agents_and_two_paper_agents_is_collision_free():
    from controllers.mpc import MPCTracker
    from taichi_cov.control import TrackerView

    for make in (LyapunovBarrierTracker, lambda: MPCTracker(mpc={"horizon": 10, "max_neighbours": 1, "call_dt": 0.1})):
        a, b = make(), make()
        pa, pb = np.array([0.0, 0.02, 5.0]), np.array([8.0, -0.02, 5.0])
        ta, tb = pb.copy(), pa.copy()
        dmin = np.inf
        for _ in range(400):
            cmds = []
            for tr, p, t, o in ((a, pa, ta, pb), (b, pb, tb, pa)):
                view = TrackerView(position=p, yaw=0.0, target=t, target_yaw=None, others=o[None, :],
                                   r_self=0.5, r_others=np.array([0.5]), sensing_range=10.0, u_max=1.0,
                                   yaw_rate_max=1.0, yaw_gain=1.0, r_z_fraction=0.5, slow_radius=0.2)
                cmds.append(tr.command(view)[:3])
            pa, pb = pa + 0.1 * cmds[0], pb + 0.1 * cmds[1]
            dmin = min(dmin, float(np.linalg.norm(pa - pb)))
        assert dmin > 1.0


def test_the_batched_local_law_gives_each_agent_its_own_command_bitwise():
    """GradientLaw.command_batch on LocalViews equals command on each agent's LocalView, bit for bit."""
    from taichi_cov.control import LocalView, LocalViews
    from taichi_cov.scenario import load_scenario

    rng = np.random.default_rng(11)
    specs = load_scenario("experiment").agents
    law = GradientLaw(specs[0])
    views = [LocalView(i, 1.0, rng.normal(size=3), float(rng.normal()), rng.normal(size=6) * 10, -1.0, -2.0,
                       rng.normal(size=(3, 3)), np.full(3, 12.0), specs[i]) for i in range(3)]
    batch = law.command_batch(LocalViews.of(views))
    for k, v in enumerate(views):
        assert np.array_equal(batch[k], law.command(v))
        assert LocalViews.of(views)[k].spec is v.spec and np.array_equal(LocalViews.of(views)[k].a, v.a)


def test_the_gradient_laws_compiled_form_is_its_command_batch_bitwise():
    """GradientLaw.compiled_form() declares eq. 39a–d as a LinearLocalLaw; its NumPy map is the law's batch,
    with one set of gains (a batch group) and with each agent's own gains (as a fused kernel sees them)."""
    from dataclasses import replace

    from taichi_cov.control import LinearLocalLaw, LocalView, LocalViews, linear_local_commands
    from taichi_cov.scenario import load_scenario

    rng = np.random.default_rng(12)
    base = load_scenario("experiment").agents[0]
    specs = [replace(base, k_u=float(rng.uniform(0.1, 5)), k_v=float(rng.uniform(0.1, 5)),
                     k_w=float(rng.uniform(0.1, 5)), k_s=float(rng.uniform(0.01, 2))) for _ in range(7)]
    views = LocalViews.of([LocalView(i, 2.0, rng.normal(size=3), float(rng.normal()), rng.normal(size=6) * 10.0 ** i,
                                     -1.0, -2.0, rng.normal(size=(7, 3)), np.full(7, 12.0), specs[i])
                           for i in range(7)])
    laws = [GradientLaw(s) for s in specs]
    forms = [law.compiled_form() for law in laws]
    assert all(isinstance(f, LinearLocalLaw) and f.a_columns == (1, 2, 3, 5) for f in forms)
    assert forms[0].gains == (specs[0].k_u, specs[0].k_v, specs[0].k_w, specs[0].k_s)
    for law, form in zip(laws, forms):
        assert np.array_equal(linear_local_commands(views.a, form.gains, form.a_columns), law.command_batch(views))
    per_agent = linear_local_commands(views.a, np.array([f.gains for f in forms]), forms[0].a_columns)
    assert np.array_equal(per_agent, np.array([law.command(v) for law, v in zip(laws, views)]))
    assert np.array_equal(linear_local_commands(views.a, forms[0].gains, (0, 4, 4, 1)),
                          np.array(forms[0].gains) * views.a[:, [0, 4, 4, 1]])


@pytest.mark.parametrize("kw, message", [({"gains": (1.0, 2.0, 3.0)}, "gains"),
                                         ({"gains": (1.0, 2.0, np.nan, 1.0)}, "gains"),
                                         ({"gains": (1.0,) * 4, "a_columns": (1, 2, 3, 6)}, "a_columns"),
                                         ({"gains": (1.0,) * 4, "a_columns": (1, 2, 3, 2.0)}, "a_columns")])
def test_a_linear_local_law_refuses_what_no_kernel_can_evaluate(kw, message):
    from taichi_cov.control import LinearLocalLaw

    with pytest.raises(ValueError, match=message):
        LinearLocalLaw(**kw)


def test_the_compiled_form_stands_in_only_for_the_laws_own_entry_points(monkeypatch):
    """A replaced ``command``/``command_batch`` (on the instance or the class: a subclass, an injected fault)
    must be called, so the law then offers no compiled form; a subclass that keeps them keeps the form."""
    spec = load_scenario("demo").agents[0]
    law = GradientLaw(spec)
    assert law.compiled_form() is not None
    law.command_batch = lambda views: np.zeros((len(views), 4))
    assert law.compiled_form() is None
    del law.command_batch
    assert law.compiled_form() is not None

    class Keeps(GradientLaw):
        pass

    class Replaces(GradientLaw):
        def command(self, view):
            return np.zeros(4)

    assert Keeps(spec).compiled_form() is not None and Replaces(spec).compiled_form() is None
    monkeypatch.delattr(GradientLaw, "command_batch")
    assert law.compiled_form() is None
