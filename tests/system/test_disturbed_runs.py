"""Disturbed whole runs (issue 17): seeded and reproducible, checkpoints bitwise, agent loss handled by the
protocol, sensor dropouts that switch S_i off, and a Monte Carlo sweep over seeds."""
import csv
import json
import tomllib

import numpy as np
import pytest
from small_scenarios import ALL_DISTURBANCES, small_hybrid_toml

from taichi_cov.protocol.automaton import Mode
from taichi_cov.cli import main
from taichi_cov.scenario import scenario_from_dict
from taichi_cov.step.simulation import Simulation
from taichi_cov.studies import comparable

BASE = small_hybrid_toml("disturb-test", 4, {"dt": 0.2, "t_final": 90.0})

ALL = ALL_DISTURBANCES


def _scenario(extra: str = "", **top):
    data = tomllib.loads(BASE + extra)
    data.update(top)
    return scenario_from_dict(data, source="disturb-test")


def _run(sc, t_final=None):
    with Simulation(sc) as sim:
        res = sim.run(t_final)
        return res, sim.coverage


def test_the_same_seed_gives_bitwise_the_same_disturbed_run():
    (a, qa), (b, qb) = _run(_scenario(ALL)), _run(_scenario(ALL))
    assert np.array_equal(qa, qb)
    assert comparable(a.summary) == comparable(b.summary)
    assert a.summary["disturbances"]["sources"] == ["battery", "gust", "noise", "dropout", "loss"]


def test_two_seeds_give_different_disturbed_runs():
    (a, qa), (b, qb) = _run(_scenario(ALL, seed=4)), _run(_scenario(ALL, seed=5))
    assert not np.array_equal(qa, qb)
    assert a.summary["disturbances"]["lifespans"] != b.summary["disturbances"]["lifespans"]


def test_a_disturbances_section_with_every_source_off_changes_nothing():
    off = "[disturbances.gust]\ntau = 4.0\n[disturbances.noise]\ncap = 0.2\n"
    (a, qa), (b, qb) = _run(_scenario(), 40.0), _run(_scenario(off), 40.0)
    assert np.array_equal(qa, qb)
    assert comparable(a.summary) == comparable(b.summary)
    assert "disturbances" not in a.summary


def test_a_disturbed_run_resumes_bitwise_from_a_checkpoint(tmp_path):
    sc = _scenario(ALL)
    whole, q_whole = _run(sc)
    with Simulation(sc) as first:
        first.run(40.0)
        first.checkpoint(tmp_path / "ck.npz")
    with Simulation(sc) as second:
        second.restore(tmp_path / "ck.npz")
        rest = second.run(sc.t_final)
        q_rest = second.coverage
    assert np.array_equal(q_whole, q_rest)
    assert comparable(whole.summary) == comparable(rest.summary)


def test_a_lost_agent_is_out_for_good_and_the_team_re_partitions():
    sc = _scenario("[disturbances.loss]\nagents = [0]\ntimes = [30.0]\n")
    with Simulation(sc) as sim:
        sim.run(30.0)
        assert sim.airborne[0]
        sim.step(1)
        st = sim.state
        assert st.lost[0] and not st.airborne[0] and st.mode[0] == int(Mode.GROUND)
        assert np.all(st.shell[0] == 0.0)  # out of the partition
        res = sim.run(sc.t_final)
        modes = res.series.mode if hasattr(res.series, "mode") else None
        d = res.summary["disturbances"]
    loss = d["losses"][0]
    assert loss["agent"] == 0 and loss["time"] == pytest.approx(30.0) and loss["airborne"]
    assert loss["theorem4"]["n"] == 2 and loss["theorem4"]["feasible"]
    assert loss["schedule_period"] == pytest.approx(30.0)  # T*/(N − 1)
    assert d["repartitions"][0]["time"] == pytest.approx(30.0)
    assert d["repartitions"][0]["after_loss_of"] == [0]
    assert 0 not in d["repartitions"][0]["airborne"]
    deps0 = [r for r in res.summary["deployments"] if r["agent"] == 0]
    assert len(deps0) == 1 and deps0[0]["lost"] and deps0[0]["landing"] == pytest.approx(30.0)
    assert not deps0[0]["landed_at_O"]
    later = [r for r in res.summary["deployments"] if r["takeoff"] > 30.0]
    assert later and all("retimed_takeoff" in r for r in later)
    if modes is not None:
        t = np.asarray(res.series.t)
        assert np.all(np.asarray(modes)[t > 30.5, 0] == int(Mode.GROUND))


