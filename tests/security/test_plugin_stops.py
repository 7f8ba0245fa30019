"""Issue 24, case 5: a plug-in cannot hang or end the process (real ``taichi-cov`` processes).

A plug-in that catches every BaseException (the time limit's and Ctrl-C's too) or switches the SIGALRM
timer off is stopped by the watchdog: exit 1, an error naming it, partial results of the last
checkpoint (and that checkpoint). ``sys.exit`` in a constructor is a plug-in failure (exit 1, one line
naming it) for ``run`` and ``plan``; ``check-controller`` lists SystemExit, a custom BaseException and
a call past ``--call-time-limit`` as problems (exit 1, no traceback), and does not wait for a hung call.
A KeyboardInterrupt a plug-in raises itself (constructor or call) is its failure (exit 1, named); a real
SIGINT while a plug-in is being built is still the user's Ctrl-C (exit 130). The watchdog names the step.
"""
from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

from hostile import cli, local_scenario, toml_table
from taichi_cov.files.checkpoint import read_checkpoint, scenario_digest
from taichi_cov.scenario import load_scenario


def _scenario(tmp_path: Path, action: str, after: int = 20, limit: float | None = None) -> tuple[Path, Path]:
    marker = tmp_path / "misbehaving"
    p = tmp_path / "hostile.toml"
    p.write_text(local_scenario("test_hostile", limit,
                                toml_table("test_hostile", {"action": action, "after": after, "marker": str(marker)})))
    return p, marker


def _run(env, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(cli(*args), env=env, capture_output=True, text=True, timeout=timeout)


def _assert_partial_at_last_checkpoint(out: Path, t: float) -> None:
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False and s["sim_seconds"] == pytest.approx(t, abs=1e-9)
    ck = read_checkpoint(out / "checkpoint.npz", scenario_digest(load_scenario(out / "scenario.toml")))
    assert ck["steps"] == s["steps"] and ck["time"] == s["sim_seconds"]


@pytest.mark.parametrize("action", ["swallow", "cancel_alarm"])
def test_a_plugin_that_escapes_the_time_limit_is_stopped_by_the_watchdog(hostile_env, tmp_path, action):
    sc, marker = _scenario(tmp_path, action, after=20, limit=1.0)  # misbehaves in step 21 (one instance per agent)
    out = tmp_path / "out"
    t0 = time.monotonic()
    r = _run(hostile_env, "run", str(sc), "--out", str(out), "--no-progress", "--no-plots", "--checkpoint-every", "1")
    assert marker.exists()
    assert r.returncode == 1, r.stderr
    assert "controller 'test_hostile'" in r.stderr and "ignores the time limit; stopped" in r.stderr, r.stderr
    assert "(and 2 s more) at t = 4 s (step 21): it ignores" in r.stderr, r.stderr  # names the step, as the time-out
    assert "Traceback" not in r.stderr and time.monotonic() - t0 < 200
    _assert_partial_at_last_checkpoint(out, 4.0)  # the checkpoint of step 20, not the torn step 21


def test_two_ctrl_cs_stop_a_plugin_that_swallows_them(hostile_env, tmp_path):
    sc, marker = _scenario(tmp_path, "swallow", after=20)
    out = tmp_path / "out"
    proc = subprocess.Popen(cli("run", str(sc), "--out", str(out), "--no-progress", "--no-plots",
                                "--checkpoint-every", "1"), env=hostile_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 240
        while not marker.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the plug-in never started misbehaving"
            time.sleep(0.1)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)  # swallowed by the plug-in: the watchdog ends the run
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    assert ("controller 'test_hostile' (local law of agent 0) did not stop within 2 s of the second Ctrl-C at t = 4 s "
            "(step 21); stopped") in err and "Traceback" not in err, err  # the step, as the time-out message
    _assert_partial_at_last_checkpoint(out, 4.0)


def test_sys_exit_in_a_constructor_is_a_plugin_failure_named_in_one_line(hostile_env, tmp_path):
    sc, _ = _scenario(tmp_path, "ctor_exit")
    for args in (["plan", str(sc)], ["run", str(sc), "--out", str(tmp_path / "out"), "--no-progress"]):
        r = _run(hostile_env, *args)
        assert r.returncode == 1, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "controller 'test_hostile' failed to build: SystemExit: 3" in lines[0], r.stderr


@pytest.mark.parametrize("action, line", [
    ("ctor_interrupt", "controller 'test_hostile' failed to build: KeyboardInterrupt: the plug-in's own"),
    ("interrupt", "controller 'test_hostile' (local law of agent 0) raised KeyboardInterrupt: the plug-in's own at "
                  "t = 0 s (step 1)")])
def test_a_keyboard_interrupt_a_plugin_raises_is_its_failure_exit_1_named(hostile_env, tmp_path, action, line):
    """Issue 31 item 10 (deviation 95): not taken for the user's Ctrl-C (exit 130, unnamed)."""
    sc, _ = _scenario(tmp_path, action, after=0)
    r = _run(hostile_env, "run", str(sc), "--out", str(tmp_path / "out"), "--no-progress", "--no-plots")
    assert r.returncode == 1, r.stderr
    assert line in r.stderr and "interrupted" not in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_real_ctrl_c_during_a_plugins_constructor_still_exits_130(hostile_env, tmp_path):
    sc, marker = _scenario(tmp_path, "ctor_sleep")
    proc = subprocess.Popen(cli("run", str(sc), "--out", str(tmp_path / "out"), "--no-progress", "--no-plots"),
                            env=hostile_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 240
        while not marker.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the plug-in's constructor never started"
            time.sleep(0.1)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "taichi-cov: interrupted" in err and "test_hostile" not in err and "Traceback" not in err, err


@pytest.mark.parametrize("action,problem", [("exit", "raised SystemExit: 0"), ("exit_msg", "raised SystemExit: bye"),
                                            ("custom", "raised Custom: custom base exception"),
                                            ("swallow", "did not return within the call time limit of 1 s")])
def test_check_controller_reports_exits_base_exceptions_and_hangs(hostile_env, tmp_path, action, problem):
    sc, _ = _scenario(tmp_path, action, after=0)
    t0 = time.monotonic()
    r = _run(hostile_env, "check-controller", "test_hostile", "--scenario", str(sc), "--call-time-limit", "1",
             timeout=120)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "controller 'test_hostile' failed" in r.stderr and problem in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and "every check passed" not in r.stdout
    assert time.monotonic() - t0 < 100
