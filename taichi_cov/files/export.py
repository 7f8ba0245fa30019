"""Results that open elsewhere: a MATLAB ``.mat`` of the time series and the covered volume as a mesh.

Both read only the files a run wrote (``timeseries.csv``, ``coverage.npz``, ``scenario.toml``).
``taichi-cov run`` writes both after saving a run (``--no-plots`` skips them together with the
figures); ``taichi-cov plot RUN_DIR --export`` (re)writes them for an existing folder.

``trajectories.mat`` variables (T samples, N agents; agents in columns, in the CSV's order):

=================  ========  ==============================================================
``t``              T×1       time [s]
``E``              T×1       coverage error E(t) [m³·Q³]
``covered_fraction``  T×1    fraction of domain voxels with Q ≥ C*
``error_reduction``   T×1    1 − E(t)/E(0)
``pos``            T×N×3     agent positions x, y, z [m]
``yaw``            T×N       yaw Ψ_i [rad]
``mode``           T×N       automaton mode code (int32): index into ``mode_names``, 0-based
``mode_names``     1×6 cell  ``automaton.MODE_NAMES``: LOCAL, GLOBAL, TRANSFER, SCAN_MOVE, SCAN_YAW, GROUND
``voltage``        T×N       battery voltage [V] (NaN where the CSV has none)
``c_star``         scalar    C*
=================  ========  ==============================================================

In MATLAB: ``load trajectories.mat; plot3(pos(:,1,1), pos(:,1,2), pos(:,1,3))``;
``mode_names{mode(k,i)+1}`` is agent i's mode at sample k.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..protocol.automaton import MODE_NAMES
from .results import CoverageBlocks, RunData, atomic_write_bytes

#: files the exporters write into the results folder
MAT_NAME = "trajectories.mat"
POINTS_NAME = "covered_points.ply"
VOXELS_NAME = "covered_voxels.ply"


def mat_arrays(run_dir: str | Path) -> dict[str, np.ndarray]:
    """The arrays :func:`export_mat` writes (also what a test compares against)."""
    data = RunData(run_dir)
    col = lambda a: np.asarray(a, dtype=np.float64).reshape(-1, 1)  # noqa: E731
    names = np.empty((1, len(MODE_NAMES)), dtype=object)
    for k, m in enumerate(MODE_NAMES):
        names[0, k] = m
    return {
        "t": col(data.t), "E": col(data.ts["E"]), "covered_fraction": col(data.ts["covered_fraction"]),
        "error_reduction": col(data.ts["error_reduction"]),
        "pos": np.asarray(data.pos, dtype=np.float64), "yaw": np.asarray(data.yaw, dtype=np.float64),
        "mode": np.asarray(data.mode, dtype=np.int32), "mode_names": names,
        "voltage": np.asarray(data.voltage, dtype=np.float64), "c_star": np.float64(data.c_star),
    }


def export_mat(run_dir: str | Path) -> Path:
    """Write RUN_DIR/trajectories.mat (MATLAB v5, readable by MATLAB, Octave and scipy.io.loadmat)."""
    from scipy.io import savemat

    import io

    out = Path(run_dir) / MAT_NAME
    buf = io.BytesIO()
    savemat(buf, mat_arrays(run_dir), do_compression=True, oned_as="column")
    atomic_write_bytes(out, buf.getvalue())
    return out


def covered_voxels(run_dir: str | Path) -> tuple[np.ndarray, np.ndarray, float]:
    """Centres (M×3, metres) of the domain voxels with Q ≥ C*, the voxel spacing, and C*."""
    data = RunData(run_dir)
    b = data.blocks
    if b is None:
        raise FileNotFoundError(f"{data.dir / 'coverage.npz'}: no final field in this results folder")
    idx, _ = b.voxels(_covered(data))  # by block: never the dense box
    centres = data.origin + (idx + 0.5) * data.spacing
    return centres, data.spacing, data.c_star


def _covered(data: RunData) -> np.ndarray:
    """(n, B, B, B) bool: the domain voxels of each block with Q ≥ C*."""
    return data.blocks.mask & (data.blocks.q >= data.c_star)


def export_field_mesh(run_dir: str | Path, kind: str = "points") -> Path:
    """The covered volume (voxels with Q ≥ C*) as a PLY file any 3-D viewer opens.

    ``kind="points"``: a point cloud of voxel centres (``covered_points.ply``, one vertex per voxel).
    ``kind="voxels"``: a closed surface mesh of the voxel boxes (``covered_voxels.ply``; the
    faces between neighbouring covered voxels are removed, so it is the volume's boundary).
    An empty covered volume gives a valid PLY with zero vertices (trimesh loads it as an empty Scene).
    """
    import trimesh

    if kind not in ("points", "voxels"):
        raise ValueError(f"kind = {kind!r}: must be 'points' or 'voxels'")
    centres, spacing, _ = covered_voxels(run_dir)
    d = Path(run_dir)
    if kind == "voxels" and len(centres):
        data = RunData(run_dir)
        mesh = voxel_surface(data.blocks, _covered(data), centres, spacing)
    out = d / (POINTS_NAME if kind == "points" else VOXELS_NAME)
    if not len(centres):  # trimesh cannot export an empty geometry: a valid PLY with no vertices
        faces = "element face 0\nproperty list uchar int vertex_indices\n" if kind == "voxels" else ""
        data = ("ply\nformat ascii 1.0\ncomment taichi-cov: no voxel reached C*\nelement vertex 0\n"
                "property float x\nproperty float y\nproperty float z\n" + faces + "end_header\n")
        atomic_write_bytes(out, data.encode())
    elif kind == "points":
        atomic_write_bytes(out, trimesh.PointCloud(centres).export(file_type="ply"))
    else:
        atomic_write_bytes(out, trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
    return out


def exposed_voxels(blocks: CoverageBlocks, covered: np.ndarray, axis: int, side: int) -> np.ndarray:
    """(M, 3) int64 indices, in C order of the box, of the ``covered`` voxels ((n, B, B, B) bool by block) whose
    neighbour at ``side`` (±1) along ``axis`` is not covered: found block by block, the neighbour block's face
    layer looked up by its coordinates, never over the dense box (issue 33, item 3)."""
    B, coords = blocks.block, blocks.coords.astype(np.int64)
    a = axis + 1  # the voxel axis in the (n, B, B, B) arrays
    nbr = np.zeros_like(covered)
    inner, outer = [slice(None)] * 4, [slice(None)] * 4
    inner[a], outer[a] = (slice(0, B - 1), slice(1, B)) if side > 0 else (slice(1, B), slice(0, B - 1))
    nbr[tuple(inner)] = covered[tuple(outer)]  # the neighbour inside the block
    if len(coords):
        lo = coords.min(axis=0) - 1
        ext = coords.max(axis=0) - lo + 2
        key = lambda c: ((c[:, 0] - lo[0]) * ext[1] + (c[:, 1] - lo[1])) * ext[2] + (c[:, 2] - lo[2])  # noqa: E731
        order = np.argsort(key(coords))
        keys = key(coords)[order]
        step = np.zeros(3, dtype=np.int64)
        step[axis] = side
        want = key(coords + step)
        at = np.minimum(np.searchsorted(keys, want), len(keys) - 1)
        has = keys[at] == want
        face, other = [slice(None)] * 4, [slice(None)] * 4
        face[a], other[a] = (B - 1, 0) if side > 0 else (0, B - 1)  # this block's face layer, the neighbour's
        layer = np.zeros_like(covered[tuple(face)])
        layer[has] = covered[order[at[has]]][tuple([slice(None)] + other[1:])]
        nbr[tuple(face)] = layer
    idx, _ = blocks.voxels(covered & ~nbr)
    return idx


def voxel_surface(blocks: CoverageBlocks, covered: np.ndarray, centres: np.ndarray, spacing: np.ndarray):
    """Boundary faces of the ``covered`` voxels' boxes (shared faces dropped), as one trimesh: the faces of each
    axis and side in C order of the box, as a dense occupancy grid would give them, but found by block
    (:func:`exposed_voxels`). ``centres`` are the covered voxels' centres (C order), for the mesh's origin."""
    import trimesh

    if len(centres) == 0:
        return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64), process=False)
    h = np.asarray(spacing, dtype=float) / 2
    lo = centres.min(axis=0)
    first = blocks.voxels(covered)[0].min(axis=0)  # the voxel index of lo
    verts, faces = [], []
    n_verts = 0
    for axis in range(3):
        for side in (-1, 1):
            c = lo + (exposed_voxels(blocks, covered, axis, side) - first) * 2 * h
            n_verts = add_faces(verts, faces, n_verts, c, axis, side, h)
    mesh = trimesh.Trimesh(vertices=np.concatenate(verts), faces=np.concatenate(faces), process=False)
    mesh.merge_vertices()
    return mesh


def add_faces(verts: list, faces: list, n_verts: int, c: np.ndarray, axis: int, side: int, h: np.ndarray) -> int:
    """Append the square faces on the ``side`` (−1 or +1) of ``axis`` of the voxels centred at ``c`` (half-edges
    ``h``) to ``verts`` and ``faces`` (two triangles each, corners counter-clockwise seen from outside, so the
    normals point out); the vertex count after them."""
    if not len(c):
        return n_verts
    u, v = (axis + 1) % 3, (axis + 2) % 3
    quad = np.zeros((4, 3))
    for q, (du, dv) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
        quad[q, axis], quad[q, u], quad[q, v] = side * h[axis], du * h[u], dv * h[v]
    if side < 0:
        quad = quad[::-1]
    verts.append((c[:, None, :] + quad[None]).reshape(-1, 3))
    base = n_verts + 4 * np.arange(len(c))[:, None]
    faces.append(np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=0))
    return n_verts + 4 * len(c)


def export_all(run_dir: str | Path) -> list[Path]:
    """The .mat file and the covered-volume point cloud and voxel mesh."""
    return [export_mat(run_dir), export_field_mesh(run_dir, "points"), export_field_mesh(run_dir, "voxels")]
