"""Issue 24, case 2: a resumed run is the run it claims to be, files named by path included.

The scenario digest covers the SHA-256 of every file the scenario names (mesh, decay-map .npz,
battery trace CSV: ``taichi_cov.scenario.named_files``); a file replaced between run and resume is
refused, naming it.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io

import numpy as np
import pytest

from hostile import local_scenario
from taichi_cov.files.checkpoint import CheckpointError, decode_checkpoint, encode_checkpoint, scenario_digest
from taichi_cov.cli import main
from taichi_cov.scenario import load_scenario, named_files


def _call(argv) -> tuple[int, str]:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main(argv)
    return code, err.getvalue()


def _with_file(sc, field: str, path):
    if field == "domain.path":
        return dataclasses.replace(sc, domain=dataclasses.replace(sc.domain, kind="mesh", path=str(path)))
    if field == "coverage.decay_map":
        return dataclasses.replace(sc, decay_map=str(path), accumulation="continuous")
    return dataclasses.replace(sc, battery=dataclasses.replace(sc.battery, curve=str(path)))


@pytest.mark.parametrize("field,name", [("domain.path", "room.stl"), ("coverage.decay_map", "rates.npz"),
                                        ("battery.curve", "trace.csv")])
def test_a_changed_named_file_changes_the_digest_and_is_named_on_resume(tmp_path, field, name):
    base = tmp_path / "s.toml"
    base.write_text(local_scenario())
    f = tmp_path / name
    f.write_bytes(b"version one")
    sc = _with_file(load_scenario(base), field, f)
    assert (field, f.resolve()) in named_files(sc)
    before = scenario_digest(sc)
    data = encode_checkpoint({"time": 1.0}, before)
    assert decode_checkpoint(data, scenario_digest(sc), "ck.npz") == {"time": 1.0}  # unchanged: accepted
    f.write_bytes(b"version two")  # same size, other bytes
    after = scenario_digest(sc)
    assert after != before
    with pytest.raises(CheckpointError, match=rf"ck\.npz: the file {f.resolve()} \({field}\) changed since the "
                                              r"checkpoint was written .*refused"):
        decode_checkpoint(data, after, "ck.npz")


def test_resume_refuses_a_run_whose_decay_map_was_replaced(tmp_path):
    from taichi_cov.domain import build_domain, build_grid

    sc_path = tmp_path / "s.toml"
    sc_path.write_text(local_scenario().replace("c_star = 3.0", 'c_star = 3.0\naccumulation = "continuous"\n'
                                                                 'decay_map = "rates.npz"'))
    shape = None
    np.savez(tmp_path / "rates.npz", rate=np.zeros((1, 1, 1)))  # a placeholder, to learn the grid's shape
    with contextlib.suppress(Exception):
        sc0 = load_scenario(sc_path)
        shape = build_grid(sc0, build_domain(sc0)).shape
    assert shape is not None
    np.savez(tmp_path / "rates.npz", rate=np.full(shape, 0.01))
    out = tmp_path / "out"
    code, err = _call(["run", str(sc_path), "--out", str(out), "--no-progress", "--no-plots", "--t-final", "1",
                       "--checkpoint-every", "0.4"])
    assert code == 0, err
    np.savez(tmp_path / "rates.npz", rate=np.full(shape, 0.02))  # replaced between run and resume
    code, err = _call(["resume", str(out), "--t-final", "2", "--no-progress", "--no-plots"])
    assert code == 2 and "rates.npz (coverage.decay_map) changed since the checkpoint was written" in err, err
    assert len(err.strip().splitlines()) == 1
