"""A run killed with SIGKILL and resumed gives the same summary and bitwise the same final Q."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from small_scenarios import small_hybrid_toml

SCENARIO = small_hybrid_toml("resume-test", 3, {"dt": 0.2, "t_final": 150.0, "log_every": 1.0,
                                                 "snapshot_every": 30.0})

WALL = ("wall_seconds", "real_time_factor", "wall_breakdown", "controllers")


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "taichi_cov.cli", *args], capture_output=True, text=True, **kw)


def _same_summary(a: dict, b: dict) -> None:
    for k in a:
        if k not in WALL:
            assert a[k] == b[k], k



def test_killed_run_resumes_to_the_same_result(tmp_path):
    sc = tmp_path / "s.toml"
    sc.write_text(SCENARIO)
    ref_dir, kill_dir = tmp_path / "ref", tmp_path / "killed"
    r = _cli("run", str(sc), "--out", str(ref_dir), "--no-progress", "--no-plots", "--checkpoint-every", "20")
    assert r.returncode == 0, r.stderr
    proc = subprocess.Popen([sys.executable, "-m", "taichi_cov.cli", "run", str(sc), "--out", str(kill_dir),
                             "--no-progress", "--no-plots", "--checkpoint-every", "20"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ck = kill_dir / "checkpoint.npz"
    deadline = time.time() + 300
    while not ck.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.3)
    if proc.poll() is not None:
        pytest.skip("the run finished before it could be killed (machine too fast)")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (kill_dir / "summary.json").exists()  # nothing partial presented as complete
    r = _cli("resume", str(kill_dir), "--no-progress", "--no-plots", "--checkpoint-every", "20")
    assert r.returncode == 0, r.stderr
    a = json.loads((ref_dir / "summary.json").read_text())
    b = json.loads((kill_dir / "summary.json").read_text())
    assert a["complete"] and b["complete"]
    _same_summary(a, b)
    with np.load(ref_dir / "coverage.npz") as za, np.load(kill_dir / "coverage.npz") as zb:
        assert za.files == zb.files and all(np.array_equal(za[k], zb[k]) for k in za.files)  # Q by block, bitwise
    assert (ref_dir / "timeseries.csv").read_text() == (kill_dir / "timeseries.csv").read_text()


def test_resume_of_a_folder_without_checkpoint_is_a_clear_error(tmp_path):
    r = _cli("resume", str(tmp_path), "--no-progress")
    assert r.returncode == 2 and "checkpoint" in r.stderr and "Traceback" not in r.stderr


def test_ctrl_c_writes_partial_results_and_a_checkpoint(tmp_path):
    sc = tmp_path / "s.toml"
    sc.write_text(SCENARIO)
    out = tmp_path / "int"
    proc = subprocess.Popen([sys.executable, "-m", "taichi_cov.cli", "run", str(sc), "--out", str(out),
                             "--no-progress", "--no-plots", "--checkpoint-every", "20"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while not (out / "checkpoint.npz").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    if proc.poll() is not None:
        pytest.skip("the run finished before it could be interrupted")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False and s["sim_seconds"] < 150.0
    r = _cli("resume", str(out), "--no-progress", "--no-plots")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text())["complete"] is True


def test_resume_into_a_folder_a_run_is_starting_in_says_it_is_in_use(tmp_path):
    # the run holds the lock before it writes scenario.toml: resume must report the lock, not missing files
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from taichi_cov.files.results import FolderLock; "
                               "FolderLock(sys.argv[1]).acquire(); print('locked', flush=True); time.sleep(60)",
                               str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        r = _cli("resume", str(tmp_path), "--no-progress")
    finally:
        holder.kill()
        holder.wait()
    assert r.returncode == 2 and "in use" in r.stderr and "no scenario.toml" not in r.stderr, r.stderr


def test_resume_of_a_finished_run_does_nothing(tmp_path):
    sc = tmp_path / "s.toml"
    sc.write_text(SCENARIO.replace("t_final = 150.0", "t_final = 10.0"))
    out = tmp_path / "run"
    assert _cli("run", str(sc), "--out", str(out), "--no-progress", "--no-plots").returncode == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    r = _cli("resume", str(out), "--no-progress")
    assert r.returncode == 0 and "already finished at t = 10 s" in r.stderr, r.stderr
    assert "->" not in r.stderr  # no start line: nothing was run again
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before


def test_a_checkpoint_of_the_previous_dense_format_is_refused_in_one_line(tmp_path):
    from taichi_cov.files.checkpoint import read_checkpoint, write_checkpoint
    from taichi_cov.files.results import RunData

    sc = tmp_path / "s.toml"
    sc.write_text(SCENARIO)
    out = tmp_path / "run"
    r = _cli("run", str(sc), "--out", str(out), "--t-final", "10", "--no-progress", "--no-plots",
             "--checkpoint-every", "5")
    assert r.returncode == 0, r.stderr
    ck = out / "checkpoint.npz"
    st = read_checkpoint(ck, None)
    field = st["field"]  # the domain's blocks: coordinates and the stored Q
    n = len(field["coords"])
    assert field["coords"].shape == (n, 3) and 0 < len(field["q"]) <= 64 * n  # Q of the domain voxels, by block
    data = RunData(out)
    assert ck.stat().st_size < 4 * len(field["q"]) + 12 * n + 200_000  # the domain, not the box
    digest = json.loads(np.load(ck)["meta"].tobytes())["scenario_digest"]
    del st["field"]
    st["Q"] = data.Q  # what taichi-cov wrote before block fields: Q dense over the bounding box
    write_checkpoint(ck, st, digest)
    before = ck.read_bytes()
    r = _cli("resume", str(out), "--t-final", "20", "--no-progress", "--no-plots")
    assert r.returncode == 2 and "previous format" in r.stderr and "dense" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert ck.read_bytes() == before  # nothing the user has is touched
