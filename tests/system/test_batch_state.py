"""The teams' agent state as rows of one (B, N, …) BatchState (issue 32, item 1; deviation 134): every team's
arrays stay views of its row through reset, checkpoint load and agent loss (a rebind would detach them silently)."""
from __future__ import annotations

import numpy as np
import pytest

from small_scenarios import small_hybrid

from taichi_cov.protocol.state import AgentState, BatchState, batch_of
from taichi_cov.step.simulation import Simulation

LOSS = {"loss": {"times": [2.0], "agents": [1]}, "noise": {"sigma": 0.05, "cap": 0.2}}


def _all_views(sims) -> bool:
    return all(s.batch is not None and s.batch.is_view(s.state, s.batch_row) for s in sims)


def test_a_row_is_views_of_the_batch_and_writes_through_both_ways():
    batch = BatchState(3, 4)
    st = batch.row(1)
    assert batch.row(1) is st and batch_of(st) == (batch, 1)
    st.position[2] = (1.0, 2.0, 3.0)
    assert batch.position[1, 2].tolist() == [1.0, 2.0, 3.0] and not batch.position[0].any()
    batch.voltage[1, 3] = 7.0
    assert st.voltage[3] == 7.0
    assert batch.is_view(st, 1) and not batch.is_view(st, 0)


def test_rebinding_a_rows_array_is_detected():
    batch = BatchState(2, 3)
    st = batch.row(0)
    st.yaw = st.yaw.copy()  # what no code may do
    assert not batch.is_view(st, 0)


def test_a_bad_batch_size_names_the_field():
    with pytest.raises(ValueError, match="n_teams = 0"):
        BatchState(0, 3)


def test_a_simulation_alone_is_a_batch_of_one():
    sim = Simulation(small_hybrid())
    try:
        assert sim.batch.n_teams == 1 and sim.batch_row == 0 and _all_views([sim])
    finally:
        sim.close()


def test_a_state_of_its_own_is_refused_as_a_simulations_state():
    sc = small_hybrid()
    with pytest.raises(ValueError, match="state: expected a row of a BatchState"):
        Simulation(sc, state=AgentState.initial(sc.agents))


def test_the_rows_stay_views_of_the_batch_after_steps_agent_loss_and_checkpoint_load(tmp_path):
    sc = small_hybrid(disturbances=LOSS)
    batch = BatchState(2, sc.n_agents)
    sims = [Simulation(sc.with_overrides(seed=s), state=batch.row(b)) for b, s in enumerate((1, 2))]
    try:
        for _ in range(15):  # past the loss at t = 2 s
            for s in sims:
                s.step()
        assert all(s.team.losses for s in sims) and batch.lost[:, 1].all()
        assert _all_views(sims)
        path = sims[0].checkpoint(tmp_path / "a.ckpt")
        want = {k: v.copy() for k, v in sims[0].state.arrays().items()}
        for _ in range(5):
            sims[0].step()
        sims[0].restore(path)
        assert _all_views(sims)
        for k, v in want.items():
            assert np.array_equal(batch.arrays[k][0], v, equal_nan=True), k
    finally:
        for s in sims:
            s.close()


def test_the_vector_envs_rows_stay_views_after_autoreset():
    pytest.importorskip("gymnasium")
    from taichi_cov import rl

    venv = rl.vector_env(small_hybrid(), 2, seed=0, t_final=1.0)  # 5 steps an episode
    try:
        venv.reset(seed=0)
        for _ in range(7):  # through one autoreset
            venv.step(np.zeros((2, venv.n, 4)))
        sims = [e.sim for e in venv.envs]
        assert _all_views(sims) and all(s.batch is venv.batch for s in sims)
        assert np.array_equal(venv.batch.position[1], sims[1].state.position)
    finally:
        venv.close()


def _snapshot(sim) -> dict:
    """What a team's run is: its agent arrays, figures, event records and Q, as bytes."""
    out = {k: v.tobytes() for k, v in sim.state.arrays().items()}
    out.update(E=sim.E, covered=sim.covered, sensed=sim.sensed, time=sim.time, team=repr({k: v for k, v in sim.team.to_dict().items() if k != "plan_seconds"}),
               log=repr(sim.disturbance_log), q=sim.coverage.tobytes(), safety=sim.safety_interventions,
               time_to=repr(sim._time_to), voxels=sim.footprint_voxels)
    return out


