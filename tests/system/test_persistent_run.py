"""Runs with information decay: full-pass figures, persistent outputs, exact resume, the sizing bound."""
import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from taichi_cov.model import reference as ref
from taichi_cov.protocol.persistent import COLUMNS
from taichi_cov.scenario.sizing import scenario_bound
from taichi_cov.files.results import load_timeseries
from taichi_cov.scenario import load_scenario
from taichi_cov.step.simulation import Simulation


def _scenario(n=6, rate=0.01, t_final=60.0):
    base = load_scenario("persistent-hemisphere")
    ring = tuple(replace(base.agents[0], position=(6 * math.cos(a), 6 * math.sin(a), 4.0), yaw=a)
                 for a in (2 * math.pi * k / n for k in range(n)))
    return replace(base, agents=ring, decay_rate=rate, t_final=t_final, snapshot_every=0.0)


def test_decaying_run_reports_full_pass_figures_ages_and_columns(arch, tmp_path):
    sc = _scenario(t_final=40.0)
    with Simulation(sc, arch=arch) as sim:
        res = sim.run()
        Q = sim.coverage
        mask = sim.grid.mask
        # E and the covered count are those of the decayed field now, not a running sum of footprint deltas
        assert sim.E == pytest.approx(ref.coverage_error(Q, mask, sc.c_star, sim.vol), rel=1e-9)
        assert sim.covered == int(np.count_nonzero(Q[mask] >= sc.c_star))
        upd = sim.field.last_updated()
        assert np.all(upd[mask] <= sim.time + 1e-9)
        assert np.any(upd[mask] > 0) and np.any(upd[mask] == 0)  # some voxels sensed, some never yet
    p = res.summary["persistent"]
    assert p["decay_rate"] == 0.01 and p["full_passes"] == len(res.series.t)
    assert p["age_max"] == pytest.approx(sim.time) and 0 < p["age_mean"] < p["age_p95"] <= p["age_max"]
    assert p["bound"]["n_min"] == 3 and p["bound"]["held_possible"]
    res.save(tmp_path / "run")
    tmp_path = tmp_path / "run"
    ts = load_timeseries(tmp_path / "timeseries.csv")
    for col in COLUMNS:
        assert len(ts[col]) == len(ts["t"])
    assert json.loads((tmp_path / "summary.json").read_text())["persistent"]["window"] == sc.window


def test_decay_lowers_coverage_where_nobody_senses(arch):
    sc = _scenario(t_final=30.0)
    with Simulation(sc, arch=arch) as sim:
        sim.run()
        before = sim.coverage
        sim.field.footprint_step(sim._kernel_in, np.zeros(sc.n_agents, bool), np.zeros((6, 6), bool), 10.0)
        after = sim.coverage
    m = before > 0
    assert np.allclose(after[m], before[m] * np.exp(-0.01 * 10.0), rtol=1e-5)


def test_resume_with_decay_is_exact(arch, tmp_path):
    sc = _scenario(t_final=40.0)
    with Simulation(sc, arch=arch) as a:
        a.run(t_final=20.0)
        a.checkpoint(tmp_path / "ck.npz")
        a.run(t_final=40.0)
        qa, ua, sa = a.coverage, a.field.last_updated(), a.summary()
    with Simulation(sc, arch=arch) as b:
        b.restore(tmp_path / "ck.npz")
        b.run(t_final=40.0)
        qb, ub, sb = b.coverage, b.field.last_updated(), b.summary()
    assert np.array_equal(qa, qb) and np.array_equal(ua, ub)
    for key in ("error_reduction_avg", "covered_fraction_avg", "age_mean", "age_p95", "q_mean"):
        assert sa["persistent"][key] == sb["persistent"][key]


def test_below_the_bound_the_level_is_never_held(arch):
    sc = _scenario(n=2, rate=0.05, t_final=150.0)
    b = scenario_bound(sc)
    assert sc.n_agents < b.n_min
    with Simulation(sc, arch=arch) as sim:
        sim.run()
        q_mean = np.asarray(sim.series.extra["q_mean"])
        cov = np.asarray(sim.series.covered_fraction)
    assert cov.max() < 0.5  # Q >= C* everywhere is never reached, nor half of it
    # sensing balances decay at best: the mean level stays below N duty ∫S / (δ V) < C*
    q_cap = sc.n_agents * b.sensing_integral / (b.decay_rate * b.volume)
    assert q_mean.max() < q_cap < sc.c_star


def test_no_decay_means_no_persistent_outputs(arch):
    sc = replace(load_scenario("experiment"), t_final=2.0)
    with Simulation(sc, arch=arch) as sim:
        res = sim.run()
        assert not sim.decay and not hasattr(sim.field, "tq")
    assert "persistent" not in res.summary and res.series.extra == {}


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "taichi_cov.cli", *args], capture_output=True, text=True)


def test_bound_persistent_cli_exit_codes():
    ok = _cli("bound", "--persistent", "persistent-hemisphere")
    assert ok.returncode == 0 and "at least N = 3 agents" in ok.stdout
    below = _cli("bound", "--persistent", "persistent-hemisphere", "--decay-rate", "0.05")
    assert below.returncode == 1 and "is below" in below.stdout
    bad = _cli("bound", "--persistent", "persistent-hemisphere", "--radius", "3")
    assert bad.returncode == 2 and "--radius" in bad.stderr and "Traceback" not in bad.stderr
    missing = _cli("bound", "--u-max", "1")
    assert missing.returncode == 2 and "--t-star" in missing.stderr


def test_a_decay_box_map_decays_only_inside_its_box(arch):
    from taichi_cov.scenario import DecayBox

    sc = replace(_scenario(t_final=20.0), decay_rate=0.0,
                 decay_map=(DecayBox((0.0, -30.0, -1.0), (30.0, 30.0, 30.0), 0.05),))
    with Simulation(sc, arch=arch) as sim:
        assert sim.decay
        sim.run()
        before = sim.coverage
        sim.field.footprint_step(sim._kernel_in, np.zeros(sc.n_agents, bool), np.zeros((6, 6), bool), 10.0)
        after = sim.coverage
        x = sim.grid.centres()[..., 0]
    inside, outside = (before > 0) & (x > 0), (before > 0) & (x < 0)
    assert inside.any() and outside.any()
    assert np.array_equal(after[outside], before[outside])
    assert np.allclose(after[inside], before[inside] * np.exp(-0.5), rtol=1e-5)


def test_a_decaying_run_draws_its_persistent_figure(arch, tmp_path):
    from taichi_cov.pictures.plots import PERSISTENT_FIGURE, plot_run

    with Simulation(_scenario(t_final=10.0), arch=arch) as sim:
        res = sim.run()
    res.save(tmp_path / "run")
    written = plot_run(tmp_path / "run")
    assert tmp_path / "run" / PERSISTENT_FIGURE[0] in written and (tmp_path / "run" / PERSISTENT_FIGURE[0]).stat().st_size > 0
