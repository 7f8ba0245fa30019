"""The pool of coverage fields: reuse within one Taichi program, empty after a re-init, bounded idle memory."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geometry.grid import Grid
from taichi_cov import kernels as K
from taichi_cov.step.arch import init_taichi

C_STAR = 10.0


def _grid(n: int = 8) -> Grid:
    return Grid(np.zeros(3), [0.5] * 3, np.ones((n, n, 4), bool))


def test_a_released_field_is_reused_for_its_layout_with_q_reset(arch):
    pool = K.FieldPool()
    grid = _grid()
    field = pool.acquire(grid, C_STAR, 2, max_range=1.0)
    field.load(np.full(grid.shape, 3.0))
    pool.release(field)
    assert pool.idle() == 1
    again = pool.acquire(grid, C_STAR, 2, max_range=1.0)
    assert again is field and pool.idle() == 0 and pool.fields_made == 1
    assert np.all(again.to_numpy() == 0)
    other = pool.acquire(grid, C_STAR, 3, max_range=1.0)  # another layout (team size): a new field
    assert other is not field and pool.fields_made == 2


def test_the_pool_keeps_at_most_per_layout_idle_fields_and_frees_the_rest(arch):
    pool = K.FieldPool(per_layout=1)
    grid = _grid()
    a, b = (pool.acquire(grid, C_STAR, 2, max_range=1.0) for _ in range(2))  # both in use at once
    assert a is not b and pool.fields_made == 2
    pool.release(a)
    pool.release(b)
    assert pool.idle() == 1 and not a.closed and b.closed


def test_the_pool_frees_the_longest_idle_fields_past_max_idle_and_never_refuses_a_layout(arch):
    pool = K.FieldPool(max_idle=2)
    fields = [pool.acquire(_grid(), C_STAR, n, max_range=1.0) for n in (2, 3, 4)]  # three classes (team sizes)
    assert pool.fields_made == 3
    for f in fields:
        pool.release(f)
    assert pool.idle() == 2 and fields[0].closed and not fields[1].closed and not fields[2].closed
    assert pool.acquire(_grid(), C_STAR, 3, max_range=1.0) is fields[1]  # still cached: no new compile
    assert pool.acquire(_grid(), C_STAR, 2, max_range=1.0) is not fields[0] and pool.fields_made == 4


def _hemisphere_grid(h: float, radius: float = 3.0) -> Grid:
    """A hemisphere of ``radius`` on voxels of ``h``: layouts of another origin, spacing, shape and block table."""
    n = int(np.ceil(radius / h))
    origin = np.array([-n * h, -n * h, 0.0])
    c = origin + (np.indices((2 * n, 2 * n, n)).transpose(1, 2, 3, 0) + 0.5) * h
    return Grid(origin, [h] * 3, np.linalg.norm(c, axis=-1) <= radius)


def _one_step(field) -> "tuple[np.ndarray, np.ndarray, dict]":
    """A step of three agents (two of them overlapping: solo and listed chunks) and what it leaves."""
    agents = np.zeros(3, dtype=K.AGENT_DTYPE)
    agents["position"] = [[0.4, 0.1, 1.0], [0.9, -0.3, 1.2], [-1.5, 1.0, 0.8]]
    agents["yaw"] = [0.3, 2.0, -1.0]
    agents["pitch"] = [0.2, 0.0, 0.1]
    agents["half_angle"] = 0.7
    agents["sensing_range"] = 1.5
    agents["mu"] = 20.0
    agents["body_radius"] = 0.3
    agents["shell_outer"] = 10.0
    agents["shell_inner"] = -1.0
    nbrs = ~np.eye(3, dtype=bool)
    out = field.footprint_step(agents, np.ones(3, bool), nbrs, 0.2)
    return out, field.to_numpy(), field.full_pass()


def test_a_field_given_another_layout_steps_it_bitwise_as_a_new_field_of_that_layout(arch):
    pool = K.FieldPool()
    first = pool.acquire(_hemisphere_grid(0.25), C_STAR, 3, max_range=1.5)
    _one_step(first)  # compiled, and Q left non-zero on the first layout
    pool.release(first)
    grid = _hemisphere_grid(0.2)  # another origin, spacing, shape, block table, footprint extent and chunk
    moved = pool.acquire(grid, C_STAR, 3, max_range=1.5)
    assert moved is first and pool.fields_made == 1 and moved.capacity_class == first.capacity_class
    fresh = K.CoverageField(grid, C_STAR, 3, max_range=1.5)
    try:
        assert fresh.capacity_class == moved.capacity_class
        (o1, q1, p1), (o2, q2, p2) = _one_step(moved), _one_step(fresh)
        assert o1.tobytes() == o2.tobytes() and q1.tobytes() == q2.tobytes() and p1 == p2
        assert np.count_nonzero(q1) > 0 and moved.shape == grid.shape
    finally:
        fresh.close()


def test_two_layouts_of_different_spacing_share_the_compiled_kernels(arch):
    pool = K.FieldPool()
    field = pool.acquire(_hemisphere_grid(0.25), C_STAR, 3, max_range=1.5)
    _one_step(field)
    field.plane(0)
    field.values_at(np.zeros((1, 3), np.int32))
    pool.release(field)
    compiled = K.compiled_kernel_count()
    for h in (0.24, 0.22, 0.2):  # three more layouts of the class: no kernel compiles again
        field = pool.acquire(_hemisphere_grid(h), C_STAR, 3, max_range=1.5)
        _one_step(field)
        field.plane(0)
        field.values_at(np.zeros((1, 3), np.int32))
        pool.release(field)
    assert K.compiled_kernel_count() == compiled and pool.fields_made == 1


def test_capacity_classes_double_and_step_finer_for_big_fields():
    from taichi_cov.kernels.block_field import CLASS_FINE_ABOVE, capacity_class

    assert [capacity_class(n, 16) for n in (1, 16, 17, 100, 1000)] == [16, 16, 32, 128, 1024]
    big = CLASS_FINE_ABOVE + 1  # past the threshold: a quarter of the leading power of two, ≤ 25 % over
    assert capacity_class(big, 16) == CLASS_FINE_ABOVE + CLASS_FINE_ABOVE // 4
    for n in (3 * 10 ** 7, 10 ** 8, 1_500_000_000):
        c = capacity_class(n, 16)
        assert n <= c <= 1.25 * n and capacity_class(c, 16) == c


def test_a_layout_that_does_not_fit_the_field_is_refused_in_one_line(arch):
    field = K.CoverageField(_hemisphere_grid(0.25), C_STAR, 3, max_range=1.5)
    try:
        with pytest.raises(ValueError, match="layout needs capacity"):
            field.relayout(_hemisphere_grid(0.05, radius=4.0))
    finally:
        field.close()


def test_a_field_of_another_pool_or_a_closed_field_is_not_taken(arch):
    mine, theirs = K.FieldPool(), K.FieldPool()
    field = theirs.acquire(_grid(), C_STAR, 2, max_range=1.0)
    mine.release(field)
    assert mine.idle() == 0 and not field.closed
    field.close()
    theirs.release(field)
    assert theirs.idle() == 0


_REINIT = """
import taichi as ti
from taichi_cov import kernels as K
from taichi_cov.step.arch import init_taichi
import numpy as np
from geometry.grid import Grid

