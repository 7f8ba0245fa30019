"""A plug-in that hangs, raises or exits, in real ``taichi-cov`` processes (signals need their own process).

The fault plug-in ``test_fault`` is installed for these processes only: a ``*.dist-info`` folder with
an entry point, on their PYTHONPATH. Its ``[settings.test_fault]`` say what it does after ``after``
calls (one call per step per agent): ``hang`` (sleep forever), ``swallow`` (sleep forever, catching
every Exception), ``raise`` (RuntimeError) or ``exit`` (``SystemExit(0)``); first it writes ``marker``.

Pinned: a second Ctrl-C stops a hung plug-in at once with partial results from the last consistent
state (the last checkpoint's); ``[controllers] call_time_limit`` stops it with an error naming it,
exit 1, partial results and the checkpoint; a plug-in's exception or ``SystemExit(0)`` is exit 1 the
same way (never exit 0); a sweep with a hung run finishes with that row failed.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from taichi_cov.files.checkpoint import read_checkpoint, scenario_digest
from taichi_cov.scenario import load_scenario

from small_scenarios import LOCAL_PAIR, small_toml

ROOT = Path(__file__).resolve().parents[2]

FAULT_PLUGIN = '''
"""test_fault: hovers and turns, then hangs / swallows / raises / exits after `after` calls."""
import time
from pathlib import Path

import numpy as np


class FaultLaw:
    role = "local"

    def __init__(self, spec, settings=None):
        s = dict(settings or {})
        self.action = str(s.get("action", "none"))
        self.after = int(s.get("after", 0))
        self.marker = str(s.get("marker", ""))
        self.calls = 0

    def command(self, view):
        self.calls += 1
        if self.action != "none" and self.calls > self.after:
            if self.marker:
                Path(self.marker).write_text(str(view.agent))
            if self.action == "hang":
                while True:
                    time.sleep(60)
            if self.action == "swallow":
                while True:
                    try:
                        time.sleep(60)
                    except Exception:  # a careless plug-in: the time limit must still stop it
                        pass
            if self.action == "raise":
                raise RuntimeError("fault plug-in exploded (injected)")
            if self.action == "exit":
                raise SystemExit(0)
        return np.array([0.0, 0.0, 0.0, 0.2])
'''

@pytest.fixture
def fault_env(tmp_path, monkeypatch):
    """Environment for a subprocess that sees this worktree's taichi_cov and the ``test_fault`` plug-in (which
    this test process sees too, to read the results back)."""
    plug = tmp_path / "plug"
    (plug / "faultplug-0.1.dist-info").mkdir(parents=True)
    (plug / "faultplug-0.1.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: faultplug\n"
                                                                "Version: 0.1\n")
    (plug / "faultplug-0.1.dist-info" / "entry_points.txt").write_text(
        "[taichi_cov.controllers]\ntest_fault = faultplug:FaultLaw\n")
    (plug / "faultplug.py").write_text(textwrap.dedent(FAULT_PLUGIN))
    monkeypatch.syspath_prepend(str(plug))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(plug), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def write_scenario(tmp_path: Path, action: str, after: int = 20, limit: float | None = None) -> tuple[Path, Path]:
    marker = tmp_path / "hung"
    p = tmp_path / "faults.toml"
    limit_line = "" if limit is None else f"call_time_limit = {limit}\n"
    p.write_text(small_toml("plugin-faults", "local", agents=[*LOCAL_PAIR, {"position": [0.0, 2.0, 2.0]}],
                            extra=f'[controllers]\nlocal = "test_fault"\n{limit_line}[settings.test_fault]\n'
                                  f'action = "{action}"\nafter = {after}\nmarker = "{marker}"\n'))
    return p, marker


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "taichi_cov.cli", *args]


def run_cli(env, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(cli(*args), env=env, capture_output=True, text=True, timeout=timeout)


def assert_partial_at_checkpoint(out: Path, scenario: Path, t: float) -> dict:
    """summary.json is partial, from time t, and the checkpoint holds that very state."""
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False
    assert s["sim_seconds"] == pytest.approx(t, abs=1e-9) and s["steps"] == round(t / 0.2)
    ck = read_checkpoint(out / "checkpoint.npz", scenario_digest(load_scenario(out / "scenario.toml")))
    assert ck["steps"] == s["steps"] and ck["time"] == s["sim_seconds"]
    assert load_scenario(scenario).name == s["scenario"]
    return s


def _default_sigint() -> None:
    """In the child before exec: Ctrl-C's default disposition (a test runner's worker may ignore SIGINT)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_a_second_ctrl_c_stops_a_hung_plugin_at_once_with_partial_results(fault_env, tmp_path):
    sc, marker = write_scenario(tmp_path, "hang", after=22)  # hangs in step 23; checkpoints every 5 steps
    out = tmp_path / "out"
    proc = subprocess.Popen(cli("run", str(sc), "--out", str(out), "--no-progress", "--no-plots",
                                "--checkpoint-every", "1"), env=fault_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)
    try:
        deadline = time.monotonic() + 240
        while not marker.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the plug-in never started hanging"
            time.sleep(0.1)
        time.sleep(0.5)  # well inside the plug-in's sleep
        proc.send_signal(signal.SIGINT)
        time.sleep(0.5)
        assert proc.poll() is None  # the first Ctrl-C waits for the step to finish (it never does)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    # the step never ends (the plug-in sleeps forever), so ending at all is "at once"; the bound only has to
    # hold on a loaded 2-core machine (6.7 s there beside a CPU-bound process, 2.5 s was the old bound)
    assert took < 20, f"the second Ctrl-C took {took:.2f} s to end the run"
    assert "Ctrl-C again to stop now" in err and "Traceback" not in err
    assert "partial results (complete: false) at t = 4 s" in err
    assert_partial_at_checkpoint(out, sc, 4.0)  # the checkpoint of step 20, not the torn step 23


