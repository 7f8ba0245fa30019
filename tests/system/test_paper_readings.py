"""Issue 14: the sensed fraction, the per-iteration accumulation, one shell norm, applied inputs, the watchdog."""
import numpy as np
import pytest

from geometry.shells import shell_norm, shell_scale
from taichi_cov.model import reference as ref
from taichi_cov.protocol.automaton import Mode
from taichi_cov.errors import ScenarioError
from taichi_cov.model.kinematics import saturate
from taichi_cov.scenario import scenario_from_dict
from taichi_cov.step.simulation import Simulation
from small_scenarios import small_hybrid
from taichi_cov.model.waypoints import actuation_increments


def local_box(**coverage):
    """A cuboid room, local protocol, two agents, f64 field."""
    return scenario_from_dict({
        "name": "box", "protocol": "local", "dtype": "f64",
        "domain": {"kind": "cuboid", "size": [3.0, 2.0, 1.5]},
        "grid": {"spacing": 0.1},
        "time": {"dt": 0.2, "t_final": 10.0},
        "coverage": {"c_star": 5.0, **coverage},
        "defaults": {"sensing_range": 0.8, "body_radius": 0.1, "mu": 20.0},
        "agents": [{"position": [-0.6, 0.1, 0.7]}, {"position": [0.7, -0.2, 0.5], "yaw_deg": 150.0}],
    }, source="box")


# ------------------------------------------------------------------ item 1: sensed fraction
def test_sensed_fraction_is_the_volume_fraction_with_q_above_zero(arch):
    with Simulation(local_box(c_star=0.3), arch=arch) as sim:
        sim.step(15)
        Q = sim.coverage[sim.grid.mask]
        res = sim.result()
    s = res.summary
    assert s["sensed_fraction"] == pytest.approx(np.count_nonzero(Q > 0) / len(Q), abs=0)
    assert 0 < s["covered_fraction"] < s["sensed_fraction"] < 1
    assert set(s["time_to"]) == {"covered_fraction", "error_reduction", "sensed_fraction"}
    sf = res.series.arrays()["sensed_fraction"]
    assert np.all(np.diff(sf) >= 0) and sf[0] == 0 and sf[-1] == s["sensed_fraction"]


# ------------------------------------------------------------------ item 2: per-iteration accumulation
@pytest.mark.parametrize("period", [0.2, 0.05])
def test_per_iteration_adds_s_once_per_control_period_not_s_dt(arch, period):
    """Q after one step of dt = 0.2 s: S·dt (eq. 6), or S·dt/control_period (S per control iteration)."""
    with Simulation(local_box(), arch=arch) as a:
        a.step(1)
        q_cont = a.coverage
    with Simulation(local_box(accumulation="per_iteration", control_period=period), arch=arch) as b:
        b.step(1)
        q_iter = b.coverage
    assert np.count_nonzero(q_cont) > 100
    np.testing.assert_allclose(q_iter, q_cont * (1.0 / period), rtol=1e-12, atol=0)
    if period == 0.2:  # dt = control period: Q grows by exactly S in the step (the MATLAB loop)
        pts = a.grid.centres()[a.grid.mask]
        S = sum(ref.sensing(pts, ref.Pose(np.asarray(p.position), 0.0 if k == 0 else np.radians(150.0)),
                            ref.Sensor(0.8, np.radians(60.0), 20.0)) for k, p in enumerate(local_box().agents))
        np.testing.assert_allclose(q_iter[a.grid.mask], S, rtol=1e-12, atol=1e-15)


def test_continuous_is_the_default_and_bad_accumulation_is_refused():
    assert local_box().accumulation == "continuous"
    with pytest.raises(ScenarioError, match="coverage.accumulation"):
        local_box(accumulation="per_step")
    with pytest.raises(ScenarioError, match="coverage.control_period"):
        local_box(accumulation="per_iteration", control_period=0.0)


