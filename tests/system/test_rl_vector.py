"""The batched environments (rl.vector_env) and the single-agent team environment (rl.team_env)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("gymnasium", reason="taichi_cov.rl needs the [rl] extra (gymnasium)")
pytest.importorskip("pettingzoo", reason="taichi_cov.rl needs the [rl] extra (pettingzoo)")

from small_scenarios import small_hybrid  # noqa: E402

from taichi_cov import rl  # noqa: E402

NOISY = {"noise": {"sigma": 0.05, "cap": 0.2}}  # the seed changes the run


def _alone(sc, seed, actions):
    env = rl.parallel_env(sc, seed=seed)
    obs, _ = env.reset(seed=seed)
    frames = [obs]
    for act in actions:
        obs, *_ = env.step({a: act[i] for i, a in enumerate(env.possible_agents)})
        frames.append(obs)
    env.close()
    return frames


# the B environments on one field with an environment axis, one footprint launch a step (README deviation 73)
@pytest.mark.parametrize("num_envs", [1, 3, 8])
def test_env_i_of_a_batch_observes_bitwise_what_it_observes_alone_with_seed_plus_i(num_envs):
    sc = small_hybrid(disturbances=NOISY)
    steps = 12
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1.1, 1.1, (steps, num_envs, sc.n_agents, 4))
    venv = rl.vector_env(sc, num_envs, seed=10)
    assert venv.slabs is not None and venv.slabs[0].field.n_envs == num_envs
    obs, _ = venv.reset(seed=10)
    batch = [obs]
    for t in range(steps):
        obs, *_ = venv.step(actions[t])
        batch.append(obs)
    venv.close()
    for i in sorted({0, num_envs - 1, num_envs // 2}):
        alone = _alone(sc, 10 + i, actions[:, i])
        for t in range(steps + 1):
            for k, v in batch[t].items():
                want = np.stack([alone[t][a][k] for a in sorted(alone[t], key=lambda s: int(s.split("_")[1]))])
                assert np.array_equal(v[i], want), (i, t, k)
    if num_envs > 1:  # the seeds differ: so do the environments
        assert not np.array_equal(batch[-1]["own"][0], batch[-1]["own"][-1])


def test_the_batch_declares_next_step_autoreset_and_resets_an_ended_env_on_the_next_step():
    from gymnasium.vector import AutoresetMode

    venv = rl.vector_env(small_hybrid(), 2, seed=0, t_final=1.0)  # 5 steps per episode
    assert venv.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    obs0, _ = venv.reset(seed=0)
    assert obs0["deficit"].shape[:2] == (2, 3) and venv.observation_space.contains(obs0)
    zero = np.zeros((2, 3, 4))
    for _ in range(4):
        _, _, term, trunc, _ = venv.step(zero)
        assert not (term | trunc).any()
    _, _, term, trunc, _ = venv.step(zero)
    assert trunc.all() and not term.any()
    obs, rew, term, trunc, infos = venv.step(zero)  # the reset step
    assert (rew == 0).all() and not (term | trunc).any()
    assert [e.sim.steps for e in venv.envs] == [0, 0]
    assert infos["acting"].shape == (2, 3) and infos["mode"].shape == (2, 3)


def test_batched_bad_actions_name_the_environment_and_agent_and_clipping_is_counted():
    venv = rl.vector_env(small_hybrid(), 2, seed=0)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 3\), expected \(2, 3, 4\)"):
        venv.step(np.zeros((2, 3)))
    bad = np.zeros((2, 3, 4))
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="NaN in the action of agent 2 of environment 1"):
        venv.step(bad)
    assert all(e.sim.steps == 0 for e in venv.envs)
    big = np.zeros((2, 3, 4))
    big[0, 1] = 2.0
    big[1, 0, 3] = -1.5
    *_, infos = venv.step(big)
    assert infos["clipped_actions"].tolist() == [1, 1] and venv.clipped_actions.tolist() == [1, 1]
    with pytest.raises(ValueError, match="num_envs = 0"):
        rl.vector_env(small_hybrid(), 0)


def test_team_env_passes_gymnasiums_check_env_with_warnings_as_errors():
    from gymnasium.utils.env_checker import check_env

    env = rl.team_env(small_hybrid(disturbances=NOISY), seed=0, t_final=10.0)
    env.reset(seed=0)  # Taichi starts here (its own deprecation warnings are not the checker's)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=1)
    obs, r, term, trunc, info = env.step(np.full((3, 4), 0.5, dtype=np.float32))
    assert isinstance(r, float) and set(info) >= {"acting", "mode", "clipped_actions"}


def _digest(*arrays) -> str:
    import hashlib

    h = hashlib.sha1()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_a_batch_flies_whole_episodes_with_landings_and_autoreset_bitwise_as_each_environment_alone():
    # one footprint launch, one motion launch and one battery-curve evaluation a step for the three teams:
    # landings, take-offs, the disturbances' draws and the next episode stay each environment's own
    sc = small_hybrid(disturbances=NOISY)
    venv = rl.vector_env(sc, 3, seed=4)
    steps = int(round(sc.t_final / sc.dt)) + 4  # past the end: the autoreset step and three more
    rng = np.random.default_rng(8)
    actions = rng.uniform(-1.05, 1.05, (steps, 3, sc.n_agents, 4))
    obs, _ = venv.reset(seed=4)
    batch, grounded, clamps = [[_digest(*(obs[k][i] for k in sorted(obs)))] for i in range(3)], 0, 0
    for t in range(steps):
        obs, rew, term, trunc, infos = venv.step(actions[t])
        grounded += int((infos["mode"] == 5).sum())  # Mode.GROUND
        clamps = max(clamps, sum(e.sim.motion.fallbacks["clamp"] for e in venv.envs))
        for i in range(3):
            batch[i].append(_digest(*(obs[k][i] for k in sorted(obs)), rew[i], term[i], trunc[i], infos["mode"][i]))
    venv.close()
    assert grounded > 0 and clamps > 0  # agents landed on the way, and hit the boundary (clamped together)
    from taichi_cov.rl.core import EnvCore, check_actions

    for i in (0, 2):  # alone: one Simulation stepped by itself (Simulation.step), seeded seed + i
        core = EnvCore(sc, 4 + i)
        obs = core.reset(4 + i)
        alone, ended = [_digest(*(obs[k] for k in sorted(obs)))], False
        for t in range(steps):
            if ended:  # the vector env's NEXT_STEP autoreset: the next seed of env i's own sequence
                obs, rew, term, trunc = core.reset(), np.zeros(sc.n_agents), False, False
            else:
                obs, rew, term, trunc = core.step(check_actions(actions[t, i], sc.n_agents)[0])
            ended = term or trunc
            alone.append(_digest(*(obs[k] for k in sorted(obs)), rew, np.bool_(term), np.bool_(trunc),
                                 core.sim.state.mode))
        core.close()
        assert alone == batch[i], (i, next(t for t, (a, b) in enumerate(zip(alone, batch[i])) if a != b))


def test_with_information_decay_each_environment_keeps_a_field_of_its_own_and_observes_as_alone():
    from dataclasses import replace

    sc = replace(small_hybrid(disturbances=NOISY), decay_rate=0.01)  # one clock per field: no slabs
    with pytest.raises(ValueError, match="num_envs = 5 > max_fields = 4: a scenario with information decay"):
        rl.vector_env(sc, 5, max_fields=4)
    venv = rl.vector_env(sc, 2, seed=6)
    assert venv.slabs is None
    rng = np.random.default_rng(2)
    actions = rng.uniform(-1, 1, (8, 2, sc.n_agents, 4))
    obs, _ = venv.reset(seed=6)
    batch = [obs]
    for t in range(8):
        obs, *_ = venv.step(actions[t])
        batch.append(obs)
    venv.close()
    alone = _alone(sc, 7, actions[:, 1])
    for t in range(9):
        for k, v in batch[t].items():
            want = np.stack([alone[t][a][k] for a in sorted(alone[t], key=lambda s: int(s.split("_")[1]))])
            assert np.array_equal(v[1], want), (t, k)


def test_a_simulation_refuses_an_environment_slab_made_for_another_layout():
    from taichi_cov.step.teams import batch_field, release_batch
    from taichi_cov.step.simulation import Simulation

    slabs = batch_field(small_hybrid(), 2)
    try:
        with pytest.raises(ValueError, match="slab's field was made for another layout"):
            Simulation(small_hybrid(grid={"spacing": 0.4}), field=slabs[1])
        with Simulation(small_hybrid(), field=slabs[1]) as sim:  # the layout it was made for
            assert sim.field is slabs[1]
    finally:
        release_batch(slabs)


def test_a_closed_batch_hands_its_field_back_to_the_pool_for_the_next_one():
    # destroying a Taichi field tree makes Taichi 1.7 recompile every kernel of the process: the batch's field is
    # reused instead, with Q back at 0
    from taichi_cov import kernels as K

    venv = rl.vector_env(small_hybrid(), 3, seed=0)
    venv.reset(seed=0)
    for _ in range(5):
        venv.step(np.zeros((3, 3, 4)))
    field = venv.slabs[0].field
    made = K.FIELD_POOL.fields_made
    venv.close()
    again = rl.vector_env(small_hybrid(), 3, seed=0)
    obs, _ = again.reset(seed=0)
    try:
        assert again.slabs[0].field is field and K.FIELD_POOL.fields_made == made
        assert all(s.to_numpy().max() == 0 for s in again.slabs) and obs["deficit"].max() == 1.0
    finally:
        again.close()


def test_when_the_joint_tracker_call_fails_each_environment_calls_its_own(monkeypatch):
    # the trackers of all environments are called once together (pure_batch); a failing joint call is made
    # again per environment, which gives the same commands (and would name its own agents if it failed too)
    from controllers.lyapunov_barrier import LyapunovBarrierTracker

    sc = small_hybrid()

    def run(steps=400):
        venv = rl.vector_env(sc, 3, seed=1)
        obs, _ = venv.reset(seed=1)
        rng = np.random.default_rng(5)
        out = []
        for _ in range(steps):
            obs, rew, *_ = venv.step(rng.uniform(-1.05, 1.05, (3, sc.n_agents, 4)))
            out.append(_digest(*(obs[k] for k in sorted(obs)), rew))
        venv.close()
        return out

    joint = run()
    real = LyapunovBarrierTracker.command_batch
    calls = {"joint": 0}

    def no_joint(self, views):
        if len(views) > sc.n_agents:  # more rows than one team has: a joint call
            calls["joint"] += 1
            raise RuntimeError("no joint calls")
        return real(self, views)

    monkeypatch.setattr(LyapunovBarrierTracker, "command_batch", no_joint)
    assert run() == joint and calls["joint"] > 0
