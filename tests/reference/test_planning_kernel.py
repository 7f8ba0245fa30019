"""The planning kernel's per-cube shell sums (taichi_cov/kernels/planning.py) against the NumPy ones
(taichi_cov/protocol/planning.py, by block) and against the NumPy reference of eq. 48 (CubeGrid.weights_on_voxels)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from geometry.cubes import CubeGrid
from geometry.domains import Cuboid, Hemisphere
from geometry.shells import shell_norm, shell_scale
from taichi_cov.kernels import CoverageField
from taichi_cov.kernels.planning import ShellCubeSums
from taichi_cov.protocol.planning import CubeBoxes, ShellBlocks, cube_sums, in_balls, sums_from_kernel


def _random_shell_and_balls(rng, grid, top: float, R: float, case: int, max_balls: int) -> tuple:
    """A random shell (inner, outer; every fourth case open to ∂D) and up to ``max_balls`` avoidance balls in the
    grid's box (centres, radii), drawn in the order the tests always drew them."""
    inner = float(rng.uniform(-1, 0.8 * top))
    outer = inner + float(rng.uniform(0.2, top)) if case % 4 else 1e30
    centres = rng.uniform(grid.origin, grid.upper, (int(rng.integers(0, max_balls + 1)), 3))
    radii = rng.uniform(0.2, 2.0, len(centres)) * R
    return inner, outer, centres, radii


@pytest.mark.parametrize("kind,decay", [("hemisphere", 0.0), ("cuboid", 0.0), ("hemisphere", 0.05)])
def test_kernel_cube_sums_equal_numpy_and_the_eq_48_reference(arch, kind, decay):
    rng = np.random.default_rng(21)
    dom, h, R = (Hemisphere(8.0), 0.5, 2.0) if kind == "hemisphere" else (Cuboid((2.55, 2.55, 2.3)), 0.05, 0.64)
    grid = dom.make_grid(h)
    c_star = 1.0
    field = CoverageField(grid, c_star, 3, R, dtype="f32", shell_scale=shell_scale(dom), decay_rate=decay)
    try:
        field.load(np.where(grid.mask, rng.uniform(0, 1.6, grid.shape), 0.0), now=0.0 if not decay else -3.0)
        cubes = CubeGrid.build(grid, math.sqrt(2) * R)
        blocks, boxes, kernel = ShellBlocks(grid, dom), CubeBoxes.of(cubes, dom), ShellCubeSums(field)
        pts = grid.centres()[grid.mask]
        rho = shell_norm(dom, pts)
        q_all = field.values_at(np.argwhere(grid.mask))
        top = float(rho.max())
        finite = 0
        for case in range(12):
            inner, outer, centres, radii = _random_shell_and_balls(rng, grid, top, R, case, max_balls=3)
            which = boxes.select(inner, outer)
            got = sums_from_kernel(cubes, which, kernel(boxes.ranges[which], inner, outer, centres, radii, c_star))
            want = cube_sums(blocks, cubes, inner, outer, centres, radii, c_star, field.values_at)
            for key in ("counts", "listed", "short"):
                np.testing.assert_array_equal(getattr(got, key), getattr(want, key), err_msg=key)
            np.testing.assert_allclose(got.capped, want.capped, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(got.coord_sums, want.coord_sums, rtol=1e-12, atol=1e-9)
            # the reference: eq. 48 on the augmented map Q̂ (C* in the balls) over the shell's voxels
            shell = np.flatnonzero((rho > inner) & (rho <= outer))
            qhat = q_all[shell]
            if len(radii):
                qhat = np.where(in_balls(pts[shell], centres, radii), np.maximum(qhat, c_star), qhat)
            ref = cubes.weights_on_voxels(shell, qhat, c_star)
            w = got.weights(cubes, c_star)
            np.testing.assert_array_equal(np.isinf(w), np.isinf(ref))
            np.testing.assert_allclose(w[np.isfinite(w)], ref[np.isfinite(ref)], rtol=1e-12)
            finite += int(np.isfinite(w).sum())
        assert finite > 10
    finally:
        field.close()


@pytest.mark.parametrize("decay", [0.0, 0.05])
def test_many_plans_sums_in_one_launch_are_each_plans_own_bitwise(arch, decay):
    """Deviation 142: ShellCubeSums.many (several plans' shells, balls and environments in one launch) gives each
    plan's rows bitwise as its own launch (the environments' offsets: tests/system/test_rl_vector.py's batches)."""
    rng = np.random.default_rng(142)
    dom, R = Hemisphere(8.0), 2.0
    grid = dom.make_grid(0.5)
    field = CoverageField(grid, 1.0, 3, R, dtype="f32", shell_scale=shell_scale(dom), decay_rate=decay)
    try:
        field.load(np.where(grid.mask, rng.uniform(0, 1.6, grid.shape), 0.0), now=-2.0 if decay else 0.0)
        cubes = CubeGrid.build(grid, math.sqrt(2) * R)
        boxes, kernel = CubeBoxes.of(cubes, dom), ShellCubeSums(field)
        top = float(shell_norm(dom, grid.centres()[grid.mask]).max())
        requests = []
        for case in range(9):
            inner, outer, centres, radii = _random_shell_and_balls(rng, grid, top, R, case, max_balls=4)
            which = boxes.select(inner, outer)
            requests.append((boxes.ranges[which], inner, outer, centres, radii, 0))
        requests.append((boxes.ranges[:0], 0.0, 1.0, np.zeros((0, 3)), np.zeros(0), 0))  # no cube listed
        alone = [kernel(r[0], r[1], r[2], r[3], r[4], 1.0, env=r[5]) for r in requests]
        together = kernel.many(requests, 1.0)
        assert [a.shape for a in alone] == [t.shape for t in together]
        for k, (a, t) in enumerate(zip(alone, together)):
            assert a.tobytes() == t.tobytes(), k
        assert sum(int((a[:, 1] > 0).sum()) for a in alone) > 20  # the shells really listed voxels
    finally:
        field.close()