# ------------------------------------------------------------------ fix A: one shell norm
def test_every_voxel_the_kernel_keeps_in_a_shell_is_in_that_shell_by_the_geometry_code(arch):
    """The kernel's M2/M3 masks (eq. 29, 38) select the shell by geometry.shells.shell_norm: with Q = 0
    ê_i on Q̂_i is −3C*² Σ S over the voxels it keeps, which must be exactly the geometry's shell."""
    with Simulation(local_box(), arch=arch) as sim:
        assert sim.field.use_scale and sim.field.shell_scale == list(shell_scale(sim.domain))
        pts = sim.grid.centres()[sim.grid.mask]
        rho = shell_norm(sim.domain, pts)
        agents = sim._kernel_in.copy()
        agents["position"] = [[-0.3, 0.2, 0.6], [0.5, -0.1, 0.8]]
        agents["yaw"] = [0.3, 2.5]
        agents["pitch"] = 0.0
        checked = 0
        for inner, outer in ((-1.0, 0.52), (0.43, 0.87), (0.71, 2.0)):  # off the voxel-centre lattice
            agents["shell_inner"], agents["shell_outer"] = inner, outer
            out = sim.field.footprint_step(agents, np.ones(2, bool), np.zeros((2, 2), bool), 0.0)
            keep = (rho > inner) & (rho <= outer)
            euclid = (np.linalg.norm(pts, axis=1) > inner) & (np.linalg.norm(pts, axis=1) <= outer)
            for i in range(2):
                S = ref.sensing(pts, ref.Pose(agents["position"][i], agents["yaw"][i]), ref.Sensor(0.8, np.radians(60), 20.0))
                want = -3 * sim.scenario.c_star ** 2 * S[keep].sum()
                assert out["e_hat_aug"][i] == pytest.approx(want, rel=1e-12)
                if (S[keep != euclid] > 0).any():  # the test tells the two norms apart
                    checked += 1
                    assert abs(-3 * sim.scenario.c_star ** 2 * S[euclid].sum() - want) > 1e-6 * abs(want)
        assert checked >= 2


def test_shell_scale_gives_the_shell_norm_in_the_kernels_form():
    from geometry.domains import Cuboid, Hemisphere

    pts = np.random.default_rng(0).uniform(-2, 2, (500, 3))
    box = Cuboid((3.0, 2.0, 1.5))
    np.testing.assert_array_equal(ref.shell_rho(pts, shell_scale(box)), shell_norm(box, pts))
    assert shell_scale(Hemisphere(4.0)) is None


# ------------------------------------------------------------------ fix B: applied inputs
@pytest.mark.parametrize("compiled", [None, False], ids=["default", "numpy"])
def test_gamma_and_the_scan_integrate_the_saturated_inputs(arch, compiled):
    """Γ_i (eq. 49) and the scan's swept yaw count what the agent did, not what was asked: a scan at
    2 rad/s on a 0.5 rad/s airframe sweeps 0.5 rad/s, so it lasts 4x longer, not 1x (the motion stage
    and the NumPy path both)."""
    sc = small_hybrid(automaton={"eps1": 50.0, "eps2": 0.5, "eps3": 0.3, "kappa": 1.5, "scan_yaw_rate": 2.0},
                      defaults={"sensing_range": 2.5, "body_radius": 0.3, "mu": 20.0, "u_max": 1.0,
                                "yaw_rate_max": 0.5, "k_u": 50.0, "k_v": 50.0, "k_w": 50.0, "k_s": 50.0})
    with Simulation(sc, arch=arch, compiled_stages=compiled) as sim:
        st = sim.state
        while not st.airborne.any():
            sim.step(1)
        seen = {}
        orig_move = sim._move

        def move(cmd):  # (the motion stage does after_move inside _move; the NumPy path right after it)
            seen["asked"] = cmd.copy()
            seen["gamma0"] = st.gamma_acc.copy()
            seen["applied"] = orig_move(cmd)
            return seen["applied"]

        sim._move = move
        for _ in range(40):
            sim.step(1)
            air = st.airborne
            want = saturate(seen["asked"], sim.u_max, sim.yaw_rate_max)
            np.testing.assert_array_equal(seen["applied"], want)
            np.testing.assert_allclose(st.gamma_acc[air] - seen["gamma0"][air],
                                       actuation_increments(want[air], sc.global_mode.gamma, sim.dt), rtol=1e-12)
        assert np.linalg.norm(seen["asked"][air, :3], axis=1).max() > 1.0  # saturation did happen
        i = int(np.flatnonzero(st.airborne)[0])
        st.mode[i] = int(Mode.SCAN_YAW)
        st.has_subwaypoints[i] = True
        st.subwaypoints[i] = st.position[i]
        st.wp_index[i] = 1
        st.yaw_swept[i] = 0.0
        sim.step(1)
        assert st.mode[i] == int(Mode.SCAN_YAW)
        assert seen["asked"][i, 3] == 2.0
        assert st.yaw_swept[i] == pytest.approx(0.5 * sim.dt, rel=1e-12)