C_STAR = 10.0
arch = {arch!r}
init_taichi(arch)
pool = K.FieldPool()
grid = Grid(np.zeros(3), [0.5] * 3, np.ones((8, 8, 4), bool))
old = pool.acquire(grid, C_STAR, 2, max_range=1.0)
pool.release(old)
K.release_field(K.acquire_field(grid, C_STAR, 2, max_range=1.0))
assert pool.idle() == 1 and K.FIELD_POOL.idle() == 1
ti.reset()
assert init_taichi(arch) == arch  # a new Taichi program
assert pool.idle() == 0 and pool.fields_made == 0 and K.FIELD_POOL.idle() == 0
new = pool.acquire(grid, C_STAR, 2, max_range=1.0)  # its count restarted too
assert new is not old
pool.release(old)  # a field of the finished program is never handed out again
assert pool.idle() == 0
pool.release(new)
assert pool.idle() == 1
assert not [k for k in vars(ti.lang.impl.get_runtime()) if "taichi_cov" in k]  # nothing stored on Taichi
print("ok")
"""


def test_a_reinitialised_taichi_runtime_starts_with_an_empty_pool(arch):
    """In a child process: re-initialising Taichi here would free every field the other tests of this
    worker hold."""
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    run = subprocess.run([sys.executable, "-c", _REINIT.format(arch=arch)], cwd=root, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and run.stdout.strip().endswith("ok"), run.stdout + run.stderr
