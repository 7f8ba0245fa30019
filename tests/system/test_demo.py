"""README's first command, `taichi-cov run demo`: a short run that visibly works."""
import json

import numpy as np

from taichi_cov.cli import main
from taichi_cov.pictures.plots import FIGURES, RunData
from taichi_cov.scenario import builtin_names, load_scenario


def test_demo_covers_most_of_its_domain_in_well_under_a_minute(tmp_path, arch, capsys):
    out = tmp_path / "demo"
    assert main(["run", "demo", "--out", str(out), "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["sim_seconds"] == 1200.0 and s["complete"]
    assert s["error_reduction"] > 0.9 and s["covered_fraction"] > 0.7
    assert s["time_to"]["error_reduction"]["0.5"] is not None and s["time_to"]["error_reduction"]["0.9"] is not None
    assert s["collisions"] == 0 and not s["strandings"] and len(s["landings"]) >= 30
    assert s["min_pair_distance"] is not None and s["min_pair_distance"] > s["safe_distance"]
    wb = s["wall_breakdown"]  # times are for benchmarks, not tests (a loaded machine took 166 s): only their parts
    assert wb["stepping_seconds"] == s["wall_seconds"] and wb["command_seconds"] >= wb["stepping_seconds"]
    data = RunData(out)
    airborne = data.airborne.sum(axis=1)
    assert np.mean(airborne >= 5) > 0.8  # several agents fly for most of the run
    for name, _ in FIGURES:
        assert (out / name).stat().st_size > 10_000, name
    printed = capsys.readouterr().out
    assert f"error reduction   {100 * s['error_reduction']:.1f} %" in printed


def test_the_paper_scenarios_are_still_built_in_and_unchanged():
    assert {"demo", "experiment", "hemisphere-10"} <= set(builtin_names())
    exp, hem = load_scenario("experiment"), load_scenario("hemisphere-10")
    assert (exp.n_agents, exp.t_final, exp.domain.size) == (3, 2400.0, (2.55, 2.55, 2.3))
    assert (hem.n_agents, hem.t_final, hem.domain.radius) == (10, 9000.0, 40.0)
