"""The coverage field's storage, limits and determinism (the footprint kernel's bookkeeping)."""
import pickle

import numpy as np
import pytest

from geometry.grid import Grid
from taichi_cov import kernels as K

from test_kernel_matches_reference import C_STAR, _setup


def _fake_grid(shape, inside=False):
    # a zero-stride mask: a grid of any shape without allocating it
    return Grid(np.zeros(3), [1.0] * 3, np.broadcast_to(np.full(1, inside), shape))


def test_a_box_or_domain_past_taichis_32_bit_index_range_is_refused_with_the_limit_named(monkeypatch):
    # the block table (one entry per 4³ box block) past 2^31 entries: refused before anything is allocated
    with pytest.raises(ValueError, match=r"2\^31.*block table.*coarser grid.spacing"):
        K.check_index_limit((5200, 5200, 5200))
    K.check_index_limit((5160, 5160, 5160))  # 2.15e9 box voxels in 2.147e9 / 64 blocks: accepted now
    # a domain whose payload (its blocks' voxels) passes the limit: refused before any Taichi field exists
    # (the limit lowered to 2^12 entries here: a real case needs a 2.2e9-voxel mask)
    from geometry import blocks as layout

    monkeypatch.setattr(layout, "INDEX_LIMIT", 2 ** 12)
    with pytest.raises(ValueError, match=r"64 blocks.*4.1e\+03 stored voxels.*entries per field.*coarser grid.spacing"):
        K.CoverageField(_fake_grid((16, 16, 16), inside=True), C_STAR, 1, max_range=1.0)
    assert K.BlockLayout(np.ones((16, 16, 12), bool)).payload_size == 3072  # 48 blocks: under the limit


def test_waves_update_gives_bitwise_the_serial_result(arch, rng, dtypes):
    for dtype in dtypes:
        grid, _, Q0, p = _setup(np.random.default_rng(3), dtype, n_agents=4)
        p["position"] = [[0.0, 0.0, 0.6], [0.2, 0.1, 0.7], [0.1, -0.2, 0.5], [-0.8, -0.8, 1.2]]  # overlapping boxes
        nb = ~np.eye(4, dtype=bool)
        res = []
        for update in ("serial", "waves"):
            f = K.CoverageField(grid, C_STAR, 4, max_range=1.0, dtype=dtype, chunk=64, update=update)
            f.load(Q0)
            outs = [f.footprint_step(p, np.ones(4, bool), nb, dt=0.3) for _ in range(3)]
            res.append((np.array(outs), f.to_numpy()))
        assert np.array_equal(res[0][0], res[1][0]) and np.array_equal(res[0][1], res[1][1])


def test_repeated_runs_are_bitwise_identical(arch):
    grid, _, Q0, p = _setup(np.random.default_rng(7), "f32")
    nb = ~np.eye(3, dtype=bool)
    res = []
    for _ in range(2):
        f = K.CoverageField(grid, C_STAR, 3, max_range=1.0, chunk=64)
        f.load(Q0)
        res.append((np.array([f.footprint_step(p, np.ones(3, bool), nb, dt=0.5) for _ in range(3)]), f.to_numpy()))
    assert np.array_equal(res[0][0], res[1][0]) and np.array_equal(res[0][1], res[1][1])


def test_io_dtypes_are_named_float64_records_of_the_documented_fields():
    assert K.AGENT_DTYPE.names == ("position", "yaw", "pitch", "sensing_range", "half_angle", "mu", "body_radius",
                                   "shell_inner", "shell_outer")
    assert K.FOOTPRINT_DTYPE.names == ("e_hat", "e_hat_aug", "a0", "a_position", "a_yaw", "a_pitch", "n_footprint",
                                       "delta_E", "delta_covered", "delta_sensed")
    for dt in (K.AGENT_DTYPE, K.FOOTPRINT_DTYPE):
        assert all(dt.fields[n][0].base == np.float64 for n in dt.names)
    assert K.AGENT_DTYPE["position"].shape == (3,) and K.FOOTPRINT_DTYPE["a_position"].shape == (3,)


