"""The plug-in caller on its own (issue 22): batch groups, agent order, timing counts, and messages naming the
time and step it is given, without a simulation."""
from __future__ import annotations

import numpy as np
import pytest

from taichi_cov.control import LocalViews
from taichi_cov.errors import PluginFailure
from taichi_cov.step.plugin_calls import PluginCaller


class _Batched:
    """Returns (agent, gain, 0, 0) per row; records the agents of each batch call."""

    def __init__(self, gain: float) -> None:
        self.gain = gain
        self.batches: list[list[int]] = []

    def command(self, view):
        return np.array([view.agent, self.gain, 0.0, 0.0])

    def command_batch(self, views):
        self.batches.append([int(a) for a in views.agent])
        return np.array([[a, self.gain, 0.0, 0.0] for a in views.agent])


class _Single:
    """No ``command_batch``: one call per agent."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    def command(self, view):
        self.calls.append(view.agent)
        return np.array([view.agent, -1.0, 0.0, 0.0])


class _Raises:
    def command(self, view):
        raise RuntimeError("boom")


def _views(agents) -> LocalViews:
    m, n = len(agents), 6
    return LocalViews(agent=np.asarray(agents), time=2.0, position=np.zeros((m, 3)), yaw=np.zeros(m),
                      a=np.zeros((m, 6)), e_hat=np.zeros(m), e_hat_aug=np.zeros(m), positions=np.zeros((n, 3)),
                      voltages=np.zeros(n), specs=(None,) * n)


def test_agents_are_batched_by_class_and_settings_and_each_gets_its_own_row():
    rng = np.random.default_rng(7)
    gains = rng.choice([1.0, 2.0], size=6)
    plugins = [_Batched(float(g)) for g in gains]
    single = _Single()
    plugins[3] = single
    names = ["law"] * 6
    idx = np.sort(rng.choice(6, size=5, replace=False))
    idx = np.union1d(idx, [3])
    caller = PluginCaller(None)
    out = caller.grouped("local", idx, _views(idx), names, plugins, 2.0, 5)
    assert out[:, 0].tolist() == idx.tolist()  # row k is agent idx[k]'s command
    expect = [-1.0 if i == 3 else float(gains[i]) for i in idx]
    assert out[:, 1].tolist() == expect
    assert single.calls == [3]
    batched = [i for i in idx if i != 3]
    for g in set(gains[batched]):
        members = [int(i) for i in batched if gains[i] == g]
        calls = [b for i in batched for b in plugins[i].batches]
        assert calls.count(members) == 1  # one batch per group, with that group's agents
    assert caller.controller_time["local"][1] == len(idx)  # calls count per agent
    assert caller.controller_time["tracker"] == [0.0, 0]


def test_the_groups_are_recomputed_only_when_the_instances_change():
    plugins = [_Batched(1.0), _Batched(1.0)]
    caller = PluginCaller(None)
    gid, _ = caller.batch_groups("local", ["law"] * 2, plugins)
    plugins[1].gain = 5.0  # a setting changed in place: the cached groups stand (the instances are the same)
    assert caller.batch_groups("local", ["law"] * 2, plugins)[0] is gid
    fresh = [plugins[0], _Batched(5.0)]
    assert caller.batch_groups("local", ["law"] * 2, fresh)[0].tolist() == [0, 1]


def test_a_failing_plugin_is_named_with_the_time_and_step_given_and_nothing_is_left_running():
    caller = PluginCaller(None)
    with pytest.raises(PluginFailure) as info:
        caller.call("tracker", "bad", _Raises(), None, (4,), 3.5, 8)
    msg = str(info.value)
    assert msg.startswith("controller 'bad' (tracker of agent 4) raised RuntimeError: boom at t = 3.5 s (step 8)")
    assert info.value.agents == (4,) and caller.call_started is None and caller.call_what[:3] == ("bad", "tracker", (4,))


class _OwnInterrupt:
    def command(self, view):
        raise KeyboardInterrupt("mine")


class _SignalsItself:
    def command(self, view):  # a real SIGINT arriving during the call: the user's Ctrl-C
        import os
        import signal

        os.kill(os.getpid(), signal.SIGINT)
        raise AssertionError("the SIGINT handler raises before this")


def _counting_handler():
    import signal

    from taichi_cov.errors import counts_sigint

    return signal.signal(signal.SIGINT, counts_sigint(signal.default_int_handler))


def test_a_keyboard_interrupt_the_plugin_raises_itself_is_its_failure_named():
    import signal

    previous = _counting_handler()
    try:
        with pytest.raises(PluginFailure) as info:
            PluginCaller(None).call("local", "own", _OwnInterrupt(), None, (1,), 0.4, 3)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert str(info.value).startswith("controller 'own' (local law of agent 1) raised KeyboardInterrupt: mine "
                                      "at t = 0.4 s (step 3)")


def test_a_real_sigint_during_a_plugin_call_stays_the_user_s_ctrl_c():
    import signal

    previous = _counting_handler()
    try:
        with pytest.raises(KeyboardInterrupt) as info:
            PluginCaller(None).call("local", "sig", _SignalsItself(), None, (0,), 0.0, 1)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert not isinstance(info.value, PluginFailure) and info.value.__context__ is None
