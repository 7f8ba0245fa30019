"""Nothing a user gives the learning API breaks it (issue 31, items 4, 5, 11; README deviations 89, 90).

A closed environment refuses reset and step (its coverage field is back in the pool, the next environment's);
a batch whose memory estimate passes the limit is refused before anything is allocated; seeds, actions and
options that are no integers or real numbers (a bool, 1.5, "7", a complex number, None) are refused naming the
argument, as NaN and wrong shapes are.
"""
from __future__ import annotations

import re

import numpy as np
import pytest

pytest.importorskip("gymnasium", reason="taichi_cov.rl needs the [rl] extra (gymnasium)")
pytest.importorskip("pettingzoo", reason="taichi_cov.rl needs the [rl] extra (pettingzoo)")

from small_scenarios import small_hybrid  # noqa: E402

from taichi_cov import rl  # noqa: E402
from taichi_cov.rl import vector as V  # noqa: E402

N = 3  # agents of small_hybrid


def _make(kind: str, **kw):
    sc = small_hybrid()
    if kind == "vector":
        return rl.vector_env(sc, 2, seed=0, **kw)
    return getattr(rl, f"{kind}_env")(sc, seed=0, **kw)


def _zero(kind: str, env):
    if kind == "vector":
        return np.zeros((2, N, 4))
    if kind == "team":
        return np.zeros((N, 4))
    return {a: np.zeros(4) for a in env.possible_agents}


# ---------------------------------------------------------------- item 4: the environment's life
def test_a_closed_batch_refuses_reset_and_step_and_the_next_batch_senses_alone():
    # before: v1.close(); v1.reset() put v1 back on the field the pool then gave v2, and v2's sensing
    # appeared in v1's observations
    sc = small_hybrid()
    v1 = rl.vector_env(sc, 2, seed=0)
    v1.reset(seed=0)
    v1.close()
    with pytest.raises(RuntimeError, match=r"reset\(\) after close\(\).*make a new environment"):
        v1.reset()
    with pytest.raises(RuntimeError, match=r"step\(\) after close\(\)"):
        v1.step(np.zeros((2, N, 4)))
    v1.close()  # closing twice is allowed
    v2 = rl.vector_env(sc, 2, seed=0)
    try:
        v2.reset(seed=0)
        for _ in range(3):
            obs, *_ = v2.step(np.zeros((2, N, 4)))
        assert obs["deficit"].min() < 1.0  # v2 senses
        assert all(e.sim is None for e in v1.envs) and all(e.sim is not None for e in v2.envs)
        with pytest.raises(RuntimeError, match=r"reset\(\) after close\(\)"):
            v1.reset(seed=0)
    finally:
        v2.close()


@pytest.mark.parametrize("kind", ["vector", "parallel", "team"])
def test_step_before_reset_is_a_runtime_error_not_an_attribute_error(kind):
    env = _make(kind)
    try:
        with pytest.raises(RuntimeError, match=r"step\(\) before reset\(\): call reset\(\) first"):
            env.step(_zero(kind, env))
    finally:
        env.close()


@pytest.mark.parametrize("kind", ["parallel", "team"])
def test_a_closed_single_environment_refuses_reset_and_step(kind):
    env = _make(kind)
    env.reset(seed=0)
    env.step(_zero(kind, env))
    env.close()
    env.close()  # twice is allowed (Gymnasium's checker asks for it)
    assert env.core.sim is None
    with pytest.raises(RuntimeError, match=r"step\(\) after close\(\)"):
        env.step(_zero(kind, env))
    with pytest.raises(RuntimeError, match=r"reset\(\) after close\(\)"):
        env.reset(seed=1)
    assert env.core.sim is None  # nothing was built


# ---------------------------------------------------------------- item 5: a batch's memory
def test_a_batch_above_max_memory_is_refused_naming_num_envs_the_estimate_and_the_limit():
    from taichi_cov import kernels as K

    made = K.FIELD_POOL.fields_made
    with pytest.raises(ValueError, match=r"^num_envs = 1000: 1000 environments of small-hybrid need an estimated "
                                         r"~[0-9.]+ [MG]iB \(~[0-9.]+ KiB each\), above the max_memory limit "
                                         r"977 KiB: lower num_envs$") as info:
        rl.vector_env(small_hybrid(), 1000, max_memory=1e6)
    assert not isinstance(info.value, MemoryError)
    assert K.FIELD_POOL.fields_made == made  # refused before any field was made


def test_a_batch_above_the_available_memory_is_refused(monkeypatch):
    monkeypatch.setattr(V, "available_memory", lambda: 300 * 2 ** 20)
    with pytest.raises(ValueError, match=r"num_envs = 20000: .* above the available memory 300 MiB: lower num_envs"):
        rl.vector_env(small_hybrid(), 20000)
    with pytest.raises(ValueError, match=r"above the available memory 300 MiB"):  # max_memory cannot raise it
        rl.vector_env(small_hybrid(), 20000, max_memory=2 ** 40)


def test_the_batch_estimate_grows_by_one_environments_share_per_environment():
    from taichi_cov.scenario import load_scenario

    demo = load_scenario("demo")
    one, per_env = V.estimate_batch_memory(demo, 1)
    many, per_env2 = V.estimate_batch_memory(demo, 20001)
    assert per_env2 == per_env and many - one == pytest.approx(20000 * per_env, rel=1e-12)
    # measured (psutil RSS): ~0.43 MiB per environment of demo at B = 90, 0.66 MiB at B = 512 (benchmarks/rl.py
    # --memory 8,512); 20 000 of them passed 3 GB and kept growing
    assert 0.4 * 2 ** 20 < per_env < 2 * 2 ** 20 and many > 8e9
    # with information decay every environment has a field and a grid of its own: a run's grid part more
    _, alone = V.estimate_batch_memory(demo, 4, shared=False)
    assert alone > per_env


