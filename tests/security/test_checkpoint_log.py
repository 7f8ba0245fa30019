"""Issue 33, item 1: the checkpoint holds the state; what only grows is in its append-only log (deviation 100).

A run killed with SIGKILL at a chosen moment (``TAICHI_COV_KILL_AT``) — after a log chunk is appended and before
its checkpoint, while a checkpoint's temp file is written and not yet renamed, right after a checkpoint, while the
results files are written — resumes to bitwise the uninterrupted run (summary minus wall times, timeseries.csv,
coverage.npz, slices.npz). A log cut short, altered or missing is refused on resume with one line naming it.
The checkpoint's size does not grow with the run's length.
"""
from __future__ import annotations

import random
import subprocess

import numpy as np
import pytest

from hostile import cli
from small_scenarios import small_toml
from test_every_controller_resumes import _call, _run, assert_same_run

DISTURBED = """
[disturbances.dropout]
rate = 0.2
mean_duration = 2.0
[disturbances.loss]
rate = 0.02
"""
#: the kill points and the n-th time each is reached, drawn once with a fixed seed (a random moment of each kind)
_R = random.Random(33)
KILLS = [f"log-appended#{_R.randint(2, 5)}", f"before-rename:checkpoint.npz#{_R.randint(2, 5)}",
         f"renamed:checkpoint.npz#{_R.randint(2, 5)}", "before-rename:timeseries.csv", "renamed:coverage.npz",
         "before-rename:summary.json"]


@pytest.fixture(scope="module")
def scenario_and_ref(tmp_path_factory):
    d = tmp_path_factory.mktemp("ck-log")
    sc = d / "s.toml"
    sc.write_text(small_toml("ck-log", "hybrid", time={"dt": 0.2, "t_final": 12.0, "snapshot_every": 3.0},
                             extra=DISTURBED))
    _run("run", str(sc), "--out", str(d / "ref"))
    return sc, d / "ref"


@pytest.mark.parametrize("point", [k if k in (KILLS[0], KILLS[1], KILLS[3]) else pytest.param(k, marks=pytest.mark.slow)
                                   for k in KILLS])  # one of each kind unmarked (about 10 s each)
def test_a_run_killed_at_any_moment_resumes_to_the_uninterrupted_run_bitwise(scenario_and_ref, tmp_path, point,
                                                                           monkeypatch):
    import os

    sc, ref = scenario_and_ref
    out = tmp_path / "killed"
    env = dict(os.environ, TAICHI_COV_KILL_AT=point)
    proc = subprocess.run(cli("run", str(sc), "--out", str(out), "--no-progress", "--no-plots",
                              "--checkpoint-every", "2"), env=env, capture_output=True, timeout=300)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]  # killed where asked
    assert not (out / "summary.json").exists()
    if point.startswith("log-appended"):
        assert (out / "checkpoint.log").stat().st_size > 0
    _run("resume", str(out), "--checkpoint-every", "2")
    assert_same_run(ref, out)
    with np.load(ref / "slices.npz") as a, np.load(out / "slices.npz") as b:
        assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)


@pytest.fixture(scope="module")
def pristine(scenario_and_ref, tmp_path_factory):
    sc, _ = scenario_and_ref
    out = tmp_path_factory.mktemp("pristine") / "out"
    _run("run", str(sc), "--out", str(out), "--t-final", "6", "--checkpoint-every", "2")
    return out


@pytest.fixture
def checkpointed(pristine, tmp_path):
    """A copy of a run's folder checkpointed at t = 6 s (its log: three chunks and the initial sample's)."""
    import shutil

    return shutil.copytree(pristine, tmp_path / "out")


def _craft_log(out, change) -> None:
    """Rewrite ``out``'s log with ``change(lists)`` applied and its checkpoint with the new mark, as an attacker
    with the project's encoder would (every hash then matches)."""
    from taichi_cov.files.checkpoint import encode_checkpoint, read_checkpoint, scenario_digest
    from taichi_cov.files.run_logs import RunLog, read_log
    from taichi_cov.scenario import load_scenario

    digest = scenario_digest(load_scenario(out / "scenario.toml"))
    ck = out / "checkpoint.npz"
    st = read_checkpoint(ck, digest)
    lists, _ = read_log(ck, st["log"], digest)
    change(lists)
    (out / "checkpoint.log").unlink()
    st["log"] = RunLog(out / "checkpoint.log", digest).append(lists, {k: len(v) for k, v in lists.items()})
    st["grown"] = {**st["grown"], **{k: len(v) for k, v in lists.items()}}
    ck.write_bytes(encode_checkpoint(st, digest))


