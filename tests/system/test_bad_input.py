"""Issue 13, point 10 (and 3, 9): every bad input is one message and exit 2, before any work, never a traceback."""
from __future__ import annotations

import errno
import shutil
import time
from pathlib import Path

import pytest

from taichi_cov.files import results as results_mod
from taichi_cov.cli import CHECKPOINT, main
from taichi_cov.errors import ScenarioError
from taichi_cov.files.results import LOCK_NAME
from small_scenarios import local_pair_toml
from taichi_cov.scenario import MAX_STEPS, load_scenario


def write(tmp_path: Path, name: str = "sc.toml", spacing="0.5", dt="0.1", t_final="2.0", sensing="2.0",
          extra="") -> Path:
    p = tmp_path / name
    p.write_text(local_pair_toml("bad-input", spacing=spacing, dt=dt, t_final=t_final, sensing=sensing, extra=extra))
    return p


def run_cli(capsys, *argv) -> tuple[int, str]:
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse
        code = exc.code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def test_out_below_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    code, err = run_cli(capsys, "run", str(write(tmp_path)), "--out", str(tmp_path / "afile" / "sub"), "--no-progress")
    assert code == 2 and "afile exists and is not a folder" in err


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    code, err = run_cli(capsys, "run", str(write(tmp_path)), "--out", str(tmp_path / "afile"), "--no-progress")
    assert code == 2 and "is not a folder" in err and (tmp_path / "afile").read_text() == "x"


@pytest.mark.parametrize("value", ["-4", "0", "two"])
def test_bad_thread_counts_are_refused(tmp_path, capsys, value):
    code, err = run_cli(capsys, "run", str(write(tmp_path)), "--threads", value, "--out", str(tmp_path / "o"))
    assert code == 2 and f"--threads = '{value}': must be an integer >= 1" in err
    assert not (tmp_path / "o").exists()


def test_a_step_count_beyond_the_limit_is_refused_at_load(tmp_path):
    with pytest.raises(ScenarioError, match=r"time.dt = 1e-300: must be >= t_final / 1e\+08"):
        load_scenario(write(tmp_path, dt="1e-300", t_final="1.0"))
    assert load_scenario(write(tmp_path, dt="0.1", t_final=str(0.1 * MAX_STEPS))).dt == 0.1


def test_sensing_range_below_body_radius_is_refused(tmp_path):
    with pytest.raises(ScenarioError, match=r"agents\[0\].sensing_range = 0.2: must exceed the body radius"):
        load_scenario(write(tmp_path, sensing="0.2", spacing="0.05"))


@pytest.mark.parametrize("table,fragment", [("horizon = -1", "mpc.horizon = -1: must be an integer >= 1"),
                                            ("horizn = 3", "unknown key(s) horizn")])
def test_mpc_settings_are_validated_even_when_the_protocol_is_local(tmp_path, table, fragment):
    with pytest.raises(ScenarioError, match="settings.mpc") as err:
        load_scenario(write(tmp_path, extra=f"[settings.mpc]\n{table}\n"))
    assert fragment in str(err.value)


def test_settings_for_a_law_that_takes_none_are_refused(tmp_path):
    with pytest.raises(ScenarioError, match="settings.gradient.*controller 'gradient' takes no settings"):
        load_scenario(write(tmp_path, extra="[settings.gradient]\ngain = 2.0\n"))


def test_a_three_column_battery_csv_row_is_refused(tmp_path):
    csv = tmp_path / "trace.csv"
    csv.write_text("time,volts\n0,12.6\n100,11.0,5\n200,10.0\n")
    p = write(tmp_path)
    text = p.read_text().replace('protocol = "local"', 'protocol = "hybrid"')
    text += f'[battery]\ncurve = "{csv}"\nt_star = 60.0\nlifespans = [55.0]\n[automaton]\nkappa = 0.5\n'
    p.write_text(text)
    with pytest.raises(ScenarioError, match=r"line 3: .*expected two columns, time \(s\), volts; found 3"):
        load_scenario(p)


def test_a_trailing_comma_in_a_battery_csv_is_fine(tmp_path):
    from taichi_cov.protocol.battery import TraceCurve

    csv = tmp_path / "trace.csv"
    csv.write_text("0,12.6,\n100,11.0,\n200,10.0,\n")
    assert TraceCurve.from_csv(csv).v0 == 12.6


