"""The pool of coverage fields: reuse within one Taichi program, empty after a re-init, bounded idle memory."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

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
    fields = [pool.acquire(_grid(n), C_STAR, 2, max_range=1.0) for n in (8, 9, 10)]  # three layouts
    assert pool.fields_made == 3
    for f in fields:
        pool.release(f)
    assert pool.idle() == 2 and fields[0].closed and not fields[1].closed and not fields[2].closed
    assert pool.acquire(_grid(9), C_STAR, 2, max_range=1.0) is fields[1]  # still cached: no new compile
    assert pool.acquire(_grid(8), C_STAR, 2, max_range=1.0) is not fields[0] and pool.fields_made == 4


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
