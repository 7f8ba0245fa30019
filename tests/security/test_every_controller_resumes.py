"""Issue 31, item 1: every shipped controller checkpoints, and its resumed run is the uninterrupted one, bitwise.

``run --checkpoint-every`` to t = 2 s then ``resume --t-final 4`` gives the coverage by block, the time series
and the summary (wall times aside) of one ``run`` to 4 s, for each shipped local law (gradient, policy) and
tracker (lyapunov_barrier, its alias paper, mpc); a policy run killed with SIGKILL after its first checkpoint
and resumed does too. The policy file is a named file of the scenario, resolved against the scenario's folder
and refused on resume when replaced (deviation 86).
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hostile import LOCAL_PAIR, cli, small_toml
from taichi_cov.cli import main
from taichi_cov.scenario import load_scenario, named_files

WALL = ("wall_seconds", "real_time_factor", "wall_breakdown", "controllers", "command_wall_seconds")
POLICY = Path(__file__).resolve().parents[2] / "controllers" / "policy_default.npz"


def _call(argv) -> tuple[int, str]:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main(argv)
    return code, err.getvalue()


def _scenario(role: str, name: str) -> str:
    if role == "local":
        return small_toml("every-local", "local", agents=LOCAL_PAIR, extra=f'[controllers]\nlocal = "{name}"\n')
    return small_toml("every-tracker", "hybrid", extra=f'[controllers]\ntracker = "{name}"\n')


def _run(*args: str) -> None:
    code, err = _call([*args, "--no-progress", "--no-plots"])
    assert code == 0, err


def assert_same_run(a: Path, b: Path) -> None:
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sa["complete"] and sb["complete"]
    assert {k: v for k, v in sa.items() if k not in WALL} == {k: v for k, v in sb.items() if k not in WALL}
    with np.load(a / "coverage.npz") as za, np.load(b / "coverage.npz") as zb:
        assert za.files == zb.files and all(np.array_equal(za[k], zb[k]) for k in za.files)  # Q by block, bitwise
    assert (a / "timeseries.csv").read_text() == (b / "timeseries.csv").read_text()


@pytest.mark.parametrize("role,name", [("local", "gradient"), ("local", "policy"), ("tracker", "lyapunov_barrier"),
                                       ("tracker", "paper"), ("tracker", "mpc")])
def test_every_shipped_controller_checkpoints_and_resumes_bitwise(tmp_path, role, name):
    sc = tmp_path / "s.toml"
    sc.write_text(_scenario(role, name))
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    _run("run", str(sc), "--out", str(whole), "--t-final", "4")
    _run("run", str(sc), "--out", str(cut), "--t-final", "2", "--checkpoint-every", "1")
    assert (cut / "checkpoint.npz").is_file()
    _run("resume", str(cut), "--t-final", "4", "--checkpoint-every", "1")
    assert_same_run(whole, cut)


def test_a_policy_run_killed_after_a_checkpoint_resumes_bitwise(tmp_path, hostile_env):
    sc = tmp_path / "s.toml"
    sc.write_text(small_toml("killed-policy", "local", agents=LOCAL_PAIR, time={"dt": 0.2, "t_final": 40.0},
                             extra='[controllers]\nlocal = "policy"\n'))
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    _run("run", str(sc), "--out", str(ref))
    proc = subprocess.Popen(cli("run", str(sc), "--out", str(killed), "--no-progress", "--no-plots",
                                "--checkpoint-every", "2"), env=hostile_env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ck, deadline = killed / "checkpoint.npz", time.time() + 120
    while not ck.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.2)
    if proc.poll() is not None:
        pytest.skip("the run finished before it could be killed (machine too fast)")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert ck.is_file() and not (killed / "summary.json").exists()
    _run("resume", str(killed), "--checkpoint-every", "2")
    assert_same_run(ref, killed)


def test_the_policy_file_is_a_named_file_resolved_against_the_scenario_folder(tmp_path, monkeypatch):
    folder = tmp_path / "scen"
    folder.mkdir()
    shutil.copy(POLICY, folder / "mine.npz")
    sc_path = folder / "s.toml"
    sc_path.write_text(small_toml("named-policy", "local", agents=LOCAL_PAIR,
                                  extra='[controllers]\nlocal = "policy"\n[settings.policy]\npath = "mine.npz"\n'))
    monkeypatch.chdir(tmp_path)  # not the scenario's folder: the path is the scenario's, not the working directory's
    sc = load_scenario(sc_path)
    assert ("settings.policy.path", (folder / "mine.npz").resolve()) in named_files(sc)
    default = load_scenario(sc_path.write_text(_scenario("local", "policy")) and sc_path)
    assert ("settings.policy.path", POLICY.resolve()) in named_files(default)  # the shipped default is covered too


def test_resume_refuses_a_run_whose_policy_file_was_replaced(tmp_path):
    shutil.copy(POLICY, tmp_path / "mine.npz")
    sc_path = tmp_path / "s.toml"
    sc_path.write_text(small_toml("replaced-policy", "local", agents=LOCAL_PAIR,
                                  extra='[controllers]\nlocal = "policy"\n[settings.policy]\npath = "mine.npz"\n'))
    out = tmp_path / "out"
    _run("run", str(sc_path), "--out", str(out), "--t-final", "1", "--checkpoint-every", "0.4")
    with np.load(POLICY) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["b0"] = arrays["b0"] + 1.0  # a valid policy, other weights
    np.savez(tmp_path / "mine.npz", **arrays)
    code, err = _call(["resume", str(out), "--t-final", "2", "--no-progress", "--no-plots"])
    assert code == 2 and f"{(tmp_path / 'mine.npz').resolve()} (settings.policy.path) changed since the checkpoint" \
        in err, err
    assert len(err.strip().splitlines()) == 1


def test_every_allowed_state_class_is_named_where_it_lives():
    """A class moved to another module (issue 30's wings moved AgentSpec and Mode) would no longer be
    checkpointable: each allow-list entry names its class's own module and qualified name."""
    import importlib

    from taichi_cov.files.checkpoint import PROJECT_TYPES

    for name in PROJECT_TYPES:
        module, _, attr = name.partition(":")
        cls = getattr(importlib.import_module(module), attr)
        assert f"{cls.__module__}:{cls.__qualname__}" == name
