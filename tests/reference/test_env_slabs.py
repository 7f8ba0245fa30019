"""Several environments on one field (issue 21): each env's slab is stepped as a field of its own, bitwise.

A field of B environments steps B teams in one launch; every env must get bitwise what a field of one
environment gives its team alone: the per-agent records, the epilogue's outputs, Q, Q at points and the
planning kernel's sums. Random teams (poses, attitudes, neighbours, inactive agents, epilogue inputs).
"""
import numpy as np
import pytest

from geometry.grid import Grid
from taichi_cov import kernels as K
from taichi_cov.kernels.env_slabs import EnvSlab
from taichi_cov.kernels.planning import ShellCubeSums
from taichi_cov.kernels.records import STAGE_IN_DTYPE

from test_kernel_matches_reference import random_agents

C_STAR = 10.0
N = 4


def _grid():
    shape = (36, 34, 26)
    origin = np.array([-1.8, -1.7, 0.0])
    g0 = Grid(origin, [0.1] * 3, np.ones(shape, bool))
    cent = g0.centres()
    return Grid(origin, [0.1] * 3, (np.linalg.norm(cent, axis=-1) < 1.7) & (cent[..., 2] >= 0))


def _team(rng, level):
    p = random_agents(rng, N, level)
    stage = np.zeros(N, dtype=STAGE_IN_DTYPE)
    for name in STAGE_IN_DTYPE.names:
        stage[name] = rng.integers(0, 6, stage[name].shape)
    stage["roll"] = 0.0 if level else rng.uniform(-0.3, 0.3, N)
    stage["target"] = p["position"] + rng.uniform(-0.2, 0.2, (N, 3))
    stage["gains"] = rng.normal(size=(N, 4))
    stage["thresholds"] = rng.uniform(0, 1, (N, 4))
    return p, rng.uniform(size=N) < 0.85, rng.uniform(size=(N, N)) < 0.5, stage


def _bits(records):
    """The records' words as integers: equality is bitwise (signed zeros, NaNs)."""
    return np.ascontiguousarray(records).view(np.uint64)


@pytest.mark.parametrize("dtype", ["f32", "f64"])
def test_each_environment_of_a_batch_field_steps_bitwise_as_a_field_of_its_own(arch, dtype, dtypes):
    if dtype not in dtypes:
        pytest.skip(f"{arch} computes {dtypes}")
    B = 3
    grid = _grid()
    rng = np.random.default_rng(21)
    batch = K.CoverageField(grid, C_STAR, N, max_range=1.0, dtype=dtype, chunk=64, n_envs=B)
    alone = [K.CoverageField(grid, C_STAR, N, max_range=1.0, dtype=dtype, chunk=64) for _ in range(B)]
    slabs = [EnvSlab(batch, e) for e in range(B)]
    try:
        for step in range(6):
            teams = [_team(rng, level=(step + e) % 2 == 0) for e in range(B)]  # level and tilted teams side by side
            for e, (p, act, nb, stage) in enumerate(teams):
                np.fill_diagonal(nb, False)
                slabs[e].stage_inputs[:] = stage
                alone[e].stage_inputs[:] = stage
            got = batch.footprint_batch(np.concatenate([t[0] for t in teams]), np.concatenate([t[1] for t in teams]),
                                        np.concatenate([t[2] for t in teams]), dt=0.4)
            for e, (p, act, nb, _) in enumerate(teams):
                want = alone[e].footprint_step(p, act, nb, dt=0.4)
                assert np.array_equal(_bits(got[e * N:(e + 1) * N]), _bits(want)), (step, e)
                assert np.array_equal(_bits(slabs[e].stage_outputs()), _bits(alone[e].stage_outputs())), (step, e)
        probe = np.argwhere(grid.mask)[rng.integers(0, grid.n_domain, 500)]
        for e in range(B):
            q = alone[e].to_numpy()
            assert q.max() > 0
            assert np.array_equal(slabs[e].to_numpy(), q)
            assert np.array_equal(slabs[e].values_at(probe), alone[e].values_at(probe))
        assert not np.array_equal(slabs[0].to_numpy(), slabs[1].to_numpy())  # the envs are their own
        # the planning sums on a slab are the sums on the field of its own
        ranges = np.array([[0, 36, 0, 34, 0, 26], [5, 20, 3, 30, 0, 12], [10, 14, 10, 14, 2, 9]], dtype=np.int32)
        balls = rng.uniform(-0.5, 0.5, (2, 3)), np.array([0.3, 0.2])
        for e in range(B):
            want = ShellCubeSums.of(alone[e])(ranges, 0.3, 1.4, *balls, C_STAR)
            assert np.array_equal(ShellCubeSums.of(slabs[e])(ranges, 0.3, 1.4, *balls, C_STAR), want)
        slabs[1].reset()  # one environment's Q back to 0; the others keep theirs
        assert slabs[1].to_numpy().max() == 0 and np.array_equal(slabs[2].to_numpy(), alone[2].to_numpy())
    finally:
        for f in (batch, *alone):
            f.close()


def test_a_batch_field_refuses_single_steps_decay_and_the_index_limit(arch):
    grid = _grid()
    f = K.CoverageField(grid, C_STAR, N, max_range=1.0, n_envs=2)
    try:
        p, act, nb, _ = _team(np.random.default_rng(0), True)
        with pytest.raises(ValueError, match="steps 2 environments; use footprint_batch"):
            f.footprint_step(p, act, nb, dt=0.1)
        with pytest.raises(ValueError, match=r"neighbours: expected an \(8, 4\) bool matrix"):
            f.footprint_batch(np.concatenate([p, p]), np.concatenate([act, act]), nb, dt=0.1)
        with pytest.raises(ValueError, match="env = 2: the field has environments 0 … 1"):
            EnvSlab(f, 2)
    finally:
        f.close()
    with pytest.raises(ValueError, match="information decay keeps one clock"):
        K.CoverageField(grid, C_STAR, N, max_range=1.0, n_envs=2, decay_rate=0.01)
    with pytest.raises(ValueError, match="n_envs = 0"):
        K.CoverageField(grid, C_STAR, N, max_range=1.0, n_envs=0)
    with pytest.raises(ValueError, match="exceed Taichi's 2\\^31 index limit: fewer environments"):
        K.CoverageField(grid, C_STAR, N, max_range=1.0, n_envs=2 ** 31 // 4096)