# ----------------------------------------------------------------------------- memory
def test_a_tiny_spacing_fails_fast_with_the_estimate(tmp_path, capsys):
    p = write(tmp_path, spacing="1e-5", sensing="2.0")
    t0 = time.perf_counter()
    code, err = run_cli(capsys, "run", str(p), "--out", str(tmp_path / "o"), "--no-progress")
    elapsed = time.perf_counter() - t0
    assert code == 2 and "needs ~" in err and "above the available memory" in err and "PiB" in err
    assert elapsed < 1.0, elapsed
    assert not (tmp_path / "o").exists()


def test_max_memory_lowers_the_limit(tmp_path, capsys):
    code, err = run_cli(capsys, "run", str(write(tmp_path)), "--out", str(tmp_path / "o"), "--max-memory", "1MiB")
    assert code == 2 and "above the --max-memory limit 1 MiB" in err
    code, err = run_cli(capsys, "run", str(write(tmp_path)), "--max-memory", "lots")
    assert code == 2 and "--max-memory = 'lots'" in err


def test_the_estimate_covers_the_measured_peak():
    from taichi_cov.domain import BYTES_PER_BOX_VOXEL, estimate_memory

    sc = load_scenario("hemisphere-10")
    est = estimate_memory(sc)
    assert est.shape == (80, 80, 40) and est.bytes >= BYTES_PER_BOX_VOXEL * 80 * 80 * 40


# ----------------------------------------------------------------------------- disk
def _fail_writes_of(monkeypatch, name: str, err: int):
    real = results_mod.atomic_write_bytes

    def failing(path, data, *more):  # more: a checkpoint's before_rename (deviation 119)
        if Path(path).name == name:
            raise OSError(err, __import__("os").strerror(err), str(path))
        return real(path, data, *more)

    monkeypatch.setattr(results_mod, "atomic_write_bytes", failing)


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS])
def test_a_disk_that_refuses_the_results_keeps_the_checkpoint(tmp_path, capsys, monkeypatch, err):
    out = tmp_path / "o"
    _fail_writes_of(monkeypatch, "summary.json", err)
    code, msg = run_cli(capsys, "run", str(write(tmp_path)), "--out", str(out), "--no-progress", "--no-plots",
                        "--checkpoint-every", "0.5")
    assert code == 2 and "cannot write results" in msg and __import__("os").strerror(err) in msg
    assert f"the last checkpoint {out / CHECKPOINT} is kept" in msg
    assert (out / CHECKPOINT).is_file() and not (out / LOCK_NAME).exists()
    monkeypatch.undo()
    code, msg = run_cli(capsys, "resume", str(out), "--no-progress", "--no-plots")
    assert code == 0, msg


# ----------------------------------------------------------------------------- resume
@pytest.fixture
def finished_run(tmp_path, capsys):
    out = tmp_path / "done"
    code, err = run_cli(capsys, "run", str(write(tmp_path)), "--out", str(out), "--no-progress", "--no-plots",
                        "--checkpoint-every", "1")
    assert code == 0, err
    return out


def test_resume_with_t_final_below_the_checkpoint_time_is_refused(finished_run, capsys):
    code, err = run_cli(capsys, "resume", str(finished_run), "--t-final", "0.5", "--no-progress")
    assert code == 2 and "--t-final = 0.5: must be >= the checkpoint's time t = 2 s" in err


def test_resume_extends_a_finished_run(finished_run, capsys):
    code, err = run_cli(capsys, "resume", str(finished_run), "--t-final", "3", "--no-progress", "--no-plots")
    assert code == 0, err


def test_a_checkpoint_of_another_scenario_is_refused_by_resume(finished_run, tmp_path, capsys):
    other = tmp_path / "other"
    code, err = run_cli(capsys, "run", str(write(tmp_path, "b.toml", spacing="0.4")), "--out", str(other),
                        "--no-progress", "--no-plots", "--checkpoint-every", "1")
    assert code == 0, err
    shutil.copy(other / CHECKPOINT, finished_run / CHECKPOINT)
    code, err = run_cli(capsys, "resume", str(finished_run), "--no-progress")
    assert code == 2 and "belongs to another scenario or grid" in err and str(finished_run / CHECKPOINT) in err


