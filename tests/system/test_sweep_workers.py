"""Sweep workers die with the command (SIGKILL), and Ctrl-C ends a sweep at once with the table of what finished.

Both run the real ``taichi-cov sweep`` command in a subprocess (its own session, so a signal to its
process group reaches it and its workers as a terminal's Ctrl-C would).
"""
import csv
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from small_scenarios import small_toml

psutil = pytest.importorskip("psutil")

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = small_toml("sweep-workers", "local", seed=None, time={"dt": 0.2, "t_final": 20.0}, agents=[{"position": [1.0, 0.0, 1.5]}])


def _start(tmp_path: Path, body: str) -> tuple[subprocess.Popen, Path]:
    (tmp_path / "tiny.toml").write_text(SCENARIO)
    sweep = tmp_path / "sweep.toml"
    sweep.write_text('scenario = "tiny.toml"\n' + body)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-m", "taichi_cov.cli", "sweep", str(sweep), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
                            start_new_session=True)
    return proc, out


def _workers(proc: subprocess.Popen, n: int, timeout: float = 60.0) -> list:
    """The command's ``n`` task processes, once they have been running simulations for a moment."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        kids = [c for c in psutil.Process(proc.pid).children() if "resource_tracker" not in " ".join(c.cmdline())]
        if len(kids) >= n and all(time.time() - c.create_time() > 4.0 for c in kids[:n]):
            return kids
        time.sleep(0.2)
    raise AssertionError(f"no {n} workers within {timeout} s")


def _kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL whatever is left of the command's process group (workers included), then reap the command."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.communicate()


def _gone(procs: list, timeout: float) -> bool:
    _, alive = psutil.wait_procs(procs, timeout=timeout)
    return not [p for p in alive if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]


def test_sigkill_of_the_sweep_command_takes_its_workers_with_it(tmp_path):
    proc, _ = _start(tmp_path, 'workers = 2\nseeds = [0, 1]\nt_final = 1e6\n')
    try:
        kids = _workers(proc, 2)
        everyone = kids + [d for k in kids for d in k.children(recursive=True)]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        assert _gone(everyone, timeout=5.0), [p.pid for p in everyone if p.is_running()]
    finally:
        _kill_group(proc)


def test_ctrl_c_ends_the_sweep_promptly_with_the_table_of_what_finished(tmp_path):
    proc, out = _start(tmp_path, 'workers = 1\nseeds = [0]\n[parameters]\n"time.t_final" = [1.0, 1e6, 2.0]\n')
    try:
        deadline = time.monotonic() + 90
        while not (out / "t_final=1.0,seed=0" / "summary.json").is_file():  # the short run is done ...
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.2)
        kids = _workers(proc, 1)  # ... and the long one is running
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
        stdout, stderr = proc.communicate(timeout=15)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            _kill_group(proc)
    assert took < 5.0, (took, stderr)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr, stderr
    assert "interrupted: 1 of 3 runs finished" in stderr
    assert re.search(r"^t_final=1\.0,seed=0 +ok ", stdout, re.M), stdout
    assert re.search(r"^t_final=1000000\.0,seed=0 +not run ", stdout, re.M), stdout
    with open(out / "sweep.csv", newline="") as fh:
        assert [r["status"] for r in csv.DictReader(fh)] == ["ok", "not run", "not run"]
    assert _gone(kids, timeout=2.0)
