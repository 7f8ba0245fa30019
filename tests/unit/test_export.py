"""export.py on a small synthetic results folder: .mat round trip, point cloud and voxel mesh."""
import json

import numpy as np
import pytest
import scipy.io
import trimesh

from taichi_cov.files.export import covered_voxels, export_field_mesh, export_mat
from taichi_cov.protocol.automaton import MODE_NAMES
from taichi_cov.files.results import load_timeseries

C_STAR = 10.0


@pytest.fixture
def run_dir(tmp_path):
    """3 agents, 5 samples, a 4×3×2 grid with 5 covered voxels (one outside the mask)."""
    rng = np.random.default_rng(7)
    T, N = 5, 3
    header = ["t", "E", "covered_fraction", "error_reduction"]
    for i in range(N):
        header += [f"x{i}", f"y{i}", f"z{i}", f"psi{i}", f"mode{i}", f"voltage{i}"]
    lines = [",".join(header)]
    for k in range(T):
        row = [f"{k * 1.5:g}", f"{100 - k:.6g}", f"{k / 10:.6f}", f"{k / 100:.6f}"]
        for i in range(N):
            x, y, z = rng.uniform(-1, 1, 3)
            v = "" if (k, i) == (2, 1) else f"{12.6 - 0.1 * k:.4f}"
            row += [f"{x:.5f}", f"{y:.5f}", f"{abs(z):.5f}", f"{rng.uniform(-3, 3):.5f}",
                    MODE_NAMES[(k + i) % len(MODE_NAMES)], v]
        lines.append(",".join(row))
    (tmp_path / "timeseries.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "summary.json").write_text(json.dumps({"scenario": "synthetic"}))
    (tmp_path / "scenario.toml").write_text(
        'name = "synthetic"\n[domain]\nkind = "cuboid"\nsize = [2.0, 1.5, 1.0]\n[coverage]\nc_star = 10.0\n')
    Q = np.zeros((4, 3, 2), dtype=np.float32)
    mask = np.ones_like(Q, dtype=bool)
    mask[3, 2, 1] = False
    for idx in [(0, 0, 0), (1, 0, 0), (1, 1, 0), (2, 2, 1), (3, 2, 1)]:
        Q[idx] = C_STAR + 0.5
    Q[0, 1, 1] = C_STAR - 1e-3  # just below: not covered
    np.savez_compressed(tmp_path / "coverage.npz", Q=Q, origin=np.array([-1.0, -0.75, 0.0]),
                        spacing=np.array([0.5, 0.5, 0.5]), mask=mask)
    return tmp_path


def test_mat_round_trips_through_loadmat(run_dir):
    path = export_mat(run_dir)
    assert path.name == "trajectories.mat"
    m = scipy.io.loadmat(path)
    ts = load_timeseries(run_dir / "timeseries.csv")
    for key in ("t", "E", "covered_fraction", "error_reduction"):
        np.testing.assert_array_equal(m[key].ravel(), ts[key])
        assert m[key].shape == (5, 1)
    assert m["pos"].shape == (5, 3, 3) and m["yaw"].shape == m["mode"].shape == m["voltage"].shape == (5, 3)
    names = [str(c[0]) for c in m["mode_names"].ravel()]
    assert names == list(MODE_NAMES)
    for i in range(3):
        for c, col in enumerate("xyz"):
            np.testing.assert_array_equal(m["pos"][:, i, c], ts[f"{col}{i}"])
        np.testing.assert_array_equal(m["yaw"][:, i], ts[f"psi{i}"])
        np.testing.assert_array_equal(m["voltage"][:, i], ts[f"voltage{i}"])  # NaN where the CSV is empty
        assert [names[c] for c in m["mode"][:, i]] == list(ts[f"mode{i}"])
    assert np.isnan(m["voltage"][2, 1])
    assert m["c_star"].item() == C_STAR


def test_point_cloud_has_one_point_per_covered_voxel(run_dir):
    path = export_field_mesh(run_dir, "points")
    pc = trimesh.load(path)
    assert isinstance(pc, trimesh.PointCloud)
    assert len(pc.vertices) == 4  # (3, 2, 1) is outside the mask; (0, 1, 1) is below C*
    centres, _, _ = covered_voxels(run_dir)
    np.testing.assert_allclose(np.sort(pc.vertices, axis=0), np.sort(centres, axis=0), atol=1e-6)
    assert [0.25 - 1.0, 0.25 - 0.75, 0.25] in np.round(pc.vertices, 6).tolist()


def test_voxel_mesh_encloses_the_covered_volume(run_dir):
    mesh = trimesh.load(export_field_mesh(run_dir, "voxels"))
    assert isinstance(mesh, trimesh.Trimesh)
    assert mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(4 * 0.5 ** 3)  # outward normals: positive volume
    # shared faces are dropped: three face-adjacent voxels plus a separate one -> 14 + 6 = 20 quads
    assert len(mesh.faces) == 2 * 20


def test_empty_covered_volume_gives_a_valid_empty_ply(run_dir):
    z = dict(np.load(run_dir / "coverage.npz"))
    z["Q"] = np.zeros_like(z["Q"])
    np.savez_compressed(run_dir / "coverage.npz", **z)
    for kind in ("points", "voxels"):
        path = export_field_mesh(run_dir, kind)
        assert b"element vertex 0" in path.read_bytes()
        assert len(trimesh.load(path).geometry) == 0


def test_unknown_kind_is_refused(run_dir):
    with pytest.raises(ValueError, match="points"):
        export_field_mesh(run_dir, "stl")


def test_every_file_follows_one_permission_policy(run_dir):
    """0o666 less the umask, for the results writer and the exporters alike (no chmod of their own)."""
    import os
    import stat

    from taichi_cov.files.results import atomic_write_bytes

    old = os.umask(0o027)
    try:
        atomic_write_bytes(run_dir / "plain.bin", b"x")
        written = [run_dir / "plain.bin", export_mat(run_dir), export_field_mesh(run_dir, "points")]
    finally:
        os.umask(old)
    assert {oct(stat.S_IMODE(p.stat().st_mode)) for p in written} == {oct(0o640)}