@pytest.mark.parametrize("action", ["hang", "swallow"])
def test_the_call_time_limit_stops_a_hung_plugin_naming_it(fault_env, tmp_path, action):
    sc, _ = write_scenario(tmp_path, action, after=12, limit=0.5)  # hangs in step 13
    out = tmp_path / "out"
    t0 = time.monotonic()
    r = run_cli(fault_env, "run", str(sc), "--out", str(out), "--no-progress", "--checkpoint-every", "1")
    assert r.returncode == 1, r.stderr
    assert ("error: controller 'test_fault' (local law of agent 0) did not return within "
            "controllers.call_time_limit = 0.5 s at t = 2.4 s (step 13); stopped") in r.stderr
    assert "Traceback" not in r.stderr and time.monotonic() - t0 < 120
    s = assert_partial_at_checkpoint(out, sc, 2.0)  # the last checkpoint (step 10)
    assert "did not return within controllers.call_time_limit" in s["error"]
    assert not list(out.glob("*.png"))  # no figures of a failed run


@pytest.mark.parametrize("action, what", [("raise", "RuntimeError: fault plug-in exploded (injected)"),
                                          ("exit", "SystemExit: 0")])
def test_a_plugin_that_raises_or_exits_ends_the_run_with_exit_1_and_partial_results(fault_env, tmp_path, action,
                                                                                     what):
    sc, _ = write_scenario(tmp_path, action, after=7)  # fails in step 8; checkpoints at steps 5, 10, ...
    out = tmp_path / "out"
    r = run_cli(fault_env, "run", str(sc), "--out", str(out), "--no-progress", "--checkpoint-every", "1")
    assert r.returncode == 1, r.stderr
    assert f"error: controller 'test_fault' (local law of agent 0) raised {what} at t = 1.4 s (step 8)" in r.stderr
    assert "Traceback" not in r.stderr and "fix the plug-in, then `taichi-cov resume" in r.stderr
    s = assert_partial_at_checkpoint(out, sc, 1.0)
    assert what in s["error"]
    debug = run_cli(fault_env, "--debug", "run", str(sc), "--out", str(tmp_path / "dbg"), "--no-progress",
                    "--no-plots")
    assert debug.returncode == 1
    assert "Traceback" in debug.stderr and 'faultplug.py", line' in debug.stderr  # the plug-in's own frame


def test_a_plugin_failure_before_the_first_checkpoint_keeps_the_start_as_checkpoint(fault_env, tmp_path):
    sc, _ = write_scenario(tmp_path, "raise", after=2)
    out = tmp_path / "out"
    r = run_cli(fault_env, "run", str(sc), "--out", str(out), "--no-progress")  # checkpoints every 60 s
    assert r.returncode == 1 and "raised RuntimeError" in r.stderr
    assert_partial_at_checkpoint(out, sc, 0.0)
    again = run_cli(fault_env, "resume", str(out), "--no-progress")  # the plug-in is not fixed: same failure
    assert again.returncode == 1, again.stderr
    assert "(local law of agent 0) raised RuntimeError: fault plug-in exploded (injected) at t = 0.4 s (step 3)" \
        in again.stderr
    assert_partial_at_checkpoint(out, sc, 0.0)


def test_a_sweep_with_a_hung_run_finishes_with_that_row_failed(fault_env, tmp_path):
    sc, _ = write_scenario(tmp_path, "none", after=5, limit=0.5)  # "hang": in step 6 of 20
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'scenario = "{sc}"\nt_final = 4.0\nseeds = [0]\nworkers = 2\n'
                     '[parameters]\n"settings.test_fault.action" = ["none", "hang"]\n')
    out = tmp_path / "sweep-out"
    r = run_cli(fault_env, "sweep", str(sweep), "--out", str(out), timeout=300)
    assert r.returncode == 1, r.stderr
    assert "2 runs: 1 ok, 0 skipped" in r.stdout and "1 failed" in r.stdout
    rows = {row["parameters"]["settings.test_fault.action"]: row
            for row in json.loads((out / "sweep.json").read_text())["runs"]}
    assert rows["none"]["status"] == "ok"
    assert rows["hang"]["status"] == "failed"
    assert "PluginTimeout: controller 'test_fault'" in rows["hang"]["error"]
    assert "call_time_limit = 0.5 s" in rows["hang"]["error"]
