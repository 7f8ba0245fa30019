"""Issue 32 (README deviation 120): one path for one step. ``Simulation.step`` is the step of a batch of one
(:func:`taichi_cov.step.teams.step_teams`); the step's stages are private functions of that module, and no
other module calls a stage or drives a simulation's half-steps from outside."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import taichi_cov
from taichi_cov.step import teams
from taichi_cov.step.simulation import Simulation

ROOT = Path(taichi_cov.__file__).resolve().parent.parent
#: the stages of one step, as they were Simulation's methods (driven from outside by step_together) and now are
HALF_STEPS = ("_step_once", "_step_begin", "_step_end", "_step_events", "_step_partition", "_sense", "_sense_inputs",
              "_sense_outputs", "_commands", "_local_commands", "_tracker_views", "_move_begin", "_move_team",
              "_act_end")
STAGES = ("_events", "_voltages", "_partition", "_kernel_inputs", "_kernels", "_kernel_outputs", "_commands", "_plan",
          "_plugin_commands", "_motion", "_move_alone", "_end")


def _sources():
    for top in ("taichi_cov", "controllers", "benchmarks", "scripts"):
        for p in sorted((ROOT / top).rglob("*.py")):
            yield p


def test_simulation_has_no_half_steps_for_an_outside_caller():
    left = [name for name in HALF_STEPS if hasattr(Simulation, name)]
    assert not left, f"Simulation still has the half-steps {left}: the step's stages live in taichi_cov.step.teams"
    assert not hasattr(teams, "step_together")
    assert not (ROOT / "taichi_cov" / "step" / "batch_step.py").exists()


def test_the_step_module_has_every_stage_and_nothing_outside_it_calls_one():
    missing = [name for name in STAGES if not callable(getattr(teams, name, None))]
    assert not missing, missing
    own = Path(teams.__file__).resolve()
    called = set(HALF_STEPS) | set(STAGES)
    found = []
    for path in _sources():
        if path.resolve() == own:
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Attribute) and node.attr in called:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno} .{node.attr}")
            if isinstance(node, ast.ImportFrom) and node.module and node.module.endswith("teams"):
                found += [f"{path.relative_to(ROOT)}:{node.lineno} import {a.name}" for a in node.names
                          if a.name.startswith("_")]
    assert not found, "a stage of the step called outside taichi_cov.step.teams: " + "; ".join(found)


def test_simulation_step_goes_through_step_teams():
    src = Path(Simulation.__module__.replace(".", "/") + ".py")
    text = (ROOT / src).read_text()
    body = re.search(r"    def step\(self.*?\n    def ", text, re.S).group(0)
    assert "step_teams(" in body
    for name in ("rl/vector.py", "studies/batch.py"):
        assert "step_teams(" in (ROOT / "taichi_cov" / name).read_text(), name
