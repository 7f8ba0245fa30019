"""Short runs of the full hybrid protocol: schedule, partition, landing at O, no stranding."""
from dataclasses import replace

import numpy as np
import pytest

from taichi_cov.protocol.automaton import Mode
from taichi_cov.cli import main
from taichi_cov.errors import ScenarioError
from taichi_cov.step.simulation import Simulation
from small_scenarios import small_hybrid


@pytest.fixture(scope="module")
def hybrid_run(arch):
    sim = Simulation(small_hybrid(), arch=arch)
    modes = set()
    min_d = np.inf
    for _ in range(1200):
        sim.step(1)
        modes.update(int(m) for m in sim.mode)
        air = np.flatnonzero(sim.airborne)
        if len(air) > 1:
            d = np.linalg.norm(sim.pos[air, None] - sim.pos[None, air], axis=-1)
            min_d = min(min_d, d[np.triu_indices(len(air), 1)].min())
    return sim, modes, min_d


def test_every_cutoff_ends_in_a_landing_at_the_station(hybrid_run):
    sim, _, _ = hybrid_run
    s = sim.summary()
    assert s["strandings"] == []
    assert len(s["landings"]) >= 6  # three agents, 240 s, 60 s batteries
    for rec in s["landings"]:
        assert rec["distance_from_O"] <= sim.scenario.automaton.eps2


def test_cutoffs_follow_theorem_3_spacing(hybrid_run):
    sim, _, _ = hybrid_run
    times = sorted(r["time"] for r in sim.summary()["landings"])
    gaps = np.diff(times)
    assert np.allclose(gaps, sim.scenario.battery.t_star / sim.scenario.n_agents, atol=sim.dt + 1e-9)


def test_no_collision_and_coverage_progresses(hybrid_run):
    sim, _, min_d = hybrid_run
    assert sim.collisions == 0
    assert min_d > 0.6
    assert sim.error_reduction > 0.3


def test_agents_use_the_paper_modes(hybrid_run):
    _, modes, _ = hybrid_run
    assert {int(Mode.LOCAL), int(Mode.GLOBAL), int(Mode.TRANSFER), int(Mode.GROUND)} <= modes


def test_summary_has_deployments_and_mode_times(hybrid_run):
    sim, _, _ = hybrid_run
    s = sim.summary()
    dep = s["deployments"]
    assert dep[0]["takeoff"] == pytest.approx(dep[0]["nominal_takeoff"], abs=sim.dt)
    assert all(d["takeoff"] >= d["virtual"] for d in dep)
    total = sum(sum(m.values()) for m in s["mode_time"])
    assert total == pytest.approx(sim.time * sim.scenario.n_agents, rel=1e-6)


def test_team_above_the_bound_is_refused_unless_allowed(arch):
    sc = small_hybrid(domain={"kind": "hemisphere", "radius": 6.0},
                      battery={"t_star": 8.0, "lifespans": [8.0]}, automaton={"kappa": 0.3},
                      defaults={"sensing_range": 2.5, "body_radius": 0.3, "mu": 20.0, "u_max": 1.0})
    with pytest.raises(ScenarioError, match="Theorem 4"):
        Simulation(sc, arch=arch)
    sim = Simulation(sc, arch=arch, allow_unsafe=True)
    sim.step(5)
    s = sim.summary()
    assert s["allow_unsafe"] is True and "unsafe" in s


def test_kappa_violating_theorem_2_is_refused():
    with pytest.raises(ScenarioError, match="Theorem 2"):
        small_hybrid(automaton={"kappa": 500.0})


def test_cli_bound_matches_the_paper_example(capsys):
    assert main(["bound", "--u-max", "1", "--t-star", "1000", "--radius", "100"]) == 0
    assert "31 agents" in capsys.readouterr().out


def test_cli_plan_prints_the_schedule(capsys):
    assert main(["plan", "experiment", "--t-final", "2000"]) == 0
    out = capsys.readouterr().out
    assert "330 s" in out and "1073.0" in out and "1403.0" in out  # cutoffs spaced T*/N


@pytest.mark.parametrize("rule", ["subdomain", "domain"])
def test_global_planning_in_a_thin_outer_shell(arch, rule):
    """README deviation 16: with cubes truncated at the agent's shell, an agent whose shell is a thin
    uncovered rind under ∂D still gets a waypoint there; the centroid rule finds none and holds."""
    sc = small_hybrid()
    sc = sc.with_overrides(global_mode=replace(sc.global_mode, waypoint_cubes=rule))
    sim = Simulation(sc, arch=arch)
    sim.step(3)
    i = int(np.flatnonzero(sim.airborne)[0])
    sim.shell[i] = [5.75, 1e30]  # ρ ∈ (5.75, 6]: a quarter metre under the hemisphere's surface
    st = sim.state
    sim.protocol._plan_global(st, sim.team, i, sim.field.values_at)
    rho_t = float(np.linalg.norm(st.target[i]))
    if rule == "subdomain":
        assert st.cube[i] >= 0
        assert 5.75 - 1.0 < rho_t <= 6.0
    else:
        assert st.cube[i] == -1
        np.testing.assert_array_equal(st.target[i], sim.pos[i])