@pytest.mark.parametrize("bad", [0, -1, True, "2GiB", float("nan"), float("inf")])
def test_a_bad_max_memory_is_refused(bad):
    with pytest.raises(ValueError, match=r"max_memory = .*: expected a number of bytes > 0"):
        rl.vector_env(small_hybrid(), 2, max_memory=bad)


# ---------------------------------------------------------------- item 11: the arguments
BAD_SEEDS = [1.5, "7", -3, True, np.float64(2.0), 10 ** 16]


@pytest.mark.parametrize("seed", BAD_SEEDS, ids=repr)
def test_a_constructors_bad_seed_is_refused_naming_it(seed):
    for make in (lambda: rl.parallel_env(small_hybrid(), seed=seed), lambda: rl.team_env(small_hybrid(), seed=seed),
                 lambda: rl.vector_env(small_hybrid(), 2, seed=seed)):
        with pytest.raises(ValueError, match=r"^seed = .*: expected an integer from 0 to 1e\+15"):
            make()


@pytest.mark.parametrize("kind", ["vector", "parallel", "team"])
def test_a_resets_bad_seed_is_refused_naming_it_and_changes_nothing(kind):
    env = _make(kind)
    try:
        obs0, _ = env.reset(seed=4)
        for seed in BAD_SEEDS:
            with pytest.raises(ValueError, match=r"^seed = .*: expected an integer from 0"):
                env.reset(seed=seed)
        if kind == "vector":
            with pytest.raises(ValueError, match=r"^seed\[1\] = '7': expected an integer from 0"):
                env.reset(seed=[1, "7"])
            with pytest.raises(ValueError, match=r"^seed = 1000000000000000: expected an integer from 0 to 1e\+15 - 1"):
                env.reset(seed=10 ** 15)  # env 1 would get 10^15 + 1
        sims = env.envs[0].sim if kind == "vector" else env.core.sim
        assert sims is not None and sims.steps == 0  # the episode of reset(seed=4) still runs
        env.step(_zero(kind, env))
    finally:
        env.close()


@pytest.mark.parametrize("option, value", [("crop", True), ("neighbours", True), ("t_final", True),
                                           ("max_cycles", True), ("reward_scale", True), ("crop", 7.0),
                                           ("t_final", 1 + 2j), ("t_final", "10")])
def test_a_bool_or_other_non_number_as_an_option_is_refused_naming_it(option, value):
    for make in (rl.parallel_env, rl.team_env):
        with pytest.raises(ValueError, match=rf"^option {option} = {re.escape(repr(value))}: expected"):
            make(small_hybrid(), **{option: value})


def test_numpy_integers_and_floats_are_options_and_num_envs_but_bools_are_not():
    env = rl.parallel_env(small_hybrid(), seed=np.int64(2), crop=np.int64(5), t_final=np.float32(2.0))
    assert env.core.options.crop == 5 and type(env.core.options.crop) is int and env.core.seed == 2
    env.close()
    with pytest.raises(ValueError, match=r"^num_envs = True: expected an integer >= 1"):
        rl.vector_env(small_hybrid(), True)
    with pytest.raises(ValueError, match=r"^max_fields = True: expected an integer >= 1"):
        rl.vector_env(small_hybrid(), 2, max_fields=True)


BAD_ACTIONS = [(np.full(4, 0.5 + 1j), "complex numbers"), (["0.5"] * 4, "strings"), (None, "None"),
               (np.ones(4, dtype=bool), "bools"), ([0.5, None, 0.0, 0.0], "Python objects"),
               ("0.5", "'0.5'")]


def test_the_parallel_envs_bad_actions_are_refused_naming_the_agent():
    env = rl.parallel_env(small_hybrid(), seed=0)
    env.reset(seed=0)
    try:
        for value, what in BAD_ACTIONS:
            acts = {a: np.zeros(4) for a in env.possible_agents}
            acts["agent_1"] = value
            with pytest.raises(rl.ActionError, match=rf"^action of agent_1: {what}"):
                env.step(acts)
        with pytest.raises(rl.ActionError, match=r"^actions: a list, expected a dict \{agent: action\}"):
            env.step([np.zeros(4)] * N)
        with pytest.raises(rl.ActionError, match=r"^actions: a NoneType, expected a dict"):
            env.step(None)
        with pytest.raises(rl.ActionError, match=r"unknown agent\(s\) 'agent_9', 0"):
            env.step({0: np.zeros(4), "agent_9": np.zeros(4)})
        assert env.core.sim.steps == 0  # nothing was stepped
        env.step({a: np.zeros(4) for a in env.possible_agents})
        assert env.core.sim.steps == 1
    finally:
        env.close()


@pytest.mark.parametrize("kind", ["vector", "team"])
def test_the_array_envs_bad_actions_are_refused_before_a_step(kind):
    env = _make(kind)
    env.reset(seed=0)
    shape = (2, N, 4) if kind == "vector" else (N, 4)
    try:
        for value, what in [(np.full(shape, 0.1 + 0j), "complex numbers"), (np.full(shape, "0.5"), "strings"),
                            (None, "None"), (np.zeros(shape, dtype=bool), "bools"),
                            ([[0.0] * 4, [0.0] * 3], "not an array of numbers")]:
            with pytest.raises(rl.ActionError, match=rf"^actions: {what}"):
                env.step(value)
        sims = [e.sim for e in env.envs] if kind == "vector" else [env.core.sim]
        assert all(s.steps == 0 for s in sims)
        env.step(np.zeros(shape, dtype=np.float32).tolist())  # a nested list of numbers is an action
        assert all(s.steps == 1 for s in sims)
    finally:
        env.close()
