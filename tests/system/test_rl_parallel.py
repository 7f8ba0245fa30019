"""The PettingZoo environment (taichi_cov.rl.parallel_env): API, seeding, the shield, rewards, bad input."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("gymnasium", reason="taichi_cov.rl needs the [rl] extra (gymnasium)")
pytest.importorskip("pettingzoo", reason="taichi_cov.rl needs the [rl] extra (pettingzoo)")

from small_scenarios import small_hybrid  # noqa: E402

from taichi_cov import rl  # noqa: E402
from taichi_cov.protocol.automaton import Mode  # noqa: E402

NOISY = {"noise": {"sigma": 0.05, "cap": 0.2}}  # a per-step disturbance source: the seed changes the run


def test_parallel_api_test_passes_1000_cycles_without_warnings():
    from pettingzoo.test import parallel_api_test

    env = rl.parallel_env(small_hybrid(), seed=0)
    env.reset(seed=0)  # Taichi starts here (its own deprecation warnings are not the API's)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports its findings as warnings
        parallel_api_test(env, num_cycles=1000)


def test_parallel_seed_test_passes():
    from pettingzoo.test import parallel_seed_test

    parallel_seed_test(lambda: rl.parallel_env(small_hybrid(disturbances=NOISY), seed=0, t_final=20.0))


def _rollout(env, seed, steps, rng_seed=0):
    rng = np.random.default_rng(rng_seed)
    obs, _ = env.reset(seed=seed)
    frames = [obs]
    rewards = []
    for _ in range(steps):
        act = {a: rng.uniform(-1.2, 1.2, 4) for a in env.agents}
        obs, rew, _, _, _ = env.step(act)
        frames.append(obs)
        rewards.append(rew)
    return frames, rewards


def _same(fa, fb) -> bool:
    return all(np.array_equal(x[a][k], y[a][k]) for x, y in zip(fa, fb) for a in x for k in x[a])


def test_reset_with_a_seed_reproduces_the_episode_bitwise_disturbances_included():
    sc = small_hybrid(disturbances=NOISY)
    env = rl.parallel_env(sc, seed=5, t_final=20.0)
    a, ra = _rollout(env, 7, 40)
    b, rb = _rollout(env, 7, 40)  # the same env object, reset again
    c, _ = _rollout(rl.parallel_env(sc, seed=0, t_final=20.0), 7, 40)  # a fresh one
    d, _ = _rollout(env, 8, 40)
    assert _same(a, b) and _same(a, c) and ra == rb
    assert not _same(a, d)  # the noise is drawn from the seed


def test_agents_land_recharge_and_fly_again_with_agents_unchanged():
    env = rl.parallel_env(small_hybrid(), seed=0)
    obs, infos = env.reset(seed=0)
    team = list(env.possible_agents)
    seen = {a: [] for a in team}
    rng = np.random.default_rng(0)
    while env.agents:
        assert env.agents == team  # landing, waiting, recharging are not death
        obs, rew, term, trunc, infos = env.step({a: rng.uniform(-1, 1, 4) for a in env.agents})
        assert set(obs) == set(rew) == set(infos) == set(team)
        for a in team:
            seen[a].append(infos[a]["mode"])
            if infos[a]["mode"] != "LOCAL":
                assert not infos[a]["acting"]
    flew_again = [a for a in team if "GROUND" in seen[a]
                  and any(m != "GROUND" for m in seen[a][seen[a].index("GROUND"):])]
    assert flew_again, "no agent landed and took off again in 240 s"
    assert any(infos[a]["acting"] for a in team) or any("LOCAL" in s for s in seen.values())


def test_the_protocol_shields_every_mode_but_local_coverage():
    env = rl.parallel_env(small_hybrid(), seed=0)
    env.reset(seed=0)
    sim = env.simulation
    for _ in range(1000):  # random actions until a step on which some agents act and others do not
        state = sim.state_dict()
        env.step({a: np.array([1.0, 0.3, 0.2, 0.5]) for a in env.agents})
        if sim.acting.any() and not sim.acting.all() and (sim.state.mode[~sim.acting] != Mode.GROUND).any():
            break
    out = []
    for sign in (1.0, -1.0):
        sim.set_state(state)
        env.step({a: np.full(4, sign) for a in env.agents})
        out.append(sim.state.position.copy())
    other = ~sim.acting & (sim.state.mode != Mode.GROUND)
    assert other.any() and (~other).any()
    np.testing.assert_array_equal(out[0][other], out[1][other])  # their actions were ignored
    assert not np.allclose(out[0][~other], out[1][~other])  # the acting agents' were used


def test_rewards_are_the_kernels_per_agent_delta_E():
    env = rl.parallel_env(small_hybrid(), seed=0)
    env.reset(seed=0)
    sim = env.simulation
    total = 0.0
    e0 = sim.E
    for _ in range(30):
        _, rew, _, _, _ = env.step({a: np.array([1.0, 0.0, 0.0, 0.3]) for a in env.agents})
        per = np.array([rew[a] for a in env.possible_agents])
        np.testing.assert_allclose(per, -sim.integrals["delta_E"] * sim.vol / sim.E0 * 100.0, rtol=1e-12)
        total += per.sum()
    np.testing.assert_allclose(total, (e0 - sim.E) / sim.E0 * 100.0, rtol=1e-9)
    team = rl.parallel_env(small_hybrid(), seed=0, team_reward=True)
    team.reset(seed=0)
    _, rew, _, _, _ = team.step({a: np.array([1.0, 0.0, 0.0, 0.3]) for a in team.agents})
    assert len(set(rew.values())) == 1 and next(iter(rew.values())) > 0


def test_the_deficit_crop_is_egocentric_and_rotated_with_the_yaw():
    env = rl.parallel_env(small_hybrid(), seed=0, crop=5)
    env.reset(seed=0)
    sim = env.simulation
    grid = sim.grid
    rng = np.random.default_rng(1)
    q = np.where(grid.mask, rng.uniform(0, 2 * sim.scenario.c_star, grid.shape), 0.0).astype(np.float32)
    sim.field.load(q.astype(np.float64))
    sim.state.position[:] = [[1.0, 0.5, 2.0], [-1.75, 1.25, 1.25], [0.3, -2.2, 0.8]]
    sim.state.yaw[:] = [0.0, np.pi / 2, 0.7]
    got = env.core.observe()["deficit"]
    c = sim.scenario.c_star
    for i in range(3):  # the reference: voxel by voxel
        cy, sy = np.cos(sim.state.yaw[i]), np.sin(sim.state.yaw[i])
        for a in range(5):
            for b in range(5):
                for k in range(5):
                    off = (np.array([a, b, k]) - 2) * grid.spacing
                    p = sim.state.position[i] + [cy * off[0] - sy * off[1], sy * off[0] + cy * off[1], off[2]]
                    ijk = np.floor((p - grid.origin) / grid.spacing).astype(int)
                    inside = np.all(ijk >= 0) and np.all(ijk < grid.shape) and grid.mask[tuple(ijk)]
                    want = np.clip((c - float(q[tuple(ijk)])) / c, 0, 1) if inside else 0.0
                    assert got[i, a, b, k] == np.float32(want), (i, a, b, k)
    # a quarter turn: agent 1's crop (at a voxel centre) is its unrotated crop turned in the x-y plane
    sim.state.yaw[1] = 0.0
    flat = env.core.observe()["deficit"][1]
    np.testing.assert_array_equal(got[1], np.rot90(flat, k=-1, axes=(0, 1)))


def test_observations_lie_in_their_spaces():
    env = rl.parallel_env(small_hybrid(), seed=0)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(2)
    for _ in range(100):
        for a in env.agents:
            assert env.observation_space(a).contains(obs[a]), a
        obs, *_ = env.step({a: rng.uniform(-1, 1, 4) for a in env.agents})


def test_bad_actions_wrong_shape_and_nan_are_refused_out_of_range_clipped_and_counted():
    env = rl.parallel_env(small_hybrid(), seed=0)
    env.reset(seed=0)
    ok = {a: np.zeros(4) for a in env.agents}
    with pytest.raises(ValueError, match=r"action of agent_1: shape \(3,\), expected \(4,\)"):
        env.step({**ok, "agent_1": np.zeros(3)})
    with pytest.raises(ValueError, match="NaN in the action of agent_2"):
        env.step({**ok, "agent_2": np.array([0.0, np.nan, 0.0, 0.0])})
    with pytest.raises(ValueError, match="unknown agent"):
        env.step({**ok, "agent_9": np.zeros(4)})
    assert env.simulation.steps == 0  # refused before any work
    _, _, _, _, infos = env.step({**ok, "agent_0": np.array([3.0, 0.0, 0.0, 0.0])})
    assert env.clipped_actions == 1 and infos["agent_0"]["clipped_actions"] == 1
    with pytest.raises(ValueError, match="option crop = 4: expected an odd integer"):
        rl.parallel_env(small_hybrid(), crop=4)
    with pytest.raises(ValueError, match="unknown option"):
        rl.parallel_env(small_hybrid(), crops=5)