def test_a_waypoint_cube_another_agent_flies_to_is_not_offered_again(arch):
    """README deviation 22: agents sent to one waypoint block each other; a busy cube is skipped
    while a free candidate is left, and is a candidate again once its agent has moved on."""
    sim = Simulation(small_hybrid(), arch=arch)
    while np.count_nonzero(sim.airborne) < 2:
        sim.step(1)
    i, k = (int(a) for a in np.flatnonzero(sim.airborne)[:2])
    st = sim.state
    plan = lambda: sim.protocol._plan_global(st, sim.team, i, sim.field.values_at)  # noqa: E731
    sim.shell[[i, k]] = [-1.0, 1e30]
    plan()
    first = int(st.cube[i])
    assert first >= 0
    sim.mode[k] = int(Mode.GLOBAL)
    st.cube[k] = first
    plan()
    assert st.cube[i] not in (-1, first)
    sim.mode[k] = int(Mode.LOCAL)  # k no longer flies there: the cube is free again
    plan()
    assert st.cube[i] == first


def test_the_augmented_map_raises_q_in_exactly_the_avoidance_balls_of_the_other_agents(arch):
    """eq. 24 on the shell: the shell's blocks give exactly the shell's domain voxels, and Q̂ is raised in
    the same voxels as a ball query (Grid.domain_voxels_in_ball) around every other airborne agent."""
    sim = Simulation(small_hybrid(), arch=arch)
    rng = np.random.default_rng(5)
    sim.step(200)  # every agent has flown; Q is partly covered
    st, proto = sim.state, sim.protocol
    order = sim.grid.domain_order()
    rho = np.linalg.norm(sim.grid.centres()[sim.grid.mask], axis=1)
    for case in range(20):
        st.airborne[:] = rng.random(st.n) < 0.8
        st.position[:] = proto.domain.clamp(rng.uniform(-6, 6, (st.n, 3)) * [1, 1, 0.5] + [0, 0, 3], 0.3)
        i = int(rng.integers(st.n))
        inner = float(rng.uniform(-1, 4))
        st.shell[i] = [inner, inner + float(rng.uniform(0.5, 4))]
        ijk, qhat = proto.augmented_map(st, i, sim.field.values_at)
        voxels = order[tuple(ijk.T)]
        np.testing.assert_array_equal(np.sort(voxels), np.flatnonzero((rho > st.shell[i, 0]) & (rho <= st.shell[i, 1])))
        q = sim.field.values_at(ijk)
        raised = np.zeros(sim.grid.n_domain, dtype=bool)
        for j in np.flatnonzero(st.airborne):
            if j != i:
                raised[sim.grid.domain_voxels_in_ball(st.position[j], proto.R[i] + proto.body[i] + proto.body[j])] = True
        np.testing.assert_array_equal(qhat, np.where(raised[voxels], np.maximum(q, sim.scenario.c_star), q))


def test_per_cube_shell_sums_give_the_reference_eq_48_weights_and_truncated_centroids(arch):
    """Planning's per-cube sums (by block, avoidance balls skipped) against the NumPy reference of eq. 48
    (CubeGrid.weights_on_voxels on the augmented map) and of the subdomain-truncated waypoints."""
    sim = Simulation(small_hybrid(), arch=arch)
    rng = np.random.default_rng(11)
    sim.step(200)
    st, proto, c_star = sim.state, sim.protocol, sim.scenario.c_star
    order = sim.grid.domain_order()
    n_finite = 0
    for case in range(20):
        st.airborne[:] = rng.random(st.n) < 0.8
        st.position[:] = proto.domain.clamp(rng.uniform(-6, 6, (st.n, 3)) * [1, 1, 0.5] + [0, 0, 3], 0.3)
        i = int(rng.integers(st.n))
        inner = float(rng.uniform(-1, 4))
        st.shell[i] = [inner, inner + float(rng.uniform(0.5, 4))] if case % 5 else [-1.0, 1e30]
        cubes = proto._cube_grid(np.sqrt(2.0) * proto.R[i])
        ijk, qhat = proto.augmented_map(st, i, sim.field.values_at)
        voxels = order[tuple(ijk.T)]
        want = cubes.weights_on_voxels(voxels, qhat, c_star)
        sums = proto.cube_sums(st, i, sim.field.values_at)
        got = sums.weights(cubes, c_star)
        np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
        np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=1e-12)
        n_finite += int(np.isfinite(got).sum())
        W_want, ne_want = cubes.truncated_centroids(voxels)
        W_got, ne_got = cubes.sums_to_centroids(sums.coord_sums, sums.counts)
        np.testing.assert_array_equal(ne_got, ne_want)
        np.testing.assert_allclose(W_got, W_want, rtol=0, atol=1e-12)
    assert n_finite > 20


def test_the_protocol_holds_no_reference_to_the_simulation(arch):
    """The protocol's state is the simulation's AgentState/TeamState, passed in: it keeps none of its own."""
    import gc

    sim = Simulation(small_hybrid(), arch=arch)
    sim.step(5)
    assert not any(r is sim for r in gc.get_referents(*vars(sim.protocol).values()))
    assert all(not hasattr(v, "step") for v in vars(sim.protocol).values())