# ------------------------------------------------------------------ fix D: the paper's watchdog
def test_watchdog_switches_local_agents_to_global_and_plans_by_priority(arch):
    """§3.2: after the global-mode agents halt for watchdog_time, local-mode agents switch to global
    coverage and the team is re-planned in priority order (lowest battery first), no two to one cube."""
    with Simulation(small_hybrid(), arch=arch) as sim:
        st, proto, team = sim.state, sim.protocol, sim.team
        while np.count_nonzero(st.airborne) < 3:
            sim.step(1)
        st.shell[:] = [-1.0, 1e30]
        st.position[:] = [[2.0, 0.0, 1.0], [-2.0, 0.5, 1.5], [0.0, -2.0, 2.0]]
        st.voltage[:] = [12.0, 11.0, 11.5]  # priority: agent 1, then 2, then 0
        for i in (0, 1):
            proto._enter(st, team, i, Mode.LOCAL, Mode.GLOBAL, sim.field.values_at)
        st.mode[2] = int(Mode.LOCAL)
        # agent 1 alone, with no claims and its halted cube excluded: what prioritised planning must give it
        saved = (st.cube.copy(), st.target.copy(), st.target_yaw.copy())
        old1 = int(st.cube[1])
        st.cube[[0, 2]] = -1
        proto._plan_global(st, team, 1, sim.field.values_at, exclude_current=True)
        best1 = int(st.cube[1])
        st.cube[:], st.target[:], st.target_yaw[:] = saved
        st.last_speed[:] = 0.0
        t0 = sim.time
        before = team.watchdog_replans
        assert not proto.watchdog(st, team, t0, sim.field.values_at)  # arms
        assert not proto.watchdog(st, team, t0 + 0.5 * sim.scenario.automaton.watchdog_time, sim.field.values_at)
        assert proto.watchdog(st, team, t0 + sim.scenario.automaton.watchdog_time, sim.field.values_at)
        assert team.watchdog_replans == before + 1
        assert np.all(st.mode[:3] == int(Mode.GLOBAL))  # the local-mode agent joined
        cubes = st.cube[:3]
        assert np.all(cubes >= 0) and len(set(cubes.tolist())) == 3
        assert cubes[1] == best1 != old1  # highest priority: its own best cube, not the one it halted on


# ------------------------------------------------------------------ item 3: the comparison figure and table
def test_paper_comparison_draws_both_readings_and_tabulates_them_beside_the_paper(arch, tmp_path):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("paper_comparison",
                                                  Path(__file__).parents[2] / "scripts" / "paper_comparison.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    runs = {}
    for label, acc in (("stock", "continuous"), ("per-iteration", "per_iteration")):
        with Simulation(local_box(c_star=0.3, accumulation=acc), arch=arch) as sim:
            runs[label] = sim.run(4.0).save(tmp_path / label)
    from taichi_cov.pictures.plots import plot_paper_comparison

    fig = plot_paper_comparison(runs, tmp_path / "paper_comparison.png")
    assert fig.stat().st_size > 10_000
    lines = mod.table(runs).splitlines()
    assert lines[2] == '| paper, trial one | "coverage" | 236 s | 463 s | 1241 s | 95.6 % at 2350 s |'
    assert lines[3] == '| paper, trial two | "coverage" | 211 s | 511 s | 856 s | 97.4 % at 1859 s |'
    assert len(lines) == 4 + 2 * 3 and lines[4].startswith("| stock | sensed (Q > 0) |")
    # per-iteration with dt = 0.2 s = 2 control periods accumulates Q faster: it senses no less
    import json
    s = {k: json.loads((d / "summary.json").read_text()) for k, d in runs.items()}
    assert s["per-iteration"]["covered_fraction"] > s["stock"]["covered_fraction"]
