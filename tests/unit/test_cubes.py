"""Cube grid of §3.2: a partition of the domain voxels, shifted centroids, eq. 48 weights."""
from __future__ import annotations

import math

import numpy as np
import pytest

from geometry.cubes import CubeGrid
from geometry.domains import Cuboid, Hemisphere

R_SENSE = 0.5
SIDE = math.sqrt(2.0) * R_SENSE


@pytest.fixture(scope="module", params=["hemisphere", "cuboid"])
def setup(request):
    dom = Hemisphere(2.0) if request.param == "hemisphere" else Cuboid((2.55, 2.55, 2.3))
    grid = dom.make_grid(0.05)
    return dom, grid, CubeGrid.build(grid, SIDE)


def test_every_domain_voxel_is_in_exactly_one_cube(setup):
    _, grid, cubes = setup
    assert cubes.labels.shape == grid.shape and cubes.labels.dtype == np.int32
    assert np.array_equal(cubes.labels >= 0, grid.mask)
    assert cubes.n_voxels.sum() == grid.n_domain
    assert np.array_equal(np.bincount(cubes.labels[grid.mask], minlength=cubes.n_cubes), cubes.n_voxels)
    assert np.all(cubes.n_voxels > 0)  # empty cubes are dropped
    # and the cube a voxel is labelled with really is the cube around it
    centres = grid.centres()[grid.mask]
    lower = cubes.cube_centres[cubes.labels[grid.mask]] - SIDE / 2
    assert np.all(centres >= lower - 1e-12) and np.all(centres < lower + SIDE + 1e-12)


def test_cubes_start_at_the_domain_lower_corner(setup):
    dom, _, cubes = setup
    lo, _ = dom.bounds
    corner = (cubes.cube_centres - SIDE / 2 - lo) / SIDE
    assert np.allclose(corner, np.round(corner), atol=1e-9)
    assert np.isclose((cubes.cube_centres - SIDE / 2).min(axis=0), lo).all()


def test_volumes_are_voxel_counts_times_voxel_volume(setup):
    dom, grid, cubes = setup
    assert np.allclose(cubes.volumes, cubes.n_voxels * grid.voxel_volume)
    assert cubes.volumes.sum() == pytest.approx(dom.volume, rel=0.02)
    # a cube holds at most ceil(side / spacing) voxels per axis (side need not be a multiple)
    per_axis = np.ceil(SIDE / grid.spacing)
    assert np.all(cubes.n_voxels <= np.prod(per_axis))


def test_centroids_lie_inside_convex_domains(setup):
    dom, _, cubes = setup
    assert dom.contains(cubes.centroids).all()


def test_truncation_shifts_boundary_centroids_inward(setup):
    dom, grid, cubes = setup
    full = np.isclose(cubes.volumes, cubes.volumes.max())
    truncated = ~full
    assert truncated.any() and full.any()
    shift = cubes.centroids - cubes.cube_centres
    # untruncated cubes keep their geometric centre (up to the voxel lattice)
    assert np.all(np.abs(shift[full]) <= grid.spacing / 2 + 1e-12)
    # cubes whose centre lies outside D get a waypoint inside D
    out = ~dom.contains(cubes.cube_centres)
    assert out.any() and dom.contains(cubes.centroids[out]).all()
    # and the shift points back toward the domain's interior
    if isinstance(dom, Hemisphere):
        moved = truncated & (np.linalg.norm(shift, axis=1) > grid.spacing.max())
        assert moved.any()
        assert np.all(np.linalg.norm(cubes.centroids[moved], axis=1) < np.linalg.norm(cubes.cube_centres[moved], axis=1))
    else:
        _, hi = dom.bounds
        sticks_out = cubes.cube_centres + SIDE / 2 > hi + 1e-9
        assert np.all(shift[sticks_out] < 0)  # pulled back below the far faces
        assert np.all(np.abs(shift[~sticks_out]) <= grid.spacing.max() / 2 + 1e-12)


def test_cube_sums_integrate_over_each_cube(setup):
    _, grid, cubes = setup
    ones = np.ones(grid.shape)
    assert np.allclose(cubes.cube_sums(ones), cubes.volumes)
    z = grid.centres()[..., 2]
    assert np.allclose(cubes.cube_sums(z) / cubes.volumes, cubes.centroids[:, 2])
    with pytest.raises(ValueError, match="shape"):
        cubes.cube_sums(np.ones(5))


def test_eq48_weights_are_infinite_exactly_for_fully_covered_cubes(setup):
    _, grid, cubes = setup
    c_star = 2.0
    rng = np.random.default_rng(7)
    q = rng.uniform(0.0, 4.0, grid.shape)
    covered = np.zeros(cubes.n_cubes, bool)
    covered[::3] = True  # make every third cube fully covered
    vox_cov = covered[np.where(cubes.labels >= 0, cubes.labels, 0)] & (cubes.labels >= 0)
    q[vox_cov] = np.maximum(q[vox_cov], c_star)
    q[~vox_cov & (cubes.labels >= 0) & (q >= c_star)] = 0.0  # the others all have a gap
    # one partly covered cube with exactly one voxel short
    j = 1
    q[cubes.labels == j] = c_star + 1.0
    q[tuple(np.argwhere(cubes.labels == j)[0])] = c_star - 1e-9
    w = cubes.weights(q, c_star)
    assert np.array_equal(np.isinf(w), covered)
    assert np.all(np.isfinite(w[~covered]))
    expected = cubes.cube_sums(np.minimum(c_star, q))  # min{C*, Qhat} caps over-coverage
    assert np.allclose(w[~covered], expected[~covered])
    assert w[j] < c_star * cubes.volumes[j] and w[j] == pytest.approx(c_star * cubes.volumes[j], rel=1e-6)


