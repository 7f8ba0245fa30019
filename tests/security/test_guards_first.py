"""Issue 24, case 4: every guard before the work.

A mesh's face count comes from its file's header and is held against the memory limit before trimesh
parses it; ``--threads`` is at most THREADS_PER_CPU x os.cpu_count(); a sweep's seed range is counted
before it is expanded.
"""
from __future__ import annotations

import contextlib
import io
import os
import struct

import pytest

from hostile import local_scenario
from taichi_cov.step.arch import THREADS_PER_CPU, check_threads
from taichi_cov.cli import main
from taichi_cov.domain import mesh_face_count


def _call(argv) -> tuple[int, str]:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main(argv)
    return code, err.getvalue()


def _binary_stl(path, faces: int) -> None:
    """A binary STL of ``faces`` (zero) triangles: the header, the count, a sparse body of the right size."""
    with open(path, "wb") as fh:
        fh.write(b"\0" * 80 + struct.pack("<I", faces))
        fh.truncate(84 + 50 * faces)


def test_face_counts_come_from_headers(tmp_path):
    _binary_stl(tmp_path / "a.stl", 1234)
    assert mesh_face_count(tmp_path / "a.stl") == (1234, "binary STL header")
    (tmp_path / "b.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 8\nproperty float x\n"
                                     b"element face 987654\nproperty list uchar int vertex_indices\nend_header\n")
    assert mesh_face_count(tmp_path / "b.ply") == (987654, "PLY header")
    (tmp_path / "c.off").write_text("OFF\n# a comment\n8 4321 0\n")
    assert mesh_face_count(tmp_path / "c.off") == (4321, "OFF header")
    (tmp_path / "d.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 3 2\n# f 9 9 9\n")
    assert mesh_face_count(tmp_path / "d.obj") == (2, "OBJ face lines")
    (tmp_path / "e.stl").write_text("solid x\n" + "facet normal 0 0 0\n" * 100)
    n, how = mesh_face_count(tmp_path / "e.stl")
    assert how == "ASCII STL size bound" and n == (tmp_path / "e.stl").stat().st_size // 80


def test_a_huge_mesh_is_refused_from_its_header_before_it_is_parsed(tmp_path, monkeypatch):
    import trimesh

    def no_parse(*a, **k):
        raise AssertionError("trimesh parsed the mesh")

    monkeypatch.setattr(trimesh, "load", no_parse)
    _binary_stl(tmp_path / "big.stl", 1_300_000)  # 65 MB on disk (sparse), ~2.5 GiB to parse
    sc = tmp_path / "mesh.toml"
    sc.write_text(local_scenario().replace('kind = "hemisphere"\nradius = 6.0', 'kind = "mesh"\npath = "big.stl"'))
    code, err = _call(["run", str(sc), "--out", str(tmp_path / "out"), "--max-memory", "1GiB", "--no-progress"])
    assert code == 2, err
    assert "domain.path = 'big.stl': the mesh has 1300000 faces (binary STL header, not parsed)" in err
    assert "--max-memory limit 1 GiB" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_threads_beyond_a_small_multiple_of_the_cpus_are_refused_before_any_work(tmp_path):
    cap = THREADS_PER_CPU * (os.cpu_count() or 1)
    check_threads(cap)
    with pytest.raises(ValueError, match=rf"--threads = {cap + 1}: must be an integer in \[1, {cap}\]"):
        check_threads(cap + 1)
    sc = tmp_path / "s.toml"
    sc.write_text(local_scenario())
    for cmd in (["run", str(sc), "--out", str(tmp_path / "out")], ["resume", str(tmp_path / "out")]):
        code, err = _call(cmd + ["--threads", "100000", "--no-progress"])
        assert code == 2 and "--threads = 100000: must be an integer in [1, " in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("seeds", ["{start = 0, stop = 1000000000}", "{start = 0, stop = 1000000000000000000000000}",
                                   "{start = 0, stop = 20000, step = 1}"])
def test_a_seed_range_is_counted_before_it_is_expanded(tmp_path, seeds, monkeypatch):
    from taichi_cov.errors import ScenarioError
    from taichi_cov.studies import load_sweep
    from taichi_cov.studies.sweep_spec import MAX_RUNS

    sc = tmp_path / "s.toml"
    sc.write_text(local_scenario())
    sw = tmp_path / "sweep.toml"
    sw.write_text(f'scenario = "s.toml"\nseeds = {seeds}\n')
    with pytest.raises(ScenarioError, match=rf"seeds = .*must give between 1 and {MAX_RUNS} seeds"):
        load_sweep(sw)


def test_a_parameter_grid_is_counted_before_it_is_expanded(tmp_path):
    from taichi_cov.errors import ScenarioError
    from taichi_cov.studies import load_sweep

    sc = tmp_path / "s.toml"
    sc.write_text(local_scenario())
    sw = tmp_path / "sweep.toml"
    sw.write_text('scenario = "s.toml"\nseeds = {start = 0, stop = 100}\n[parameters]\n'
                  '"coverage.c_star" = {start = 1.0, stop = 5.0, num = 1000}\n'
                  '"time.dt" = {start = 0.1, stop = 1e15, step = 1e-300}\n')  # 1e315 values: inf
    with pytest.raises(ScenarioError, match="must give between 1 and"):
        load_sweep(sw)
    sw.write_text('scenario = "s.toml"\nseeds = {start = 0, stop = 100}\n[parameters]\n'
                  '"coverage.c_star" = {start = 1.0, stop = 5.0, num = 1000}\n')
    with pytest.raises(ScenarioError, match=r"the grid has 100000 runs; at most 10000 are allowed"):
        load_sweep(sw)
