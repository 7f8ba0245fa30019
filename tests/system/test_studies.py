"""Long whole runs of the built-in scenarios (marked slow: `python -m pytest -m slow`)."""
import pytest

from taichi_cov import load_scenario
from taichi_cov.step.simulation import Simulation

pytestmark = pytest.mark.slow


def test_experiment_full_40_minutes_lands_every_agent_at_the_station(arch):
    sc = load_scenario("experiment")
    sim = Simulation(sc, arch=arch)
    s = sim.run(2400.0).summary
    assert s["strandings"] == [] and s["collisions"] == 0
    assert len(s["landings"]) == 6
    assert all(rec["distance_from_O"] <= sc.automaton.eps2 for rec in s["landings"])
    assert s["error_reduction"] > 0.5


def test_hemisphere_10_reaches_95_percent_error_reduction(arch):
    """The paper's §4.3 run reached 95 % at 8438 s; with waypoint cubes truncated at each agent's
    shell (README deviation 16) we must get there within the same 9000 s, safely."""
    sim = Simulation(load_scenario("hemisphere-10"), arch=arch)
    s = sim.run(9000.0).summary
    assert s["strandings"] == [] and s["collisions"] == 0
    assert all(rec["distance_from_O"] <= sim.scenario.automaton.eps2 for rec in s["landings"])
    assert s["time_to"]["error_reduction"]["0.95"] is not None
