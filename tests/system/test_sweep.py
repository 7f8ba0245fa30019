"""A tiny seed sweep through the local process backend and through Ray gives identical summaries."""
import json

import pytest

from taichi_cov.cli import main
from taichi_cov.studies import comparable, run_sweep

SCENARIO = """
name = "sweep-test"
protocol = "hybrid"
[domain]
kind = "hemisphere"
radius = 6.0
[grid]
spacing = 0.5
[time]
dt = 0.2
t_final = 20.0
[coverage]
c_star = 3.0
[battery]
t_star = 60.0
lifespans = [55.0, 60.0]
[automaton]
eps1 = 50.0
eps2 = 0.5
kappa = 1.5
[defaults]
sensing_range = 2.5
body_radius = 0.3
mu = 20.0
u_max = 1.0
[[agents]]
[[agents]]
"""


@pytest.fixture
def scenario(tmp_path):
    p = tmp_path / "sweep.toml"
    p.write_text(SCENARIO)
    return p


def test_process_sweep_is_reproducible_and_writes_results(scenario, tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", str(scenario), "--seeds", "1,2", "--out", str(out), "--workers", "2"]) == 0
    rows = json.loads((out / "sweep.json").read_text())
    assert [r["seed"] for r in rows] == [1, 2] and (out / "seed-1" / "summary.json").is_file()
    again = run_sweep(str(scenario), [1])
    assert comparable(again[0]) == comparable(rows[0])


def test_ray_and_local_sweeps_give_identical_summaries(scenario):
    pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[sweep]')")
    local = run_sweep(str(scenario), [0, 3], executor="process")
    remote = run_sweep(str(scenario), [0, 3], executor="ray")
    assert [comparable(s) for s in local] == [comparable(s) for s in remote]


def test_bad_seeds_are_refused(scenario, tmp_path, capsys):
    assert main(["sweep", str(scenario), "--seeds", "a,b", "--out", str(tmp_path / "x")]) == 2
    assert "--seeds" in capsys.readouterr().err