def test_footprint_step_returns_a_new_record_array_per_call_and_reads_agents_by_name(arch, rng, f64):
    grid, field, Q0, p = _setup(rng, f64)
    nb = ~np.eye(3, dtype=bool)
    first = field.footprint_step(p, np.ones(3, bool), nb, dt=0.0)
    assert first.dtype == K.FOOTPRINT_DTYPE and first.shape == (3,)
    assert np.all(first["n_footprint"] > 100) and np.all(first["e_hat"] < 0)
    # a strided view of the same records (and a record array with the agents reordered) read the same fields
    wide = np.zeros(6, dtype=K.AGENT_DTYPE)
    wide[::2] = p
    again = field.footprint_step(wide[::2], np.ones(3, bool), nb, dt=0.0)
    assert again is not first and np.array_equal(again.view(np.float64), first.view(np.float64))
    perm = [2, 0, 1]
    moved = field.footprint_step(p[perm], np.ones(3, bool), nb[np.ix_(perm, perm)], dt=0.0)
    assert np.array_equal(moved.view(np.float64), first[perm].view(np.float64))
    # arrays restored from a checkpoint carry equal, not identical, dtype objects
    thawed = pickle.loads(pickle.dumps((p, np.ones(3, bool), nb)))
    assert np.array_equal(field.footprint_step(*thawed, dt=0.0).view(np.float64), first.view(np.float64))
    first["e_hat"] = 0.0  # the caller owns the result: the next step is unaffected
    assert np.array_equal(field.footprint_step(p, np.ones(3, bool), nb, dt=0.0)["e_hat"], again["e_hat"])
    K.release_field(field)


@pytest.mark.parametrize("what", ["agents_dtype", "agents_plain", "agents_shape", "active_dtype", "active_shape",
                                  "neighbours_list", "neighbours_shape", "range", "dt"])
def test_footprint_step_rejects_malformed_input_naming_it(arch, rng, what):
    grid, field, Q0, p = _setup(rng, "f32")
    args = {"agents": p, "active": np.ones(3, bool), "neighbours": np.zeros((3, 3), bool)}
    name = what.split("_")[0]
    if what == "agents_dtype":
        args["agents"] = p.astype([(n, np.float32, p.dtype[n].shape) for n in p.dtype.names])
    elif what == "agents_plain":
        args["agents"] = p.view(np.float64).reshape(3, -1)
    elif what == "agents_shape":
        args["agents"] = p[:2]
    elif what == "active_dtype":
        args["active"] = np.ones(3)
    elif what == "active_shape":
        args["active"] = np.ones(4, bool)
    elif what == "neighbours_list":
        args["neighbours"] = [np.zeros(0, np.int32)] * 3
    elif what == "neighbours_shape":
        args["neighbours"] = np.zeros((3, 2), bool)
    elif what == "range":
        p["sensing_range"][0] = 1.5
        name = "max_range"
    args["dt"] = -0.1 if what == "dt" else 0.1
    with pytest.raises(ValueError, match=name):
        field.footprint_step(**args)
    assert np.array_equal(field.to_numpy(), Q0)  # refused before any work
    K.release_field(field)  # the next case reuses it (Taichi 1.7 allows a few dozen fields per process)


