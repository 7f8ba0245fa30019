"""A plug-in's bad command ends the run with one message naming the plug-in, its role, agent(s) and the step."""
from __future__ import annotations

import numpy as np
import pytest
from small_scenarios import small_hybrid

from taichi_cov.errors import PluginError
from taichi_cov.step.simulation import Simulation

BAD = {"nan": [np.nan, 0, 0, 0], "inf": [np.inf, 0, 0, 0], "none": None, "string": "fast", "five": [0, 0, 0, 0, 0],
       "object": [object(), 0, 0, 0], "huge": np.zeros(10 ** 6), "generator": (x for x in range(4)),
       "nested": [[0, 0], [0, 0]], "dict": {"u": 0}}


class _Returns:
    def __init__(self, value):
        self.value = value

    def command(self, view):
        return self.value

    def command_batch(self, views):
        return self.value


@pytest.fixture(scope="module")
def sim():
    with Simulation(small_hybrid(), arch="cpu") as s:
        s.step(3)
        yield s


@pytest.mark.parametrize("kind", sorted(BAD))
def test_a_bad_command_names_role_agent_and_step(sim, kind):
    with pytest.raises(PluginError) as info:
        sim.call_controller("tracker", "bad_law", _Returns(BAD[kind]), None, (2,))
    msg = str(info.value)
    assert msg.startswith("controller 'bad_law' (tracker of agent 2) returned ")
    assert msg.endswith(f"expected 4 finite numbers (u, v, w, s) at t = {sim.time:g} s (step {sim.steps + 1})")
    assert len(msg) < 400 and "\n" not in msg


@pytest.mark.parametrize("value,part", [(np.zeros((2, 4)), "expected a (3, 4) array"),
                                        (np.array([[0, 0, 0, 0], [0, np.nan, 0, 0], [0, 0, 0, 0]]),
                                         "(row 1, agent 4)"),
                                        ((r for r in range(3)), "expected a (3, 4) array")])
def test_a_bad_batch_names_the_agents_and_the_step(sim, value, part):
    with pytest.raises(PluginError) as info:
        sim.call_controller_batch("local", "bad_law", _Returns(value), [None] * 3, (0, 4, 5))
    msg = str(info.value)
    assert "controller 'bad_law' (local law of agents 0, 4, 5) returned" in msg and part in msg
    assert msg.endswith(f"at t = {sim.time:g} s (step {sim.steps + 1})") and len(msg) < 400