def test_weights_ignore_voxels_outside_the_domain(setup):
    _, grid, cubes = setup
    q = np.where(grid.mask, 5.0, 0.0)  # outside voxels are zero but must not matter
    assert np.isinf(cubes.weights(q, 1.0)).all()


def test_bad_side_and_c_star_raise(setup):
    _, grid, cubes = setup
    with pytest.raises(ValueError, match="side"):
        CubeGrid.build(grid, 0.0)
    with pytest.raises(ValueError, match="c_star"):
        cubes.weights(np.zeros(grid.shape), -1.0)


def test_truncated_centroids_are_the_centroids_of_the_kept_voxels():
    grid = Hemisphere(radius=8.0).make_grid(0.5)
    cubes = CubeGrid.build(grid, 3.0)
    pts = grid.centres()[grid.mask]
    rho = np.linalg.norm(pts, axis=1)
    keep = (rho > 6.5) & (rho <= 7.5)
    W, nonempty = cubes.truncated_centroids(keep)
    lab = cubes.labels[grid.mask]
    for j in range(cubes.n_cubes):
        sel = keep & (lab == j)
        assert nonempty[j] == sel.any()
        if sel.any():
            np.testing.assert_allclose(W[j], pts[sel].mean(axis=0), rtol=0, atol=1e-9)
        else:
            np.testing.assert_array_equal(W[j], cubes.centroids[j])
    with pytest.raises(ValueError, match="one value per domain voxel"):
        cubes.truncated_centroids(keep[:-1])


def test_a_thin_outer_shell_has_waypoints_only_when_cubes_are_truncated_to_it():
    """README deviation 16: with R-sized cubes few ∂D-truncated centroids fall in a thin outer shell;
    truncating the cubes at the shell gives every cube that meets the shell a waypoint near it."""
    grid = Hemisphere(radius=40.0).make_grid(1.0)
    cubes = CubeGrid.build(grid, np.sqrt(2) * 10.0)
    pts = grid.centres()[grid.mask]
    rho = np.linalg.norm(pts, axis=1)
    inner = 39.0
    keep = rho > inner
    W, nonempty = cubes.truncated_centroids(keep)
    old = np.linalg.norm(cubes.centroids, axis=1) > inner
    assert 4 * old.sum() < nonempty.sum()
    assert nonempty.sum() >= 40
    # the waypoints sit in or just under the 1 m thick shell (a chord sags below a curved shell)
    r_w = np.linalg.norm(W[nonempty], axis=1)
    assert r_w.max() <= 40.0 and r_w.min() > inner - 3.0


def test_weights_on_listed_voxels_equal_eq_48_with_c_star_elsewhere():
    grid = Hemisphere(radius=8.0).make_grid(0.5)
    cubes = CubeGrid.build(grid, 3.0)
    rng = np.random.default_rng(4)
    c_star = 2.0
    q = rng.uniform(0, 2.5, grid.n_domain)
    voxels = np.flatnonzero(rng.uniform(size=grid.n_domain) < 0.3)
    full = np.full(grid.n_domain, c_star)
    full[voxels] = q[voxels]
    want = cubes.weights_on_domain(full, c_star)
    got = cubes.weights_on_voxels(voxels, q[voxels], c_star)
    assert np.array_equal(np.isinf(got), np.isinf(want)) and np.isfinite(got).sum() > 5
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=1e-12)
    with pytest.raises(ValueError, match="coverage values"):
        cubes.weights_on_voxels(voxels, q[:3], c_star)


def test_the_cube_of_a_voxel_is_arithmetic_and_matches_the_labels(setup):
    """CubeGrid keeps no per-voxel labels: cube_of((i, j, k)) is floor((centre − origin) / side) through
    the lattice lookup, the same as the box-sized ``labels`` map (built only on demand)."""
    _, grid, cubes = setup
    ijk = np.argwhere(grid.mask)
    np.testing.assert_array_equal(cubes.cube_of(ijk), cubes.labels[grid.mask])
    lat = np.floor((grid.centres()[grid.mask] - grid.origin) / SIDE).astype(np.int64)
    np.testing.assert_array_equal(cubes.lattice[tuple(lat.T)], cubes.cube_of(ijk))
    assert cubes.lattice.size < grid.mask.size / 100  # the lookup is over the cube grid, not the voxels


def test_cube_centroids_built_plane_by_plane_equal_one_pass_in_c_order(setup):
    """The centroid sums continue from plane to plane in C order: bitwise a single bincount over the domain."""
    _, grid, cubes = setup
    pts = grid.centres()[grid.mask]
    lab = cubes.labels[grid.mask]
    sums = np.stack([np.bincount(lab, weights=pts[:, d], minlength=cubes.n_cubes) for d in range(3)], axis=1)
    np.testing.assert_array_equal(cubes.centroids, sums / cubes.n_voxels[:, None])


def test_weights_from_sums_are_eq_48(setup):
    _, grid, cubes = setup
    rng = np.random.default_rng(9)
    q = rng.uniform(0, 3, grid.n_domain)
    c_star = 2.0
    lab = cubes.domain_labels
    capped = np.bincount(lab, weights=np.minimum(c_star, q), minlength=cubes.n_cubes)
    listed = np.bincount(lab, minlength=cubes.n_cubes)
    short = np.bincount(lab, weights=(q < c_star).astype(float), minlength=cubes.n_cubes)
    np.testing.assert_array_equal(cubes.weights_from_sums(capped, listed, short, c_star),
                                  cubes.weights_on_domain(q, c_star))