def test_resume_refuses_a_crafted_log_record_naming_the_log_and_the_record(checkpointed):
    _craft_log(checkpointed, lambda lists: lists["series.E"].__setitem__(1, float("nan")))
    line = _resume_fails(checkpointed)
    assert f"{checkpointed / 'checkpoint.log'}: refused: log['series.E'][1] holds nan: must be finite, >= 0" in line


def test_resume_refuses_a_log_list_without_a_rule(checkpointed):
    _craft_log(checkpointed, lambda lists: lists.__setitem__("surprise", [1.0]))
    line = _resume_fails(checkpointed)
    assert "refused: state['grown']['surprise'] is not a growing list of the state (no rule for it)" in line


def test_resume_of_a_recrafted_but_unchanged_log_is_accepted(checkpointed):
    _craft_log(checkpointed, lambda lists: None)
    code, err = _call(["resume", str(checkpointed), "--t-final", "6.4", "--no-progress", "--no-plots"])
    assert code == 0, err


def _resume_fails(out) -> str:
    code, err = _call(["resume", str(out), "--t-final", "8", "--no-progress", "--no-plots"])
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_resume_refuses_a_log_cut_short_of_its_checkpoint(checkpointed):
    log = checkpointed / "checkpoint.log"
    log.write_bytes(log.read_bytes()[:-10])
    assert f"{log}: truncated: " in _resume_fails(checkpointed)


def test_resume_refuses_an_altered_log(checkpointed):
    log = checkpointed / "checkpoint.log"
    data = bytearray(log.read_bytes())
    data[len(data) // 2] ^= 1
    log.write_bytes(bytes(data))
    assert f"{log}: its first {len(data)} bytes do not hash to the SHA-256" in _resume_fails(checkpointed)


def test_resume_refuses_a_missing_log(checkpointed):
    (checkpointed / "checkpoint.log").unlink()
    assert f"{checkpointed / 'checkpoint.log'}: missing" in _resume_fails(checkpointed)


def test_resume_cuts_the_log_back_to_its_checkpoint(checkpointed):
    log = checkpointed / "checkpoint.log"
    size = log.stat().st_size
    with open(log, "ab") as fh:  # what a process killed after an append, before its checkpoint, leaves
        fh.write(b"\0" * 100)
    from taichi_cov.scenario import load_scenario
    from taichi_cov.step.simulation import Simulation

    with Simulation(load_scenario(checkpointed / "scenario.toml")) as sim:
        sim.restore(checkpointed / "checkpoint.npz")
        assert log.stat().st_size == size and sim.time == pytest.approx(6.0)


def test_the_checkpoint_does_not_grow_with_the_run(scenario_and_ref, tmp_path):
    from taichi_cov.files.checkpoint import read_checkpoint
    from taichi_cov.scenario import load_scenario
    from taichi_cov.step.simulation import Simulation

    sc = load_scenario(scenario_and_ref[0])
    sizes, logs = [], []
    with Simulation(sc) as sim:
        for _ in range(3):
            sim.run(sim.time + 4.0)
            ck = sim.checkpoint(tmp_path / "ck.npz")
            sizes.append(ck.stat().st_size)
            logs.append((tmp_path / "ck.log").stat().st_size)
            st = read_checkpoint(ck, sim.scenario_digest)
            assert "series" not in st and "snapshots" not in st and st["grown"]["series.t"] == len(sim.series.t)
    assert logs[0] < logs[1] < logs[2]  # the records grow in the log...
    assert max(sizes) - min(sizes) < 0.05 * min(sizes)  # ...not in the checkpoint


def test_resume_refuses_a_checkpoint_of_the_previous_format_with_the_series_inside(checkpointed):
    from taichi_cov.files.checkpoint import encode_checkpoint, read_checkpoint, scenario_digest
    from taichi_cov.scenario import load_scenario

    digest = scenario_digest(load_scenario(checkpointed / "scenario.toml"))
    ck = checkpointed / "checkpoint.npz"
    st = read_checkpoint(ck, digest)
    for key in ("grown", "log", "open_deployments"):
        st.pop(key)
    st["series"] = []  # as taichi-cov wrote it before deviation 100
    ck.write_bytes(encode_checkpoint(st, digest))
    line = _resume_fails(checkpointed)
    assert f"{ck}: a checkpoint of the previous format (the time series and events inside it" in line
