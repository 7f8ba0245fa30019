"""Issue 31, items 6, 7, 9 and 12: nothing a user gives us hangs, blows memory up or ends in an internal error.

Every file we read passes taichi_cov.files.guards first (a regular file, its size within --max-memory),
after ``base =`` resolution; every count (boxes, controllers, study values, steps) is bounded before the
work; a plug-in's leftover thread does not keep the process alive. FIFO tests run in a subprocess with a
timeout, so that a regression fails instead of hanging the suite.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import struct
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from hostile import ROOT, cli, local_scenario, toml_table
from taichi_cov.cli import main

HEMI = 'kind = "hemisphere"\nradius = 6.0'


def _call(argv) -> tuple[int, str]:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main(argv)
    return code, err.getvalue()


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _refused(code: int, err: str, *parts: str) -> None:
    assert code == 2, err
    assert "internal error" not in err and err.count("\n") == 1, err
    for part in parts:
        assert part in err, err


# ----------------------------------------------------------------------------- item 6: hangs


def test_a_mesh_path_that_is_a_fifo_is_refused_without_opening_it(tmp_path):
    os.mkfifo(tmp_path / "pipe.stl")
    sc = tmp_path / "s.toml"
    sc.write_text(local_scenario().replace(HEMI, 'kind = "mesh"\npath = "pipe.stl"'))
    r = subprocess.run(cli("plan", str(sc)), capture_output=True, text=True, timeout=120, env=_env())
    _refused(r.returncode, r.stderr, "domain.path", "FIFO", "not a regular file")


def test_a_mesh_path_that_is_a_folder_or_a_device_says_so(tmp_path):
    (tmp_path / "dir.stl").mkdir()
    for path, what in ((tmp_path / "dir.stl", "a folder"), ("/dev/zero", "a device")):
        sc = tmp_path / "s.toml"
        sc.write_text(local_scenario().replace(HEMI, f'kind = "mesh"\npath = "{path}"'))
        _refused(*_call(["plan", str(sc)]), "domain.path", what)


def test_a_policy_path_that_is_a_fifo_or_a_folder_says_so(tmp_path):
    os.mkfifo(tmp_path / "p.npz")
    (tmp_path / "d.npz").mkdir()
    code = ("from taichi_cov.model.learned import load_policy, PolicyFileError\n"
            "import sys\nfor p in sys.argv[1:]:\n"
            "    try:\n        load_policy(p)\n    except PolicyFileError as e:\n        print(e)\n")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "p.npz"), str(tmp_path / "d.npz")],
                       capture_output=True, text=True, timeout=120, env=_env())
    lines = r.stdout.splitlines()
    assert len(lines) == 2 and "FIFO" in lines[0] and "a folder" in lines[1], r.stdout + r.stderr


def test_plan_refuses_a_t_final_past_the_run_step_cap():
    _refused(*_call(["plan", "demo", "--t-final", "1e308"]), "--t-final", "steps")


def test_boxes_are_counted_before_any_pairwise_work(tmp_path):
    rows = "\n".join(f"  [{k}, 0, 0, {k + 1}, 1, 1]," for k in range(10_001))
    sc = tmp_path / "b.toml"
    sc.write_text(local_scenario().replace(HEMI, f'kind = "boxes"\nboxes = [\n{rows}\n]'))
    code, err = _call(["plan", str(sc)])
    _refused(code, err, "domain.boxes", "<10001 rows>", "at most 10000")
    assert len(err) < 400


def test_boxes_whose_arrangement_is_too_large_are_refused_before_it_is_built():
    from geometry.boxes import BoxUnion

    k = np.arange(2000, dtype=float)[:, None] * np.array([1.0, 1.1, 1.2])
    with pytest.raises(ValueError, match="cell-box tests"):
        BoxUnion(k, k + 0.5)


def test_a_plugin_thread_left_running_does_not_keep_the_process_alive(tmp_path, hostile_env):
    sc = tmp_path / "t.toml"
    sc.write_text(local_scenario("test_hostile", settings=toml_table("test_hostile", {"action": "ctor_thread"})))
    r = subprocess.run(cli("run", str(sc), "--out", str(tmp_path / "out"), "--t-final", "2", "--no-plots",
                           "--no-progress"), capture_output=True, text=True, timeout=180, env=hostile_env)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "summary.json").is_file()
    notes = [ln for ln in r.stderr.splitlines() if "non-daemon" in ln]
    assert len(notes) == 1 and "hostile-sleeper" in notes[0], r.stderr


def test_compare_counts_its_controllers_before_looking_them_up(tmp_path):
    names = ",".join(f"c{k}" for k in range(10_000))
    _refused(*_call(["compare", "demo", "--controllers", names, "--out", str(tmp_path / "o")]),
             "10000 names", "at most 64")


def test_scale_counts_its_values_before_reading_them(tmp_path):
    st = tmp_path / "study.toml"
    st.write_text("base = \"demo\"\nt_final = 1.0\nradius = [" + ", ".join(["5.0"] * 100_000) + "]\n")
    _refused(*_call(["scale", str(st), "--out", str(tmp_path / "o")]), "radius", "<100000 values>")


# ----------------------------------------------------------------------------- item 7: memory guards


def _bomb_npz(path, name: str, shape: tuple[int, ...], extra: dict | None = None) -> None:
    """An .npz whose member ``name`` states ``shape`` (float64) in its header but holds no data: the guard
    must refuse it from the header, before anything inflates."""
    import numpy.lib.format as fmt

    with zipfile.ZipFile(path, "w") as zf:
        for k, v in (extra or {}).items():
            buf = io.BytesIO()
            np.save(buf, v)
            zf.writestr(f"{k}.npy", buf.getvalue())
        buf = io.BytesIO()
        fmt.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
        zf.writestr(f"{name}.npy", buf.getvalue())


def test_a_policy_file_is_sized_from_its_headers_before_it_is_inflated(tmp_path):
    from taichi_cov.model.learned import PolicyFileError, load_policy

    _bomb_npz(tmp_path / "bomb.npz", "w0", (8, 2 ** 25))  # 2 GiB stated
    with pytest.raises(PolicyFileError, match="from their headers; not read"):
        load_policy(tmp_path / "bomb.npz")


def test_a_mesh_named_by_a_base_passes_the_mesh_header_guard(tmp_path, monkeypatch):
    import trimesh

    monkeypatch.setattr(trimesh, "load", lambda *a, **k: (_ for _ in ()).throw(AssertionError("parsed")))
    with open(tmp_path / "big.stl", "wb") as fh:
        fh.write(b"\0" * 80 + struct.pack("<I", 1_000_000))
        fh.truncate(84 + 50 * 1_000_000)
    (tmp_path / "base.toml").write_text(local_scenario().replace(HEMI, 'kind = "mesh"\npath = "big.stl"'))
    (tmp_path / "child.toml").write_text('base = "base.toml"\nname = "child"\n')
    code, err = _call(["run", str(tmp_path / "child.toml"), "--max-memory", "300MB", "--out", str(tmp_path / "o"),
                       "--no-progress"])
    _refused(code, err, "domain.path", "1000000 faces", "--max-memory")


def test_a_large_toml_base_is_refused_by_its_size_before_it_is_read(tmp_path):
    (tmp_path / "base.toml").write_text(local_scenario() + "#" * (20 * 2 ** 20) + "\n")
    (tmp_path / "child.toml").write_text('base = "base.toml"\nname = "child"\n')
    code, err = _call(["run", str(tmp_path / "child.toml"), "--max-memory", "100MB", "--out", str(tmp_path / "o"),
                       "--no-progress"])
    _refused(code, err, "base.toml", "not read", "--max-memory")


# ----------------------------------------------------------------------------- item 9: values that crashed


@pytest.mark.parametrize("argv,flag", [
    (["run", "demo", "--checkpoint-every", "1e308"], "--checkpoint-every"),
    (["check-controller", "gradient", "--call-time-limit", "1e308"], "--call-time-limit"),
    (["run", "demo", "--max-memory", "1e400GiB"], "--max-memory")])
def test_flags_past_their_range_are_refused_naming_the_flag(argv, flag, capsys):
    with pytest.raises(SystemExit) as ex:
        main(argv)
    err = capsys.readouterr().err
    assert ex.value.code == 2 and flag in err and "must be" in err, err


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("guardrun") / "r"
    sc = out.parent / "s.toml"
    sc.write_text(local_scenario())
    assert main(["run", str(sc), "--out", str(out), "--t-final", "2", "--no-progress", "--no-plots"]) == 0
    return out


def _damaged(run_dir, tmp_path, member=None, value=None, file=None, text=None):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    if member is not None:
        z = dict(np.load(d / "coverage.npz"))
        if isinstance(value, str):  # one block's coordinate of 1e9
            value = z[member].copy()
            value[0, 0] = 10 ** 9
        z[member] = value
        np.savez_compressed(d / "coverage.npz", **z)
    if file is not None:
        (d / file).write_bytes(text)
    return d


@pytest.mark.parametrize("member,value,part", [
    ("shape", np.array([2 ** 40, 2 ** 40, 2 ** 3], dtype=np.int64), "shape ="),
    ("block", np.int64(0), "block = [0]"),
    ("block_coords", "far", "block_coords must be integers in")])
def test_plot_refuses_a_coverage_file_whose_fields_do_not_fit_naming_it(run_dir, tmp_path, member, value, part):
    d = _damaged(run_dir, tmp_path, member, value)
    _refused(*_call(["plot", str(d)]), "coverage.npz", part)


def test_plot_refuses_a_block_q_bomb_from_its_header(run_dir, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    z = dict(np.load(d / "coverage.npz"))
    n = 10 ** 6
    del z["block_Q"]
    z["block_coords"] = np.zeros((n, 3), dtype=np.int32)
    _bomb_npz(d / "coverage.npz", "block_Q", (n, 4, 4, 4), extra=z)  # 512 MB stated
    _refused(*_call(["plot", str(d), "--max-memory", "200MB"]), "coverage.npz", "not read")


@pytest.mark.parametrize("file,text,part", [
    ("timeseries.csv", b"t,E\n0,zzz\n", "column 'E'"), ("timeseries.csv", b"\xff\xfe\x00garbage", "UTF-8"),
    ("summary.json", b"{not json", "not JSON")])
def test_readers_refuse_a_garbage_results_file_naming_it(run_dir, tmp_path, file, text, part):
    d = _damaged(run_dir, tmp_path, file=file, text=text)
    _refused(*_call(["report", str(d)]), file, part)


def test_a_box_domain_whose_station_is_cut_off_is_a_station_error(tmp_path):
    sc = tmp_path / "cut.toml"  # O's room is a 1 m cube, the rest of the domain far from it
    sc.write_text(local_scenario().replace(HEMI, 'kind = "boxes"\nboxes = [[-0.5, -0.5, 0, 0.5, 0.5, 1], '
                                                 '[1, -3, 0, 6, 3, 3], [-6, -3, 0, -1, 3, 3]]'))
    code, err = _call(["plan", str(sc)])
    _refused(code, err, "domain.station")


def test_an_oserror_without_a_path_names_the_folder_written(tmp_path, monkeypatch):
    import taichi_cov.cli as cli_mod

    def full(args):
        raise OSError(28, "No space left on device")

    monkeypatch.setitem(cli_mod.COMMANDS, "run", full)
    _refused(*_call(["run", "demo", "--out", str(tmp_path / "o")]), "[Errno 28]", str(tmp_path / "o"))


# ----------------------------------------------------------------------------- item 12: messages


def test_resume_of_a_run_killed_before_its_first_checkpoint_says_the_checkpoint_is_missing(run_dir, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    (d / "checkpoint.npz").unlink(missing_ok=True)
    (d / "summary.json").unlink()
    _refused(*_call(["resume", str(d)]), "checkpoint.npz", "missing")


def test_exactly_32_bases_are_accepted_and_33_refused(tmp_path):
    from taichi_cov.errors import ScenarioError
    from taichi_cov.scenario import load_scenario

    (tmp_path / "b0.toml").write_text(local_scenario())
    for k in range(1, 34):
        (tmp_path / f"b{k}.toml").write_text(f'base = "b{k - 1}.toml"\nname = "b{k}"\n')
    assert load_scenario(tmp_path / "b32.toml").name == "b32"  # 32 bases below it
    with pytest.raises(ScenarioError, match="more than 32 bases deep"):
        load_scenario(tmp_path / "b33.toml")


def test_a_random_bytes_stl_is_not_a_mesh(tmp_path):
    (tmp_path / "r.stl").write_bytes(np.random.default_rng(0).bytes(5000))
    sc = tmp_path / "s.toml"
    sc.write_text(local_scenario().replace(HEMI, 'kind = "mesh"\npath = "r.stl"'))
    code, err = _call(["plan", str(sc)])
    _refused(code, err, "domain.path", "is not a mesh")
    assert "module" not in err


def test_the_memory_limit_is_one_commands(tmp_path):
    from taichi_cov.files.guards import available_memory, memory_limit

    _call(["run", "demo", "--max-memory", "1MB", "--out", str(tmp_path / "o")])
    assert memory_limit() == pytest.approx(available_memory(), rel=0.1)
    json.dumps({})
