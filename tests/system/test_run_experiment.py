"""Short whole runs through the API and the CLI, and the invariants they must keep."""
import json

import numpy as np
import pytest

from taichi_cov import load_scenario
from taichi_cov.cli import main
from taichi_cov.files.results import RunData
from taichi_cov.step.simulation import Simulation


@pytest.fixture(scope="module")
def short_run(arch):
    sc = load_scenario("experiment").with_overrides(t_final=40.0)
    sim = Simulation(sc, arch=arch)
    E, cf = [], []
    for _ in range(40):
        sim.step(10)
        E.append(sim.E)
        cf.append(sim.covered_fraction)
    return sim, np.array(E), np.array(cf)


def test_coverage_error_never_increases_and_fractions_stay_in_range(short_run):
    sim, E, cf = short_run
    assert np.all(np.diff(E) <= 1e-9 * E[0])
    assert E[-1] < E[0]
    assert np.all((cf >= 0) & (cf <= 1))
    assert 0 < sim.error_reduction < 1


def test_incremental_error_equals_a_full_reduction(short_run):
    sim, _, _ = short_run
    e_full, covered, n = sim.field.totals()
    assert sim.E == pytest.approx(e_full * sim.vol, rel=1e-6)
    assert sim.covered == covered and n == sim.n_domain


def test_agents_stay_in_the_domain_and_apart(short_run):
    sim, _, _ = short_run
    assert np.all(sim.domain.contains(sim.pos))
    assert sim.collisions == 0
    assert sim.min_pair_distance > sim.safe_distance


def test_coverage_array_is_zero_outside_the_domain(short_run):
    sim, _, _ = short_run
    Q = sim.coverage
    assert Q.shape == sim.grid.shape
    assert np.all(Q[~sim.grid.mask] == 0) and Q[sim.grid.mask].max() > 0


def test_same_seed_gives_the_same_run(arch):
    sc = load_scenario("experiment").with_overrides(t_final=5.0)
    a, b = Simulation(sc, arch=arch), Simulation(sc, arch=arch)
    a.step(50)
    b.step(50)
    assert np.array_equal(a.pos, b.pos) and a.E == b.E
    assert np.array_equal(a.coverage, b.coverage)


def test_cli_run_writes_the_results_folder(arch, tmp_path):
    out = tmp_path / "exp"
    rc = main(["run", "experiment", "--out", str(out), "--t-final", "20", "--no-progress"])
    assert rc == 0
    for name in ("scenario.toml", "summary.json", "timeseries.csv", "coverage.npz", "coverage.png"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    for key in ("covered_fraction", "error_reduction", "time_to", "min_pair_distance", "safe_distance",
                "collisions", "steps", "sim_seconds", "wall_seconds", "arch"):
        assert key in s
    assert s["steps"] == 200 and s["collisions"] == 0 and s["error_reduction"] > 0
    z = np.load(out / "coverage.npz")  # the domain's blocks: coordinates, Q, the packed mask
    n, B = len(z["block_coords"]), int(z["block"])
    assert z["block_Q"].shape == (n, B, B, B) and z["block_mask"].size == n * B ** 3 // 8 and z["spacing"].shape == (3,)
    data = RunData(out)
    assert data.Q.shape == data.mask.shape == tuple(z["shape"]) and data.mask.sum() == np.unpackbits(z["block_mask"]).sum()
    # the resolved scenario loads back to the same values
    again = load_scenario(out / "scenario.toml")
    assert again.agents == load_scenario("experiment").agents and again.t_final == 20.0


def test_cli_refuses_to_overwrite_a_non_empty_folder(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    rc = main(["run", "experiment", "--out", str(out), "--t-final", "1", "--no-progress"])
    assert rc == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "notes.txt").read_text() == "precious"
