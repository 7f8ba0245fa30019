"""Monte Carlo in one process (issue 32, item 5; deviation 103): a sweep's seeds of one layout run as one batch,
each seed's results folder the files of its run alone, the statistics over seeds, and a resume after SIGKILL
that redoes no finished seed."""
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from small_scenarios import ALL_DISTURBANCES, small_hybrid_toml

from taichi_cov.cli import main
from taichi_cov.studies import comparable

ROOT = Path(__file__).resolve().parents[2]
DISTURBED = small_hybrid_toml("batch-test", 4, {"dt": 0.2, "t_final": 90.0}) + ALL_DISTURBANCES


def _write(tmp_path: Path, body: str) -> Path:
    (tmp_path / "s.toml").write_text(DISTURBED)
    p = tmp_path / "sweep.toml"
    p.write_text('scenario = "s.toml"\n' + body)
    return p


def _runs(out: Path) -> dict:
    return {r["run"]: r for r in json.loads((out / "sweep.json").read_text())["runs"]}


def _csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _same_files(a: Path, b: Path) -> None:
    """The results folder ``a`` holds what ``b`` holds: summary.json but for the wall-clock figures, timeseries.csv
    byte for byte, every array of coverage.npz bitwise, scenario.toml byte for byte."""
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert comparable(sa) == comparable(sb), a.name
    for name in ("timeseries.csv", "scenario.toml"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), (a.name, name)
    with np.load(a / "coverage.npz") as za, np.load(b / "coverage.npz") as zb:
        assert sorted(za.files) == sorted(zb.files)
        for k in za.files:
            assert za[k].dtype == zb[k].dtype and za[k].tobytes() == zb[k].tobytes(), (a.name, k)


@pytest.mark.slow
def test_each_run_of_a_batched_sweep_is_bitwise_its_run_in_a_process_of_its_own(tmp_path):
    # seeds and a disturbance parameter (which keeps the layout): the four runs are one batch
    sweep = _write(tmp_path, 't_final = 30.0\nseeds = [0, 1]\n[parameters]\n"disturbances.gust.sigma" = [0.2, 0.1]\n')
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "batch"), "--no-progress"]) == 0
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "alone"), "--no-progress", "--batch", "off"]) == 0
    batch, alone = _runs(tmp_path / "batch"), _runs(tmp_path / "alone")
    assert sorted(batch) == sorted(alone) == ["sigma=0.1,seed=0", "sigma=0.1,seed=1", "sigma=0.2,seed=0",
                                              "sigma=0.2,seed=1"]
    assert {r["batch"] for r in batch.values()} == {4} and len({r["pid"] for r in batch.values()}) == 1
    assert {r["batch"] for r in alone.values()} == {1} and len({r["pid"] for r in alone.values()}) == 4
    for name in batch:
        _same_files(tmp_path / "batch" / name, tmp_path / "alone" / name)
    assert len({batch[n]["summary"]["error_reduction"] for n in batch}) == 4  # the runs differ


def test_row_b_of_a_batch_is_bitwise_the_run_of_its_seed_alone():
    import tomllib

    from taichi_cov.scenario import scenario_from_dict
    from taichi_cov.studies.batch import run_batch
    from taichi_cov.studies.sweep import sweep_one

    base = scenario_from_dict(tomllib.loads(DISTURBED), source="batch-test")
    scs = [base.with_overrides(seed=s, t_final=12.0) for s in (3, 4, 5)]
    got = run_batch(scs, "cpu", 1)
    assert got["status"] == "ok", got.get("traceback")
    for sc, row in zip(scs, got["outcomes"]):
        alone = sweep_one(sc, "cpu", 1)["result"]
        res = row["result"]
        assert comparable(res.summary) == comparable(alone.summary), sc.seed
        for k in ("t", "E", "error_reduction", "covered_fraction", "sensed_fraction", "pos", "yaw", "mode", "voltage"):
            assert np.asarray(getattr(res.series, k)).tobytes() == np.asarray(getattr(alone.series, k)).tobytes(), k
        assert res.blocks.q.tobytes() == alone.blocks.q.tobytes() and res.blocks.coords.tobytes() == alone.blocks.coords.tobytes()
    assert len({row["result"].summary["error_reduction"] for row in got["outcomes"]}) == 3


def test_sweep_stats_give_min_median_max_of_the_time_to_each_fraction_and_the_final_values(tmp_path):
    sweep = _write(tmp_path, "t_final = 30.0\nseeds = [0, 1, 2]\n")
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "out"), "--no-progress", "--batch", "3"]) == 0
    rows = _csv(tmp_path / "out" / "sweep.csv")
    stats = {r["figure"]: r for r in _csv(tmp_path / "out" / "sweep_stats.csv")}
    figures = [f"t_{m}_{x}" for m in ("sensed", "error_reduction", "covered") for x in ("0.5", "0.8", "0.9")]
    for fig in figures + ["sensed_fraction", "error_reduction", "covered_fraction"]:
        x = np.array([float(r[fig]) for r in rows if r[fig] != ""])
        s = stats[fig]
        assert int(s["runs"]) == 3 and int(s["n"]) == len(x), fig
        if len(x):
            assert (float(s["min"]), float(s["median"]), float(s["max"])) == (x.min(), np.median(x), x.max()), fig
        else:
            assert s["min"] == s["median"] == s["max"] == "", fig
    assert int(stats["t_sensed_0.5"]["n"]) >= 1  # reached: a time-to figure the test really compares
    assert len({float(r["sensed_fraction"]) for r in rows}) == 3


