"""Issue 33, item 3: the exports work block by block, with no temporary of the box's size.

coverage.npz is written by parts straight into its file (the bytes ``np.savez_compressed`` writes); the
covered-voxel mesh is found block by block (the mesh a dense occupancy grid gives, byte for byte as PLY); a field of a few blocks in a box far too big to hold densely exports and reads.
"""
from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
import trimesh

from taichi_cov.files import results
from taichi_cov.files.export import add_faces, covered_voxels, export_field_mesh, voxel_surface
from taichi_cov.files.results import CoverageBlocks, RunData, _blocks_of_dense


def _blocks(rng, n: int, B: int = 8) -> CoverageBlocks:
    coords = np.unique(rng.integers(0, 40, (n, 3)), axis=0).astype(np.int32)
    mask = rng.random((len(coords), B, B, B)) < 0.7
    return CoverageBlocks(coords, np.where(mask, rng.random(mask.shape) * 20, 0.0), mask, (320, 320, 320), B)


@pytest.mark.parametrize("n,step", [(0, 3), (1, 3), (300, 7), (300, 4096)])
def test_a_streamed_coverage_npz_is_the_bytes_savez_compressed_writes(monkeypatch, n, step):
    b = _blocks(np.random.default_rng(n), n)
    more = {"origin": np.array([-1.0, -2.0, 0.0]), "spacing": np.array([0.25, 0.25, 0.25])}
    whole = io.BytesIO()
    np.savez_compressed(whole, **b.save_arrays(), **more)  # how coverage.npz was written before
    monkeypatch.setattr(results, "STREAM_BLOCKS", step)
    parts = io.BytesIO()
    b.write_npz(parts, **more)
    za, zb = zipfile.ZipFile(whole), zipfile.ZipFile(parts)
    assert za.namelist() == zb.namelist()
    for ia, ib in zip(za.infolist(), zb.infolist()):
        assert (ia.CRC, ia.compress_size, ia.file_size) == (ib.CRC, ib.compress_size, ib.file_size), ia.filename
        assert za.read(ia) == zb.read(ib)
    assert whole.getvalue() == parts.getvalue()  # the members' time stamps too: zipfile's fixed 1980-01-01


def _dense_voxel_surface(centres: np.ndarray, spacing: np.ndarray):
    """The voxel mesh as taichi-cov built it before issue 33: over a dense occupancy grid of the covered voxels' box."""
    h = np.asarray(spacing, dtype=float) / 2
    lo = centres.min(axis=0)
    key = np.round((centres - lo) / (2 * h)).astype(np.int64)
    occ = np.zeros(tuple(key.max(axis=0) + 3), dtype=bool)
    occ[tuple((key + 1).T)] = True
    verts, faces, n_verts = [], [], 0
    for axis in range(3):  # the exposed faces from the dense grid and its rolled copies (the faces' corners: add_faces)
        for side in (-1, 1):
            c = lo + (np.argwhere(occ & ~np.roll(occ, -side, axis=axis)) - 1) * 2 * h
            n_verts = add_faces(verts, faces, n_verts, c, axis, side, h)
    mesh = trimesh.Trimesh(vertices=np.concatenate(verts), faces=np.concatenate(faces), process=False)
    mesh.merge_vertices()
    return mesh


@pytest.mark.parametrize("seed,fill", [(1, 0.3), (2, 0.7), (3, 0.97)])
def test_the_voxel_mesh_found_by_block_is_the_dense_grids_mesh_byte_for_byte(seed, fill):
    rng = np.random.default_rng(seed)
    shape = (13, 10, 9)  # blocks of 4 cut by the box's edge
    mask = rng.random(shape) < 0.9
    Q = np.where(mask & (rng.random(shape) < fill), 12.0, 3.0)
    b = _blocks_of_dense(Q, mask, block=4)
    covered = b.mask & (b.q >= 10.0)
    idx, _ = b.voxels(covered)
    origin, spacing = np.array([-1.3, -0.7, 0.05]), np.array([0.25, 0.2, 0.3])
    centres = origin + (idx + 0.5) * spacing
    new = trimesh.exchange.ply.export_ply(voxel_surface(b, covered, centres, spacing), encoding="binary")
    old = trimesh.exchange.ply.export_ply(_dense_voxel_surface(centres, spacing), encoding="binary")
    assert len(idx) > 20 and new == old


def test_a_few_blocks_in_a_box_too_big_to_hold_densely_export_and_read(tmp_path):
    B, far = 8, 10 ** 5  # a box of (8e5)³ voxels: 4e15 bytes as dense float64
    coords = np.array([[0, 0, 0], [0, 0, 1], [far - 1, 3, far - 1]], dtype=np.int32)
    mask = np.ones((3, B, B, B), dtype=bool)
    q = np.full(mask.shape, 12.0)
    q[2, :4] = 1.0  # half of the far block below C*
    b = CoverageBlocks(coords, q, mask, (far * B,) * 3, B)
    with open(tmp_path / "coverage.npz", "wb") as fh:
        b.write_npz(fh, origin=np.zeros(3), spacing=np.full(3, 0.1))
    (tmp_path / "summary.json").write_text(json.dumps({"scenario": "sparse"}))
    (tmp_path / "timeseries.csv").write_text("t,E,covered_fraction,error_reduction\n0,1,0,0\n")
    (tmp_path / "scenario.toml").write_text('name = "sparse"\n[coverage]\nc_star = 10.0\n')
    data = RunData(tmp_path)
    assert data.shape == (far * B,) * 3 and np.array_equal(data.blocks.coords, coords)
    centres, _, _ = covered_voxels(tmp_path)
    assert len(centres) == 2 * B ** 3 + B ** 3 // 2
    mesh = trimesh.load(export_field_mesh(tmp_path, "voxels"))
    # two cubes of 8 voxels a side (one 8 x 8 x 16 box) and a far 4 x 8 x 8 slab: their outer faces only
    assert len(mesh.faces) == 2 * (2 * (8 * 8 + 2 * 8 * 16) + 2 * (8 * 8 + 2 * 4 * 8))
