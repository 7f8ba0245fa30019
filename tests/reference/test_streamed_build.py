"""The streamed domain build (README deviations 113-114) against a dense build of the same domain: the grid's mask
from every voxel centre at once, the block table, the cells and the payload from the dense mask padded to whole
blocks, the shells from every domain voxel; and the 64-bit index arithmetic past 2^31 cells."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from geometry import blocks as layout
from geometry.boxes import BoxUnion
from geometry.domains import Cuboid, Hemisphere, MeshDomain
from geometry.grid import Grid
from geometry.shells import shell_norm
from taichi_cov.protocol.planning import ShellBlocks

B = layout.BLOCK


def _random_domains(rng):
    """A hemisphere, a cuboid, a mesh and a box union of random sizes, each with a random spacing."""
    r = float(rng.uniform(2.0, 4.0))
    yield Hemisphere(r), float(rng.uniform(0.25, 0.45))
    yield Cuboid(tuple(rng.uniform(1.5, 4.0, 3))), float(rng.uniform(0.2, 0.4))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=float(rng.uniform(1.5, 2.5)))
    yield MeshDomain(ball.apply_translation([0.0, 0.0, 2.6])), float(rng.uniform(0.25, 0.4))
    lo = rng.uniform(-2.0, 0.0, (3, 3)) * [1, 1, 0]
    yield BoxUnion(lo, lo + rng.uniform(0.8, 2.5, (3, 3))), float(rng.uniform(0.2, 0.35))


def _dense_mask(domain, spacing) -> np.ndarray:
    """The mask from all the box's voxel centres in one array (the dense build)."""
    g = domain.make_grid(spacing)  # its shape and origin only
    dense = Grid(g.origin, g.spacing, np.zeros(g.shape, bool))
    return domain.contains(dense.centres().reshape(-1, 3)).reshape(g.shape)


def _dense_layout(mask: np.ndarray):
    """Table, coords and cells from the mask padded to whole blocks at once."""
    nb = layout.block_counts(mask.shape)
    pad = np.zeros([n * B for n in nb], bool)
    pad[: mask.shape[0], : mask.shape[1], : mask.shape[2]] = mask
    per = pad.reshape(nb[0], B, nb[1], B, nb[2], B).transpose(0, 2, 4, 1, 3, 5).reshape(*nb, B ** 3)
    occupied = per.any(axis=-1)
    table = np.where(occupied, np.cumsum(occupied.ravel()).reshape(nb) - 1, -1)
    coords = np.argwhere(occupied)
    return table, coords, per[occupied]


def test_the_streamed_build_gives_the_dense_builds_grid_block_table_and_shells(rng):
    for domain, h in _random_domains(rng):
        grid = domain.make_grid(h)
        mask = _dense_mask(domain, h)
        assert np.array_equal(grid.mask, mask), domain.describe()
        lay = layout.BlockLayout(grid.mask)
        table, coords, cells = _dense_layout(mask)
        assert np.array_equal(lay.table, table) and np.array_equal(lay.coords, coords)
        assert np.array_equal(lay.cells, cells) and lay.n_domain == int(mask.sum())
        assert np.array_equal(lay.cells_of(1, 3), cells[1:3])
        assert np.array_equal(lay.to_dense(lay.to_blocks(mask.astype(np.int8))), mask.astype(np.int8))
        # the shells: every domain voxel with inner < ρ ≤ outer, from the dense mask and all the centres
        centres = grid.centres()[mask]
        rho = shell_norm(domain, centres)
        sb = ShellBlocks(grid, domain, block=4)
        for inner, outer in [(-1.0, 1e30), (0.3 * rho.max(), 0.7 * rho.max()), (0.6 * rho.max(), rho.max())]:
            ijk, _ = sb.shell_voxels(inner, outer)
            want = np.argwhere(mask)[(rho > inner) & (rho <= outer)]
            assert np.array_equal(np.unique(ijk, axis=0), want), (domain.describe(), inner, outer)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_the_payload_filled_chunk_by_chunk_holds_the_dense_fills_words(arch, rng, monkeypatch, n_envs):
    from taichi_cov import kernels as K
    from taichi_cov.kernels import block_field

    monkeypatch.setattr(block_field, "FILL_BLOCKS", 5)  # many chunks, the last one short
    domain, h = Hemisphere(2.3), 0.21
    grid = domain.make_grid(h)
    _, _, cells = _dense_layout(grid.mask)
    field = K.CoverageField(grid, 10.0, 2, max_range=1.0, n_envs=n_envs)
    try:
        words = field.q.to_numpy()  # the capacity class's words (deviation 110): the layout's slabs first
        want = np.tile(np.where(cells, np.float32(-0.0), np.float32(0.0)).ravel(), n_envs)
        assert words[: want.size].view(np.uint32).tolist() == want.view(np.uint32).tolist()  # the sign bits too
        assert not words[want.size:].view(np.uint32).any()  # past the layout: +0.0, outside
        rate = np.where(grid.mask, rng.uniform(0.0, 0.1, grid.shape), 0.0)
        decaying = K.CoverageField(grid, 10.0, 2, max_range=1.0, decay_map=rate) if n_envs == 1 else None
        if decaying is not None:
            blocks = K.BlockLayout(grid.mask).to_blocks(rate).ravel()
            got = decaying.rate.to_numpy()
            assert np.array_equal(got[: blocks.size], blocks) and not got[blocks.size:].any()
            decaying.close()
    finally:
        field.close()


