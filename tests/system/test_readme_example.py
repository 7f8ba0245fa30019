"""The README's "Writing a controller" example runs as printed, passes the checker, and flies in a simulation."""
from __future__ import annotations

import re
import sys
import types
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from taichi_cov.control import registry
from taichi_cov.errors import ScenarioError
from taichi_cov.scenario import scenario_from_dict

README = Path(__file__).resolve().parents[2] / "README.md"


def _example() -> str:
    text = README.read_text(encoding="utf-8")
    section = re.split(r"^## Writing a controller\n", text, maxsplit=1, flags=re.M)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "the section holds one complete Python example"
    return blocks[0]


@pytest.fixture
def climb_law(monkeypatch):
    """The example as module ``readme_example``, registered as the entry point ``climb``."""
    module = types.ModuleType("readme_example")
    exec(compile(_example(), str(README), "exec"), module.__dict__)  # runs check_controller twice: raises on a problem
    monkeypatch.setitem(sys.modules, "readme_example", module)
    real = registry._eps
    ep = EntryPoint(name="climb", value="readme_example:ClimbLaw", group=registry.GROUP)
    monkeypatch.setattr(registry, "_eps", lambda: {**real(), "climb": ep})
    return module.ClimbLaw


def _scenario(settings: dict | None) -> dict:
    data = {"name": "readme-climb", "protocol": "local", "domain": {"kind": "cuboid", "size": [2.0, 2.0, 2.0]},
            "grid": {"spacing": 0.1}, "time": {"dt": 0.1, "t_final": 2.0, "log_every": 0.5},
            "controllers": {"local": "climb"}, "defaults": {"sensing_range": 0.6, "body_radius": 0.2},
            "agents": [{"position": [0.0, 0.0, 0.8]}]}
    if settings is not None:
        data["settings"] = {"climb": settings}
    return data


def test_the_readme_law_flies_as_a_registered_plug_in(climb_law):
    from taichi_cov.step.simulation import Simulation

    assert registry.find("climb", "local") is climb_law
    z = {}
    for climb in (0.0, 0.05):
        sc = scenario_from_dict(_scenario({"climb": climb}), source="readme.toml")
        with Simulation(sc) as sim:
            sim.run(sc.t_final)
            z[climb] = float(sim.agents[0].position[2])
    assert z[0.05] > z[0.0] + 0.05  # 2 s at 0.05 m/s more climb, less what saturation takes
    with pytest.raises(ScenarioError, match=r"settings\.climb .*rejected by plug-in 'climb': climb = 5.0"):
        scenario_from_dict(_scenario({"climb": 5.0}), source="readme.toml")  # refused at load, before any run