@pytest.mark.parametrize("damage", ["truncate", "flip", "empty", "pickle"])
def test_a_damaged_checkpoint_is_refused_by_resume(finished_run, capsys, damage):
    import pickle

    ck = finished_run / CHECKPOINT
    data = ck.read_bytes()
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":
        data = data[:100] + bytes([data[100] ^ 0x10]) + data[101:]
    elif damage == "empty":
        data = b""
    else:
        data = pickle.dumps({"version": 1})
    ck.write_bytes(data)
    code, err = run_cli(capsys, "resume", str(finished_run), "--no-progress")
    assert code == 2 and str(ck) in err


def test_an_old_pickle_checkpoint_folder_is_refused(finished_run, capsys):
    ck = finished_run / CHECKPOINT
    ck.rename(finished_run / "checkpoint.pkl")
    code, err = run_cli(capsys, "resume", str(finished_run), "--no-progress")
    assert code == 2 and "old pickle format" in err


def test_the_estimate_counts_mesh_faces(tmp_path, monkeypatch):
    import trimesh

    from taichi_cov import domain
    from taichi_cov.domain import BYTES_PER_MESH_FACE, estimate_memory

    mesh = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=3, radius=3.0).apply_translation([0, 0, 3.0]).export(mesh)
    p = write(tmp_path)
    p.write_text(p.read_text().replace('kind = "hemisphere"\nradius = 4.0', f'kind = "mesh"\npath = "{mesh}"')
                 .replace("[1.0, 0.0, 1.0]", "[1.0, 0.0, 3.0]").replace("[-1.0, 0.0, 1.0]", "[-1.0, 0.0, 3.0]"))
    sc = load_scenario(p)
    est = estimate_memory(sc)
    assert est.faces == 1280
    inside = est.domain_voxels
    assert 0 < inside < est.stored_voxels  # boundary blocks store their outside voxels too
    monkeypatch.setattr(domain, "BYTES_PER_MESH_FACE", 0)
    assert est.bytes - estimate_memory(sc).bytes == pytest.approx(BYTES_PER_MESH_FACE * 1280)


def test_a_box_past_the_fields_index_range_is_refused_before_the_grid_exists(tmp_path, capsys, monkeypatch):
    """Its block table (one int32 per 4³ box block) would pass 2^31 entries: refused with the estimate, the limit
    and what to change, even where the memory would allow it (here: a machine with 1 EiB available)."""
    from taichi_cov import domain

    monkeypatch.setattr(domain, "available_memory", lambda: 2 ** 60)
    p = write(tmp_path, spacing="0.0005", sensing="2.0")  # 16000 x 16000 x 8000 voxels: 3.2e10 blocks
    code, err = run_cli(capsys, "run", str(p), "--out", str(tmp_path / "o"), "--no-progress")
    assert code == 2 and "grid.spacing = [0.0005" in err and "needs ~" in err, err
    assert "2^31" in err and "block table" in err and "coarser grid.spacing" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_an_unknown_controller_names_the_file_the_field_and_the_nearest_name(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(local_pair_toml("bad-input", spacing=0.25, dt=0.1, t_final=1.0, sensing=1.0,
                                     extra='[controllers]\nlocal = "gradiant"\n'))
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--no-plots", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{path}: controllers.local = 'gradiant': controller 'gradiant' is not installed " \
                              "(did you mean 'gradient'? entry-point group taichi_cov.controllers" in err[0]
    assert not (tmp_path / "o").exists()
    path.write_text(local_pair_toml("bad-input", spacing=0.25, dt=0.1, t_final=1.0, sensing=1.0,
                                     extra="[controllers]\nlocal = \"paper\"\n"))
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--no-plots", "--no-progress"]) == 2
    assert f"{path}: controllers.local = 'paper': controller 'paper' has role 'tracker'; controllers.local takes " \
           "a local law" in capsys.readouterr().err


@pytest.mark.parametrize("table, key, near", [("[time]\nt_finall = 3", "time.t_finall", "t_final"),
                                              ("[defaults]\nsensing_rang = 1.0", "defaults.sensing_rang", "sensing_range"),
                                              ("seeed = 3", "seeed", "seed")])
def test_a_mistyped_key_suggests_the_nearest_allowed_one(tmp_path, table, key, near):
    path = tmp_path / "bad.toml"
    path.write_text(f'base = "demo"\n{table}\n')
    with pytest.raises(ScenarioError, match=rf"{key} = .*: unknown key; did you mean '{near}'\? allowed keys: "):
        load_scenario(str(path))