def test_random_losses_stop_at_max_losses():
    sc = _scenario("[disturbances.loss]\nrate = 1.0\nmax_losses = 2\n")
    res, _ = _run(sc, 60.0)
    d = res.summary["disturbances"]
    assert d["agents_lost"] == 2 and len({x["agent"] for x in d["losses"]}) == 2


def test_an_agent_senses_nothing_during_a_dropout():
    data = tomllib.loads(BASE)
    data.update(protocol="local", name="dropout-local")
    data["agents"] = [{"position": [0.0, 0.0, 2.0]}]
    data["disturbances"] = {"dropout": {"rate": 0.5, "mean_duration": 2.0}}
    sc = scenario_from_dict(data)
    off_steps = on_steps = 0
    with Simulation(sc) as sim:
        for _ in range(150):
            t, e = sim.time, sim.E
            sim.step(1)
            if t < sim.state.sensor_off_until[0]:
                assert sim.E == e  # S_i off: Q and E unchanged
                off_steps += 1
            else:
                on_steps += sim.E < e
        d = sim.summary()["disturbances"]
    assert off_steps > 10 and on_steps > 10 and d["dropout_intervals"] >= 2


def _read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_a_sweep_over_seeds_reports_distributions_and_a_band(tmp_path, capsys):
    (tmp_path / "s.toml").write_text(BASE + ALL)
    (tmp_path / "sweep.toml").write_text('scenario = "s.toml"\nt_final = 30.0\nseeds = {start = 0, stop = 3}\n')
    out = tmp_path / "out"
    assert main(["sweep", str(tmp_path / "sweep.toml"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "over seeds" in text and "min_pair_distance" in text
    runs = _read_csv(out / "sweep.csv")
    stats = {r["figure"]: r for r in _read_csv(out / "sweep_stats.csv")}
    x = np.array([float(r["error_reduction"]) for r in runs])
    s = stats["error_reduction"]
    assert int(s["n"]) == int(s["runs"]) == 3
    assert float(s["mean"]) == pytest.approx(x.mean())
    assert float(s["std"]) == pytest.approx(x.std(ddof=1))
    assert float(s["p5"]) == pytest.approx(np.percentile(x, 5))
    assert float(s["p95"]) == pytest.approx(np.percentile(x, 95))
    assert len(set(x)) == 3  # the seeds differ
    assert (out / "sweep_band.png").stat().st_size > 10_000
    doc = json.loads((out / "sweep.json").read_text())
    assert {r["figure"] for r in doc["statistics"]} >= {"t_error_reduction_0.5", "strandings", "min_pair_distance"}


def test_the_run_summary_names_the_losses_and_dropouts():
    from pathlib import Path

    from taichi_cov.cli import run_summary_text

    res, _ = _run(_scenario("[disturbances.loss]\nagents = [1]\ntimes = [20.0]\n[disturbances.dropout]\nrate = 0.2\n"), 40.0)
    text = run_summary_text(res.summary, Path("/tmp/x"))
    assert "agents lost: agent 1 at 20 s" in text
    assert f"{res.summary['disturbances']['dropout_intervals']} sensor dropout" in text
    assert "disturbances" not in run_summary_text(_run(_scenario(), 10.0)[0].summary, Path("/tmp/x"))


def test_adding_a_source_leaves_the_other_sources_draws_unchanged():
    gust = "[disturbances.gust]\nsigma = 0.2\ntau = 3.0\ncap = 0.3\n[disturbances.battery]\nspread = 3.0\n"
    more = gust + "[disturbances.noise]\nsigma = 0.05\n[disturbances.dropout]\nrate = 0.05\n"
    with Simulation(_scenario(gust)) as a, Simulation(_scenario(more)) as b:
        a.run(20.0)
        b.run(20.0)
        assert np.array_equal(a.state.gust, b.state.gust)  # the same OU paths
        assert not np.array_equal(a.state.position, b.state.position)  # though the runs differ
        la = [r["lifespan"] for r in a.team.deployments]
        lb = [r["lifespan"] for r in b.team.deployments]
        assert la and la == lb[:len(la)]