def test_a_layout_past_2_31_box_cells_is_accepted_and_its_indices_are_right():
    # a box of 2^31 + a few voxels whose domain is a thin column of blocks: a zero-stride mask (no box-sized array)
    shape = (2 ** 17 + 4, 128, 128)
    plane = np.zeros(shape[1:], bool)
    plane[8:11, 120:128] = True  # blocks (bj, bk) = (2, 30), (2, 31)
    mask = np.broadcast_to(plane, shape)
    assert np.prod(shape, dtype=np.int64) > 2 ** 31
    lay = layout.BlockLayout(mask)
    assert lay.n_blocks == 2 * layout.block_counts(shape)[0] and lay.n_domain == 24 * shape[0]
    far = np.array([[shape[0] - 1, 9, 127], [2 ** 17, 10, 121], [3, 8, 120], [5, 0, 0]])
    e = layout.payload_index(lay.table, far)
    assert e[-1] == -1
    # block numbers in C order of (bi, bj, bk): two a slab
    bi = far[:3, 0] // B
    want = (2 * bi + (far[:3, 2] // B - 30)) * B ** 3 + ((far[:3, 0] % B) * B + far[:3, 1] % B) * B + far[:3, 2] % B
    assert e[:3].tolist() == want.tolist()
    assert layout.voxel_of(lay.coords, e[:3]).tolist() == far[:3].tolist()


def test_payload_indices_past_2_31_words_are_computed_in_64_bits():
    # a synthetic table whose block numbers put the payload index past 2^31 and 2^32 (no payload allocated)
    table = np.full((3, 2, 2), -1, np.int64)
    table[2, 1, 1] = 2 ** 26 + 5  # payload index ~2^32
    table[1, 0, 1] = 2 ** 25  # exactly 2^31 at its first voxel
    ijk = np.array([[11, 7, 6], [4, 0, 4], [0, 0, 0]], np.int32)
    e = layout.payload_index(table, ijk)
    assert e.dtype == np.int64
    assert e.tolist() == [(2 ** 26 + 5) * 64 + ((3 * 4 + 3) * 4 + 2), 2 ** 31, -1]
    with pytest.raises(ValueError, match=r"2\^31.*entries per field"):
        layout.check_payload_limit(2 ** 25)  # 2^31 words: past Taichi's field index range
    layout.check_payload_limit(2 ** 25 - 1)
    with pytest.raises(ValueError, match=r"2 environments of"):
        layout.check_payload_limit(2 ** 24, n_envs=2)


@pytest.mark.parametrize("band", [1e-9, 1e-2])
def test_a_hemispheres_and_a_cuboids_whole_plane_masks_are_contains_booleans(rng, monkeypatch, band):
    from geometry import domains

    monkeypatch.setattr(domains, "_BAND", band)  # 1e-2: many points decided by contains() itself
    for _ in range(6):
        for dom, h in ((Hemisphere(float(rng.uniform(0.5, 3.0))), float(rng.uniform(0.05, 0.3))),
                       (Cuboid(tuple(rng.uniform(0.3, 2.0, 3))), float(rng.uniform(0.05, 0.3)))):
            g = dom.make_grid(h)
            x, y, z = g.axes()
            assert np.array_equal(dom._planes_mask(x, y, z), domains.Domain._planes_mask(dom, x, y, z))
            assert np.array_equal(g.mask, _dense_mask(dom, h))


def test_the_memory_estimate_counts_the_fields_scratch_and_stored_voxels(arch, dtypes):
    from taichi_cov import kernels as K
    from taichi_cov.domain import estimate_memory, footprint_scratch_bytes
    from taichi_cov.scenario import load_scenario

    sc = load_scenario("demo")
    grid = Hemisphere(sc.domain.radius).make_grid(sc.spacing)
    R = max(a.sensing_range for a in sc.agents)
    for dtype, real in (("f32", 4), ("f64", 8)):
        if dtype not in dtypes:  # the arch under test computes f32 only (SPIR-V: deviation 57)
            continue
        f = K.CoverageField(grid, sc.c_star, sc.n_agents, max_range=R, dtype=dtype)
        try:  # the kernel's own sizing: cidx (int32) and cs per listed voxel; partial sums and chunk table per chunk
            want = f.max_chunks * f.chunk * (4 + real) + f.max_chunks * (K.FOOTPRINT_WORDS * 8 + 5 * 4)
            assert footprint_scratch_bytes(sc.n_agents, R, sc.spacing, dtype) == want
        finally:
            f.close()
    est = estimate_memory(sc, plots=False)
    stored = K.BlockLayout(grid.mask).payload_size
    assert est.domain_voxels < est.stored_voxels and abs(est.stored_voxels / stored - 1) < 0.25
    assert est.build_bytes < est.bytes < estimate_memory(sc).bytes  # the run's end, and figures and exports on top


def test_the_cube_grid_built_plane_by_plane_has_the_dense_c_order_centroids(rng):
    from geometry.cubes import CubeGrid

    for domain, h in _random_domains(rng):
        grid = domain.make_grid(h)
        side = float(rng.uniform(0.6, 1.5))
        cubes = CubeGrid.build(grid, side)
        ijk = np.argwhere(grid.mask)  # C order, all at once
        centres = grid.origin + (ijk + 0.5) * grid.spacing
        cell = np.floor((centres - grid.origin) / side).astype(np.int64)
        label = cubes.lattice[cell[:, 0], cell[:, 1], cell[:, 2]]
        for c in range(len(cubes.n_voxels)):
            mine = centres[label == c]
            assert len(mine) == cubes.n_voxels[c]
            # the sums are sequential in C order (np.cumsum adds left to right): bitwise
            assert np.array_equal(np.cumsum(mine, axis=0)[-1] / len(mine), cubes.centroids[c]), (domain.describe(), c)
