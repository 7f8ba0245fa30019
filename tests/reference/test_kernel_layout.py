"""The coverage field's storage, limits and determinism (the footprint kernel's bookkeeping)."""
import numpy as np
import pytest

from geometry.grid import Grid
from taichi_cov import kernels as K

from test_kernel_matches_reference import C_STAR, _setup


def _fake_grid(shape):
    # a zero-stride mask: a grid of any shape without allocating it
    return Grid(np.zeros(3), [1.0] * 3, np.broadcast_to(np.zeros(1, bool), shape))


def test_grid_past_taichis_32_bit_index_limit_is_refused_with_the_limit_named():
    with pytest.raises(ValueError, match=r"2\^31"):
        K.CoverageField(_fake_grid((1300, 1300, 1300)), C_STAR, 1, max_range=1.0)
    with pytest.raises(ValueError, match="32-bit"):
        K.check_index_limit((4, 4, 2 ** 31))
    K.check_index_limit((1024, 1024, 2044))  # 2.14e9 cells: just under the limit, accepted


def test_waves_update_gives_bitwise_the_serial_result(arch, rng):
    for dtype in ("f32", "f64"):
        grid, _, Q0, p = _setup(np.random.default_rng(3), dtype, n_agents=4)
        p[:, :3] = [[0.0, 0.0, 0.6], [0.2, 0.1, 0.7], [0.1, -0.2, 0.5], [-0.8, -0.8, 1.2]]  # overlapping boxes
        nb = [np.array([j for j in range(4) if j != i], np.int32) for i in range(4)]
        res = []
        for update in ("serial", "waves"):
            f = K.CoverageField(grid, C_STAR, 4, max_range=1.0, dtype=dtype, chunk=64, update=update)
            f.load(Q0)
            outs = [f.footprint_step(p, np.ones(4, bool), nb, dt=0.3) for _ in range(3)]
            res.append((np.array(outs), f.to_numpy()))
        assert np.array_equal(res[0][0], res[1][0]) and np.array_equal(res[0][1], res[1][1])


def test_repeated_runs_are_bitwise_identical_and_neighbour_matrix_equals_lists(arch):
    grid, _, Q0, p = _setup(np.random.default_rng(7), "f32")
    nb = [np.array([j for j in range(3) if j != i], np.int32) for i in range(3)]
    mat = ~np.eye(3, dtype=bool)
    res = []
    for nbrs in (nb, nb, mat):
        f = K.CoverageField(grid, C_STAR, 3, max_range=1.0, chunk=64)
        f.load(Q0)
        res.append((np.array([f.footprint_step(p, np.ones(3, bool), nbrs, dt=0.5) for _ in range(3)]), f.to_numpy()))
    for r in res[1:]:
        assert np.array_equal(r[0], res[0][0]) and np.array_equal(r[1], res[0][1])


def test_storage_is_q_only_and_rejects_bad_input(arch, rng):
    grid, field, Q0, p = _setup(rng, "f32")
    assert field.memory_bytes() == np.count_nonzero(field._active_blocks()) * K.BLOCK ** 3 * 4
    fresh = K.CoverageField(grid, C_STAR, 3, max_range=1.0)
    q = fresh.to_numpy()
    assert np.all(q == 0) and not np.any(np.signbit(q))
    assert fresh.totals()[2] == grid.n_domain
    with pytest.raises(ValueError, match=">= 0"):
        field.load(-Q0 - 1.0)
    p[0, K.P_R] = 1.5
    with pytest.raises(ValueError, match="max_range"):
        field.footprint_step(p, np.ones(3, bool), [np.zeros(0, np.int32)] * 3, 0.1)


def test_thread_pool_and_serial_footprint_loops_give_bitwise_the_same_result(arch):
    """The CPU loop runs serially below ``parallel_min_voxels`` and on the thread pool above it; each
    chunk sums on its own, so the choice never changes a bit of the result."""
    for dtype in ("f32", "f64"):
        grid, _, Q0, p = _setup(np.random.default_rng(11), dtype, n_agents=4)
        p[:, :3] = [[0.0, 0.0, 0.6], [0.2, 0.1, 0.7], [0.1, -0.2, 0.5], [-0.8, -0.8, 1.2]]
        nb = ~np.eye(4, dtype=bool)
        res = []
        for threshold in (0.0, float("inf")):
            f = K.CoverageField(grid, C_STAR, 4, max_range=1.0, dtype=dtype, chunk=64)
            f.parallel_min_voxels = threshold
            f.load(Q0)
            outs = [f.footprint_step(p, np.ones(4, bool), nb, dt=0.3) for _ in range(3)]
            res.append((np.array(outs), f.to_numpy()))
        assert res[0][0][:, :, K.O_NFOOT].sum() > 100
        assert np.array_equal(res[0][0], res[1][0]) and np.array_equal(res[0][1], res[1][1])



def test_values_at_the_domain_voxels_are_the_dense_field_at_the_mask(arch, rng):
    grid, field, Q0, p = _setup(rng, "f32")
    field.footprint_step(p, np.ones(len(p), bool), ~np.eye(len(p), dtype=bool), dt=0.5)
    dense = field.to_numpy()
    got = field.values_at(np.argwhere(grid.mask))
    assert got.dtype == np.float64 and got.shape == (grid.n_domain,)
    assert np.array_equal(got, dense[grid.mask]) and np.any(got != Q0[grid.mask])