def _start(sweep: Path, out: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([sys.executable, "-m", "taichi_cov.cli", "sweep", str(sweep), "--out", str(out),
                             "--no-progress", "--batch", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=sweep.parent, start_new_session=True)


@pytest.mark.slow
def test_a_sigkilled_batched_sweep_resumes_without_redoing_finished_seeds_bitwise(tmp_path):
    sweep = _write(tmp_path, "t_final = 60.0\nseeds = [0, 1, 2, 3]\n")
    out = tmp_path / "out"
    proc = _start(sweep, out)
    try:
        deadline = time.monotonic() + 120
        while not all((out / f"seed={s}" / "summary.json").is_file() for s in (0, 1)):  # the first batch is stored
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)  # the command and its worker, mid-way through the second batch
        proc.communicate()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert not (out / "seed=3" / "summary.json").is_file()  # killed before the second batch was stored
    before = {s: (out / f"seed={s}" / "summary.json").stat().st_mtime_ns for s in (0, 1)}
    again = subprocess.run([sys.executable, "-m", "taichi_cov.cli", "sweep", str(sweep), "--out", str(out),
                            "--no-progress", "--batch", "2"], capture_output=True, text=True, cwd=tmp_path,
                           env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "2 of 4 runs already done" in again.stderr, again.stderr
    assert {s: (out / f"seed={s}" / "summary.json").stat().st_mtime_ns for s in (0, 1)} == before  # not redone
    runs = _runs(out)
    assert [runs[f"seed={s}"]["status"] for s in range(4)] == ["skipped", "skipped", "ok", "ok"]
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "whole"), "--no-progress", "--batch", "off"]) == 0
    for s in range(4):
        _same_files(out / f"seed={s}", tmp_path / "whole" / f"seed={s}")


@pytest.mark.parametrize("args, says", [
    (["--batch", "0"], "--batch = '0': must be auto, off or an integer from 1 to 10000"),
    (["--batch", "many"], "--batch = 'many': must be auto, off or an integer from 1 to 10000"),
    (["--batch", "4", "--backend", "ray"], "--batch = 4: only with --backend local"),
])
def test_a_bad_batch_is_refused_in_one_line_before_any_work(tmp_path, capsys, args, says):
    sweep = _write(tmp_path, "t_final = 30.0\nseeds = [0, 1]\n")
    try:
        rc = main(["sweep", str(sweep), "--out", str(tmp_path / "out"), *args])
    except SystemExit as stop:  # argparse's refusal
        rc = stop.code
    assert rc == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) <= 2, err  # argparse's usage line and the one line
    assert says in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_a_failing_batch_runs_its_seeds_alone_and_each_reports_what_it_reports_alone(tmp_path, capsys):
    pytest.importorskip("taichi_cov_testplugin", reason="needs the test plug-ins: pip install -e tests/plugin_pkg")
    sweep = _write(tmp_path, 't_final = 10.0\nseeds = [0, 1]\n[parameters]\n"controllers.local" = ["test_badshape", '
                   '"gradient"]\n')
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "batch"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "a batch of 2 runs failed (PluginError: controller 'test_badshape'" in err and "one by one" in err
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "alone"), "--no-progress", "--batch", "off"]) == 1
    batch, alone = _runs(tmp_path / "batch"), _runs(tmp_path / "alone")
    assert [batch[n]["status"] for n in sorted(batch)] == ["ok", "ok", "failed", "failed"]
    for name in batch:
        assert batch[name]["error"] == alone[name]["error"], name
        if batch[name]["status"] == "ok":  # the other point's batch still ran as one
            assert batch[name]["batch"] == 2
            _same_files(tmp_path / "batch" / name, tmp_path / "alone" / name)


def test_a_batch_flying_the_learned_law_calls_it_once_a_step_for_all_teams_and_each_run_is_its_seed_alone(
        monkeypatch):
    # issue 32 item 4 (deviation 123): the policy law is pure_batch, so the batch evaluates every team's
    # local agents in one matrix product; each run stays bitwise its run alone
    import tomllib

    from small_scenarios import small_toml

    from controllers.policy import PolicyLaw
    from taichi_cov.scenario import scenario_from_dict
    from taichi_cov.studies.batch import run_batch
    from taichi_cov.studies.sweep import sweep_one

    text = small_toml("batch-policy", "hybrid", seed=1, time={"dt": 0.2, "t_final": 90.0},
                      extra='[controllers]\nlocal = "policy"') + ALL_DISTURBANCES
    base = scenario_from_dict(tomllib.loads(text), source="batch-policy")
    scs = [base.with_overrides(seed=s, t_final=24.0) for s in (3, 4, 5)]
    real = PolicyLaw.command_batch
    rows = []

    def counted(self, views):
        rows.append(len(set(views.team.tolist())))  # the teams whose rows this call holds
        return real(self, views)

    monkeypatch.setattr(PolicyLaw, "command_batch", counted)
    got = run_batch(scs, "cpu", 1)
    assert got["status"] == "ok", got.get("traceback")
    assert max(rows) == 3  # joint calls: the rows of all three teams in one
    for sc, row in zip(scs, got["outcomes"]):
        alone = sweep_one(sc, "cpu", 1)["result"]
        res = row["result"]
        assert comparable(res.summary) == comparable(alone.summary), sc.seed
        for k in ("t", "E", "error_reduction", "pos", "yaw", "mode", "voltage"):
            assert np.asarray(getattr(res.series, k)).tobytes() == np.asarray(getattr(alone.series, k)).tobytes(), k
        assert res.blocks.q.tobytes() == alone.blocks.q.tobytes()
    assert len({row["result"].summary["error_reduction"] for row in got["outcomes"]}) == 3
