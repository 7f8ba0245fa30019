"""The commands stage over many teams (issue 32 items 3–4): the tracker views of all teams built in one pass
(deviation 141) are bitwise each team's own, and their joint batch is what concatenating them gives."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gymnasium", reason="taichi_cov.rl needs the [rl] extra (gymnasium)")

from small_scenarios import small_hybrid  # noqa: E402

from taichi_cov import rl  # noqa: E402
from taichi_cov.control import concatenate_tracker_views  # noqa: E402
from taichi_cov.step import teams as T  # noqa: E402

_FIELDS = ("position", "yaw", "target", "target_yaw", "steer", "others", "r_others", "owner", "offsets", "r_self",
           "sensing_range", "u_max", "yaw_rate_max", "yaw_gain", "r_z_fraction", "slow_radius", "roll", "pitch",
           "team")


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _stepped_envs(n: int, seed: int, action_seed: int, steps: int):
    """The small hybrid scenario, a vector env of ``n`` teams reset with ``seed`` and stepped ``steps`` times with
    random actions, and the action generator (it goes on drawing)."""
    sc = small_hybrid()
    venv = rl.vector_env(sc, n, seed=seed)
    venv.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    for _ in range(steps):
        venv.step(rng.uniform(-1, 1, (n, sc.n_agents, 4)))
    return sc, venv, rng


def test_the_tracker_views_of_all_teams_in_one_pass_are_each_teams_own_bitwise(monkeypatch):
    real = T._tracker_views_all
    seen = {"steps": 0, "teams": 0}

    def checked(entries):
        views, joint = real(entries)
        if joint is not None:
            seen["steps"] += 1
            seen["teams"] += len(entries)
            for (team, plan), v in zip(entries, views):
                alone = T._tracker_views(team, plan)
                for name in _FIELDS:
                    assert _same(getattr(v, name), getattr(alone, name)), name
                    assert not np.asarray(getattr(v, name)).flags.writeable, name
            cat = concatenate_tracker_views(views, teams=True)
            for name in _FIELDS:
                assert _same(getattr(joint, name), getattr(cat, name)), name
        return views, joint

    monkeypatch.setattr(T, "_tracker_views_all", checked)
    from taichi_cov.step import plugin_calls as PC

    real_joint = PC._joint_call
    used = []

    def joint_call(role, members, joint=None):
        got = real_joint(role, members, joint)
        used.append(joint is not None and got is not False)  # the one-pass batch was the call's, and it worked
        return got

    monkeypatch.setattr(PC, "_joint_call", joint_call)
    venv = _stepped_envs(3, seed=2, action_seed=3, steps=150)[1]
    venv.close()
    assert sum(used) == seen["steps"]  # every step with a joint batch called the plug-in on it
    assert seen["steps"] > 10 and seen["teams"] > 2 * seen["steps"]  # several teams tracked at once, often


def _plans_same(got, want) -> None:
    for name in ("local", "track", "target", "target_yaw", "steer", "fixed", "fixed_command"):
        assert _same(getattr(got, name), getattr(want, name)), name


def test_the_command_plans_of_all_teams_in_one_pass_are_each_teams_own_bitwise():
    """Deviation 143: hybrid.command_plans (masked array operations over the stacked states) is each team's
    command_plan, on states of every mode (transfer, scan-move with sub-waypoints, sweeps, grounded)."""
    from taichi_cov.protocol.automaton import N_MODES  # noqa: F401 - (with GROUND)
    from taichi_cov.protocol.hybrid import command_plans

    sc, venv, rng = _stepped_envs(4, seed=1, action_seed=143, steps=3)
    sims = [e.sim for e in venv.envs]
    protos, states = [s.protocol for s in sims], [s.state for s in sims]
    saved = [(st.mode.copy(), st.airborne.copy(), st.wp_index.copy(), st.position.copy()) for st in states]
    try:
        for trial in range(30):
            for st in states:
                st.mode[:] = rng.integers(0, N_MODES, st.n)
                st.airborne[:] = rng.random(st.n) < 0.8
                st.wp_index[:] = rng.integers(1, st.subwaypoints.shape[1] + 2, st.n)
                st.position[:] = rng.uniform(-3, 3, (st.n, 3))
                if trial % 3 == 0:
                    st.position[0, :2] = 0.0  # on the axis: transfer yaw 0
            got = command_plans(protos, states)
            for p, st, g in zip(protos, states, got):
                _plans_same(g, p.command_plan(st))
        for st in states:  # everybody local or grounded: the quiet path
            st.mode[:] = 0
        for p, st, g in zip(protos, states, command_plans(protos, states)):
            _plans_same(g, p.command_plan(st))
    finally:
        for st, (m, a, w, pos) in zip(states, saved):
            st.mode[:], st.airborne[:], st.wp_index[:], st.position[:] = m, a, w, pos
        venv.close()


def test_the_watchdogs_of_all_teams_at_once_do_what_each_teams_watchdog_does():
    """Deviation 143: hybrid.watchdogs (the arming test over stacked modes and speeds) leaves every team's
    watchdog clock, re-plan count and state as its own watchdog would: quiet, armed, firing."""
    import copy

    from taichi_cov.protocol.hybrid import watchdogs

    sc, venv, rng = _stepped_envs(4, seed=1, action_seed=8, steps=60)
    sims = [e.sim for e in venv.envs]
    hold = sc.automaton.watchdog_time
    fired = armed = 0
    try:
        for trial in range(24):
            for s in sims:
                st = s.state
                st.mode[:] = np.where(rng.random(st.n) < 0.7, 1, rng.integers(0, 5, st.n))
                st.last_speed[:] = rng.uniform(0, 2.5 * sc.automaton.watchdog_speed, st.n)
                s.team.watchdog_since = [None, s.time, s.time - 2 * hold][trial % 3]
            keep = [(copy.deepcopy(s.state), copy.deepcopy(s.team)) for s in sims]
            args = lambda: ([s.protocol for s in sims], [s.state for s in sims], [s.team for s in sims],  # noqa: E731
                            [s.time for s in sims], [s.field.values_at for s in sims])
            watchdogs(*args(), None)
            got = [(copy.deepcopy(s.state), copy.deepcopy(s.team)) for s in sims]
            for s, (st, tm) in zip(sims, keep):
                s.state.__dict__.update(copy.deepcopy(st).__dict__)
                s.team.__dict__.update(copy.deepcopy(tm).__dict__)
                s.protocol.watchdog(s.state, s.team, s.time, s.field.values_at)
            for s, (st, tm), (st0, tm0) in zip(sims, got, keep):
                assert (tm.watchdog_since, tm.watchdog_last_t, tm.watchdog_replans) == \
                    (s.team.watchdog_since, s.team.watchdog_last_t, s.team.watchdog_replans)
                for name in ("mode", "cube", "target", "target_yaw", "wp_index"):
                    assert _same(getattr(st, name), getattr(s.state, name)), name
                fired += tm.watchdog_replans > tm0.watchdog_replans
                armed += tm.watchdog_since is not None
    finally:
        venv.close()
    assert fired > 2 and armed > fired  # the test met every branch
