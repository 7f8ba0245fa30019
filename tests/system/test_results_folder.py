"""Results folders: an exclusive claim, sanitised default names, a manifest, and --force that deletes only ours."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from taichi_cov.cli import CHECKPOINT, main
from taichi_cov.files.results import (LOCK_NAME, MANIFEST_NAME, FolderLock, ResultsFolderError, default_out_dir,
                                read_manifest, remove_previous_run, safe_name)
from small_scenarios import local_pair_toml


def _scenario(tmp_path: Path, t_final: float = 2.0, name: str = "sc.toml") -> Path:
    p = tmp_path / name
    p.write_text(local_pair_toml("folder-test", t_final=str(t_final)))
    return p


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "taichi_cov.cli", *args], capture_output=True, text=True, **kw)


# ----------------------------------------------------------------------------- exclusive claim
def test_a_second_run_into_the_same_out_is_refused_while_the_first_runs(tmp_path):
    sc = _scenario(tmp_path, t_final=1e5)  # runs until interrupted below
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-m", "taichi_cov.cli", "run", str(sc), "--out", str(out),
                              "--no-progress", "--no-plots"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not (out / "scenario.toml").exists() and time.time() < deadline and first.poll() is None:
            time.sleep(0.05)
        assert (out / LOCK_NAME).exists() and first.poll() is None
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == first.pid
        second = _cli("run", str(sc), "--out", str(out), "--no-progress", "--no-plots", "--t-final", "1", "--force")
        assert second.returncode == 2, second.stderr
        assert "in use by another taichi-cov command" in second.stderr and f"pid {first.pid}" in second.stderr
        assert "Traceback" not in second.stderr
        resumed = _cli("resume", str(out), "--no-progress", "--no-plots")
        assert resumed.returncode == 2 and "in use" in resumed.stderr
        assert first.poll() is None  # the first run was running all along
    finally:
        first.send_signal(signal.SIGINT)  # Ctrl-C: partial results, a checkpoint, exit 130
        _, err = first.communicate(timeout=600)
    assert first.returncode == 130, err
    assert not (out / LOCK_NAME).exists()  # released on exit
    assert json.loads((out / "summary.json").read_text())["complete"] is False


def test_a_stale_lock_of_a_dead_process_is_taken_over_with_a_notice(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename, "started": 1.0}))
    r = _cli("run", str(_scenario(tmp_path)), "--out", str(out), "--no-progress", "--no-plots")
    assert r.returncode == 0, r.stderr
    assert f"took over a stale lock of pid {dead.pid}" in r.stderr
    assert not (out / LOCK_NAME).exists() and (out / "summary.json").is_file()


def test_a_lock_of_a_live_process_on_another_host_is_respected(tmp_path):
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": 1, "host": "elsewhere.example", "started": 1.0}))
    with pytest.raises(ResultsFolderError, match="on host elsewhere.example"):
        FolderLock(tmp_path).acquire()


def test_the_lock_is_exclusive_within_one_process_and_released(tmp_path):
    with FolderLock(tmp_path / "d"):
        with pytest.raises(ResultsFolderError, match="in use"):
            FolderLock(tmp_path / "d").acquire()
    with FolderLock(tmp_path / "d"):  # free again
        (tmp_path / "d" / "x").write_text("x")
    assert not (tmp_path / "d" / LOCK_NAME).exists()


def test_a_refused_command_leaves_no_folder_behind(tmp_path):
    out = tmp_path / "a" / "b"
    with FolderLock(out):
        pass
    assert not (tmp_path / "a").exists()


# ----------------------------------------------------------------------------- default names
@pytest.mark.parametrize("name", ["../../x", "/etc/passwd", "", ".", "..", "a\nb\x00c", "\x1b[31mred", "ok-name_1.2",
                                  "ünïcødé ✓", "C:\\\\win\\path", "..." , " "])
def test_default_out_folders_stay_inside_runs(name, tmp_path):
    out = default_out_dir(name, root=tmp_path / "runs")
    assert out.parent == tmp_path / "runs"
    assert out.resolve().parent == (tmp_path / "runs").resolve()
    assert out.name not in ("", ".", "..") and "/" not in out.name and out.name.isprintable()
    assert not out.name.startswith(".")


def test_safe_name_keeps_ordinary_names():
    assert safe_name("hemisphere-10") == "hemisphere-10" and safe_name("my run 2") == "my_run_2"


def test_run_with_a_hostile_name_writes_under_runs(tmp_path):
    sc = tmp_path / "sc.toml"
    sc.write_text(local_pair_toml("../../escaped\\nname", t_final="1.0"))
    r = _cli("run", str(sc), "--no-progress", "--no-plots", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "runs" / "escaped_name" / "summary.json").is_file()
    assert not (tmp_path.parent / "escaped").exists()


# ----------------------------------------------------------------------------- manifest and --force
def test_the_manifest_lists_every_file_a_run_wrote(tmp_path):
    out = tmp_path / "out"
    r = _cli("run", str(_scenario(tmp_path)), "--out", str(out), "--no-progress", "--checkpoint-every", "1")
    assert r.returncode == 0, r.stderr
    listed = set(read_manifest(out))
    present = {p.name for p in out.iterdir()} - {MANIFEST_NAME}
    assert present <= listed, present - listed
    assert {"summary.json", "coverage.png", "trajectories.mat", "covered_voxels.ply", CHECKPOINT} <= listed


def test_force_removes_our_files_and_keeps_the_users(tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(_scenario(tmp_path)), "--out", str(out), "--no-progress"]) == 0
    (out / "notes.txt").write_text("mine")
    (out / "extra.png").write_text("mine too")
    assert (out / "trajectories.png").is_file()
    assert main(["run", str(_scenario(tmp_path)), "--out", str(out), "--no-progress", "--no-plots", "--force"]) == 0
    assert (out / "notes.txt").read_text() == "mine" and (out / "extra.png").read_text() == "mine too"
    assert not (out / "trajectories.png").exists() and not (out / "trajectories.mat").exists()
    assert (out / "summary.json").is_file()


def test_force_refuses_a_folder_of_foreign_files_without_manifest(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    (out / "summary.json").write_text("{}")
    assert main(["run", str(_scenario(tmp_path)), "--out", str(out), "--no-progress", "--force"]) == 2
    assert "did not write (thesis.tex)" in capsys.readouterr().err
    assert (out / "thesis.tex").read_text() == "years of work" and (out / "summary.json").read_text() == "{}"
    assert not (out / LOCK_NAME).exists()


def test_force_clears_an_old_format_folder_of_known_names(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    for name in ("summary.json", "coverage.png", "checkpoint.pkl", ".summary.json.abc.tmp"):
        (out / name).write_text("old")
    removed = {p.name for p in remove_previous_run(out)}
    assert removed == {"summary.json", "coverage.png", "checkpoint.pkl", ".summary.json.abc.tmp"}
    assert list(out.iterdir()) == []


def test_a_crafted_manifest_cannot_delete_outside_the_folder(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    out = tmp_path / "out"
    out.mkdir()
    (out / MANIFEST_NAME).write_text(json.dumps({"files": ["../victim.txt", str(victim), "/", ".."]}))
    remove_previous_run(out)
    assert victim.read_text() == "keep"


def test_without_force_a_non_empty_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "x").write_text("x")
    assert main(["run", str(_scenario(tmp_path)), "--out", str(out), "--no-progress"]) == 2
    assert "not empty" in capsys.readouterr().err and (out / "x").read_text() == "x"