def test_storage_is_the_domain_blocks_payload_and_rejects_bad_input(arch, rng):
    grid, field, Q0, p = _setup(rng, "f32")
    lay = K.BlockLayout(grid.mask)
    # every block holding a domain voxel, and no other, is stored: 4 B per stored voxel at f32
    B = K.BLOCK
    want = {tuple(ijk // B) for ijk in np.argwhere(grid.mask)}
    assert {tuple(c) for c in lay.coords} == want and lay.n_blocks == len(want)
    assert np.array_equal(lay.table[tuple(lay.coords.T)], np.arange(lay.n_blocks))
    assert np.count_nonzero(lay.table >= 0) == lay.n_blocks and lay.n_domain == grid.n_domain
    assert field.memory_bytes() == lay.n_blocks * B ** 3 * 4 + 4 * lay.table.size + 12 * lay.n_blocks
    assert field.memory_bytes() < 8 * grid.n_domain < 4 * grid.mask.size  # follows the domain, not the box
    fresh = K.CoverageField(grid, C_STAR, 3, max_range=1.0)
    q = fresh.to_numpy()
    assert np.all(q == 0) and not np.any(np.signbit(q))
    assert fresh.totals()[2] == grid.n_domain
    fresh.close()
    with pytest.raises(ValueError, match=">= 0"):
        field.load(-Q0 - 1.0)
    p["sensing_range"][0] = 1.5
    with pytest.raises(ValueError, match="max_range"):
        field.footprint_step(p, np.ones(3, bool), np.zeros((3, 3), bool), 0.1)
    K.release_field(field)


def test_block_form_dense_form_and_planes_agree(arch, rng, dtypes):
    grid, field, Q0, p = _setup(rng, dtypes[-1])
    field.footprint_step(p, np.ones(3, bool), ~np.eye(3, dtype=bool), dt=0.5)
    dense = field.to_numpy()
    coords, blocks = field.blocks()
    lay = field.layout
    assert np.array_equal(coords, lay.coords) and blocks.shape == (lay.n_blocks, K.BLOCK ** 3)
    assert np.array_equal(lay.to_dense(blocks), dense) and np.array_equal(lay.to_blocks(dense), blocks)
    for j in (0, grid.shape[1] // 2, grid.shape[1] - 1):
        assert np.array_equal(field.plane(j), dense[:, j, :])
    with pytest.raises(ValueError, match="plane j"):
        field.plane(grid.shape[1])
    other = K.acquire_field(grid, C_STAR, 3, max_range=1.0, dtype=dtypes[-1], chunk=64)
    other.load_blocks(blocks, now=field.now)
    assert np.array_equal(other.to_numpy(), dense)
    for f in (field, other):
        K.release_field(f)


def test_thread_pool_and_serial_footprint_loops_give_bitwise_the_same_result(arch, dtypes):
    """The CPU loop runs serially below ``parallel_min_voxels`` and on the thread pool above it; each
    chunk sums on its own, so the choice never changes a bit of the result."""
    for dtype in dtypes:
        grid, _, Q0, p = _setup(np.random.default_rng(11), dtype, n_agents=4)
        p["position"] = [[0.0, 0.0, 0.6], [0.2, 0.1, 0.7], [0.1, -0.2, 0.5], [-0.8, -0.8, 1.2]]
        nb = ~np.eye(4, dtype=bool)
        res = []
        for threshold in (0.0, float("inf")):
            f = K.CoverageField(grid, C_STAR, 4, max_range=1.0, dtype=dtype, chunk=64)
            f.parallel_min_voxels = threshold
            f.load(Q0)
            outs = [f.footprint_step(p, np.ones(4, bool), nb, dt=0.3) for _ in range(3)]
            res.append((np.array(outs), f.to_numpy()))
        assert res[0][0]["n_footprint"].sum() > 100
        assert np.array_equal(res[0][0], res[1][0]) and np.array_equal(res[0][1], res[1][1])



def test_values_at_the_domain_voxels_are_the_dense_field_at_the_mask(arch, rng):
    grid, field, Q0, p = _setup(rng, "f32")
    field.footprint_step(p, np.ones(len(p), bool), ~np.eye(len(p), dtype=bool), dt=0.5)
    dense = field.to_numpy()
    got = field.values_at(np.argwhere(grid.mask))
    assert got.dtype == np.float64 and got.shape == (grid.n_domain,)
    assert np.array_equal(got, dense[grid.mask]) and np.any(got != Q0[grid.mask])
