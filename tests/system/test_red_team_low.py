"""The red team's low-severity findings: every one a one-line error naming the field, none a silent accept."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from taichi_cov.cli import main


def _err(argv, capsys, rc=2) -> str:
    assert main(argv) == rc
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "internal error" not in err, err
    return err


def _scenario(tmp_path, text: str, name: str = "s.toml"):
    f = tmp_path / name
    f.write_text('base = "demo"\n' + text)
    return str(f)


def test_a_grid_spacing_of_1e_300_is_refused_naming_the_field(tmp_path, capsys):
    err = _err(["run", _scenario(tmp_path, "[grid]\nspacing = 1e-300\n"), "--out", str(tmp_path / "o"),
                "--no-progress"], capsys)
    assert "grid.spacing" in err and "coarser grid.spacing" in err


def test_a_persistent_level_that_overflows_is_refused_naming_it(capsys):
    err = _err(["bound", "--persistent", "persistent-hemisphere", "--level", "1e308"], capsys)
    assert "level = 1e+308" in err and "out of range" in err


def test_decay_rate_and_level_without_persistent_are_refused(capsys):
    err = _err(["bound", "--decay-rate", "0.1", "--u-max", "1", "--t-star", "100", "--radius", "20"], capsys)
    assert "--decay-rate applies only with --persistent" in err


def test_a_3000_deep_toml_array_is_a_file_error(tmp_path, capsys):
    f = tmp_path / "deep.toml"
    f.write_text("a = " + "[" * 3000 + "]" * 3000 + "\n")
    assert "nested too deeply" in _err(["plan", str(f)], capsys)
    sweep = tmp_path / "deep-sweep.toml"
    sweep.write_text(f.read_text())
    assert "nested too deeply" in _err(["sweep", str(sweep), "--out", str(tmp_path / "sw")], capsys)


@pytest.mark.parametrize("text,field", [(f"seed = {2 ** 200}\n", "seed"), ("seed = 1000000000000001\n", "seed"),
                                        ("name = false\n", "name"), ("[description]\nx = 1\n", "description")])
def test_silent_accepts_are_refused(tmp_path, capsys, text, field):
    err = _err(["plan", _scenario(tmp_path, text)], capsys)
    assert f": {field} = " in err


def test_the_largest_seed_is_accepted(tmp_path, capsys):
    assert main(["plan", _scenario(tmp_path, "seed = 1000000000000000\n")]) == 0


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("plotrun") / "demo"
    assert main(["run", "demo", "--out", str(out), "--t-final", "30", "--no-progress", "--no-plots"]) == 0
    return out


@pytest.mark.parametrize("damage,part", [
    ("garbage", "cannot be read"), ("no_j", "no j array"), ("short_q", "mask has shape"),
    ("nan", "must be finite"), ("j_far", "outside coverage.npz's grid")])
def test_plot_on_a_malformed_slices_file_names_the_file(run_dir, tmp_path, capsys, damage, part):
    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    src = d / "slices.npz"
    z = dict(np.load(src))
    if damage == "garbage":
        src.write_bytes(b"not a zip at all")
    else:
        if damage == "no_j":
            del z["j"]
        elif damage == "short_q":
            z["Q"] = z["Q"][:, :3]
        elif damage == "nan":
            z["Q"][0, 0, 0] = np.nan
        elif damage == "j_far":
            z["j"] = np.array(10 ** 6)
        np.savez(src, **z)
    capsys.readouterr()
    err = _err(["plot", str(d)], capsys)
    assert str(src) in err and part in err