def test_a_random_batch_with_disturbances_and_agent_loss_is_bitwise_each_team_alone_with_subsets_stepped(monkeypatch):
    import tomllib

    from taichi_cov.step import teams as teams_module

    monkeypatch.setattr(teams_module, "BATCH_MIN", 1)  # the batch forms of every stage, even for 1 to 4 teams

    from small_scenarios import ALL_DISTURBANCES, small_hybrid_toml

    from taichi_cov.scenario import scenario_from_dict
    from taichi_cov.step.teams import batch_field, release_batch, step_teams

    text = small_hybrid_toml("batch-loss", 0, {"dt": 0.2, "t_final": 100.0}) + ALL_DISTURBANCES.replace(
        "rate = 0.004", "rate = 0.004\nagents = [1]\ntimes = [31.0]")
    base = scenario_from_dict(tomllib.loads(text), source="batch-loss")
    seeds = np.random.default_rng(32).integers(0, 10 ** 6, 4).tolist()
    scs = [base.with_overrides(seed=s) for s in seeds]
    import dataclasses

    d = scs[3].disturbances  # another disturbance parameter keeps the layout
    scs[3] = scs[3].with_overrides(disturbances=dataclasses.replace(d, gust=dataclasses.replace(d.gust, sigma=0.1)))
    slabs = batch_field(base, 4)
    batch = BatchState(4, base.n_agents)
    sims = [Simulation(sc, field=slab, state=batch.row(b)) for b, (sc, slab) in enumerate(zip(scs, slabs))]
    steps = [0] * 4
    try:
        for s in range(460):  # through take-offs, landings at cutoff, the loss at 31 s, dropouts
            ks = [0, 2, 3] if s < 25 else ([3, 1] if s % 7 == 0 else [0, 1, 2, 3])  # subsets: rows by index
            step_teams([sims[k] for k in ks])
            for k in ks:
                steps[k] += 1
        got = [_snapshot(s) for s in sims]
        assert all(s.team.losses for s in sims), [len(s.team.losses) for s in sims]
        assert sum(len(s.team.landings) + len(s.team.strandings) for s in sims) >= 2, [
            (len(s.team.landings), len(s.team.strandings), len(s.team.deployments)) for s in sims]
        assert all(s.disturbance_log["dropouts"] for s in sims) and _all_views(sims)
    finally:
        for s in sims:
            s.close()
        release_batch(slabs)
    for k, sc in enumerate(scs):
        with Simulation(sc) as alone:
            alone.step(steps[k])
            want = _snapshot(alone)
        for key in want:
            assert got[k][key] == want[key], (k, seeds[k], key)
    assert len({g["E"] for g in got}) == 4


def test_the_vector_envs_rewards_and_flags_are_each_environments_own_with_team_reward_and_max_cycles():
    pytest.importorskip("gymnasium")
    from taichi_cov import rl
    from taichi_cov.rl.core import EnvCore, EnvOptions, check_actions

    sc = small_hybrid()
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1.0, 1.0, (6, 2, sc.n_agents, 4))
    venv = rl.vector_env(sc, 2, seed=5, team_reward=True, max_cycles=6)
    try:
        venv.reset(seed=5)
        got = [venv.step(a)[1:4] for a in actions]
    finally:
        venv.close()
    assert got[-1][2].all() and not got[0][2].any()  # truncated at the sixth cycle
    for i in range(2):
        core = EnvCore(sc, 5 + i, EnvOptions(team_reward=True, max_cycles=6))
        core.reset(5 + i)
        for t in range(6):
            _, rew, term, trunc = core.step(check_actions(actions[t, i], sc.n_agents)[0])
            assert rew.tobytes() == got[t][0][i].tobytes() and (term, trunc) == (got[t][1][i], got[t][2][i]), (i, t)
        core.close()
