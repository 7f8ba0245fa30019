"""Shells: eq. 30 and 33-36 give the paper's equal-volume partition, in every domain's norm."""
from __future__ import annotations

import math

import numpy as np
import pytest

from geometry.domains import Cuboid, Hemisphere, MeshDomain
from geometry.shells import (
    critical_radius,
    domain_radius,
    shell_mesh,
    shell_norm,
    shell_radii,
    subdomain_bounds,
    subdomain_index,
)


def _hemi_volume(outer, inner):
    return 2.0 / 3.0 * math.pi * (outer**3 - inner**3)


@pytest.mark.parametrize("R_D, R_cr, N", [(100.0, 30.0, 3), (100.0, 20.0, 5), (10.0, 0.0, 8), (2.3, 1.0, 31)])
def test_shells_have_equal_hemispherical_volume(R_D, R_cr, N):
    bounds = subdomain_bounds(R_D, R_cr, N)
    shells = bounds[:-1]
    assert len(shells) == N - 1
    vols = np.array([_hemi_volume(o, i) for i, o in shells])
    v_rem = 0.5 * (4.0 / 3.0 * math.pi * (R_D**3 - R_cr**3))  # eq. 33
    assert np.allclose(vols, v_rem / (N - 1), rtol=1e-12)  # eq. 34


def test_first_radius_is_eq35_closed_form():
    R_D, R_cr, N = 100.0, 25.0, 6
    R1 = (R_D**3 - (R_D**3 - R_cr**3) / (N - 1)) ** (1 / 3)
    assert shell_radii(R_D, R_cr, N)[0] == pytest.approx(R1, rel=1e-14)


def test_radii_strictly_decrease_from_R_D_to_R_cr_and_chain_without_gaps():
    R_D, R_cr, N = 50.0, 12.0, 9
    radii = shell_radii(R_D, R_cr, N)
    assert radii.shape == (N - 2,)
    chain = np.concatenate([[R_D], radii, [R_cr]])
    assert np.all(np.diff(chain) < 0)
    bounds = subdomain_bounds(R_D, R_cr, N)
    assert bounds[0][1] == R_D and bounds[-2][0] == R_cr and bounds[-1] == (0.0, R_cr)
    for (inner, _), (_, outer) in zip(bounds[:-1], bounds[1:]):
        assert inner == outer  # shell ell's inner radius is shell ell+1's outer radius


def test_shells_thin_outwards_as_footnote_1_states():
    chain = np.concatenate([[100.0], shell_radii(100.0, 10.0, 7), [10.0]])
    thickness = -np.diff(chain)  # D_1 (outermost) first
    assert np.all(np.diff(thickness) > 0)


def test_theorem_4_relation_for_a_vanishing_critical_ball():
    # R_cr -> 0: R_{N-2} = R_D / (N - 1)^(1/3), used in the proof of Theorem 4
    R_D, N = 100.0, 31
    assert shell_radii(R_D, 0.0, N)[-1] == pytest.approx(R_D / (N - 1) ** (1 / 3), rel=1e-12)


def test_two_agents_give_one_shell_and_the_critical_ball():
    assert shell_radii(10.0, 4.0, 2).size == 0
    assert subdomain_bounds(10.0, 4.0, 2) == [(4.0, 10.0), (0.0, 4.0)]


@pytest.mark.parametrize(
    "args, field",
    [((10.0, 2.0, 1), "N"), ((10.0, 2.0, 2.5), "N"), ((0.0, 0.0, 3), "R_D"), ((10.0, 10.0, 3), "R_cr"), ((10.0, -1.0, 3), "R_cr")],
)
def test_bad_partition_arguments_raise(args, field):
    with pytest.raises(ValueError, match=field):
        shell_radii(*args)


def test_critical_radius_is_eq30_and_capped_at_one_nth_of_the_volume():
    R_D, N = 100.0, 4
    cap = (R_D**3 / N) ** (1 / 3)
    assert critical_radius(R_D, N, kappa=10.0, V=11.1, V_co=10.0) == pytest.approx(11.0)
    assert critical_radius(R_D, N, kappa=1e3, V=12.0, V_co=10.0) == pytest.approx(cap)
    assert _hemi_volume(cap, 0.0) == pytest.approx(_hemi_volume(R_D, 0.0) / N)
    assert critical_radius(R_D, N, kappa=10.0, V=9.0, V_co=10.0) == 0.0


def test_subdomain_index_assigns_every_point_to_one_subdomain():
    bounds = subdomain_bounds(10.0, 3.0, 4)
    outer = [b[1] for b in bounds]
    rho = np.array([0.0, 3.0, 3.0001, outer[2], outer[1], outer[1] + 1e-9, 10.0, 10.1])
    assert subdomain_index(rho, bounds).tolist() == [3, 3, 2, 2, 1, 0, 0, -1]


def test_cuboid_shell_norm_fraction_is_cubic_like_a_hemisphere():
    dom = Cuboid((2.55, 2.55, 2.3))
    R_D = domain_radius(dom)
    assert R_D == 2.3
    g = dom.make_grid(0.05)
    rho = shell_norm(dom, g.centres()[g.mask])
    assert rho.max() <= R_D + 1e-12
    for r in (0.5, 1.0, 1.5, 2.0):
        assert np.mean(rho <= r) == pytest.approx((r / R_D) ** 3, abs=0.02)


def test_cuboid_shell_norm_level_sets_are_similar_boxes():
    dom = Cuboid((4.0, 2.0, 1.0))
    pts = np.array([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.5, 0.5], [2.0, 1.0, 1.0]])
    assert np.allclose(shell_norm(dom, pts), [1.0, 1.0, 1.0, 0.5, 1.0])


def test_cuboid_shell_volumes_are_equal_on_the_grid():
    dom = Cuboid((2.0, 3.0, 1.5))
    g = dom.make_grid(0.025)
    bounds = subdomain_bounds(domain_radius(dom), 0.5, 5)
    idx = subdomain_index(shell_norm(dom, g.centres()[g.mask]), bounds)
    counts = np.bincount(idx, minlength=5)[:-1]
    assert np.all(idx >= 0)
    assert np.allclose(counts / counts.mean(), 1.0, atol=0.03)


def test_hemisphere_and_mesh_use_euclidean_norm_and_radius(tmp_path):
    dom = Hemisphere(3.0)
    p = np.array([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]])
    assert np.allclose(shell_norm(dom, p), [3.0, 0.0])
    assert domain_radius(dom) == 3.0
    mesh_dom = MeshDomain.from_file(dom.export(tmp_path / "h.stl"))
    assert domain_radius(mesh_dom) == pytest.approx(3.0)
    assert np.allclose(shell_norm(mesh_dom, p), [3.0, 0.0])


@pytest.mark.parametrize("dom", [Hemisphere(2.0), Cuboid((2.0, 3.0, 1.5))], ids=["hemisphere", "cuboid"])
def test_shell_meshes_are_closed_with_the_shell_volume(dom):
    R_D = domain_radius(dom)
    full = dom.volume
    for inner, outer in subdomain_bounds(R_D, 0.4 * R_D, 4):
        mesh = shell_mesh(dom, inner, outer)
        assert mesh.is_watertight and mesh.is_winding_consistent
        expected = full * ((outer / R_D) ** 3 - (inner / R_D) ** 3)
        assert mesh.volume == pytest.approx(expected, rel=1e-2)


def test_mesh_domain_shell_mesh_is_a_closed_euclidean_shell(tmp_path):
    dom = MeshDomain.from_file(Hemisphere(2.0).export(tmp_path / "h.ply"))
    mesh = shell_mesh(dom, 1.0, 2.0)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(_hemi_volume(2.0, 1.0), rel=1e-2)


@pytest.mark.parametrize("dom", [Hemisphere(10.0), Cuboid((4.0, 6.0, 3.0))])
def test_shell_norm_bounds_contain_rho_of_every_point_of_a_box(dom):
    """The ρ range of a box, from its nearest and farthest points per axis, holds every point's ρ and is tight."""
    from geometry.shells import shell_norm_bounds

    rng = np.random.default_rng(2)
    lo = rng.uniform(-8, 8, (200, 3))
    hi = lo + rng.uniform(0, 4, (200, 3))
    rmin, rmax = shell_norm_bounds(dom, lo, hi)
    for b in range(200):
        pts = rng.uniform(lo[b], hi[b], (300, 3))
        corners = np.array(np.meshgrid(*zip(lo[b], hi[b]), indexing="ij")).reshape(3, -1).T
        rho = shell_norm(dom, np.vstack([pts, corners]))
        assert rho.min() >= rmin[b] - 1e-12 and rho.max() <= rmax[b] + 1e-12
        assert rho.max() == pytest.approx(rmax[b], rel=1e-12)  # a corner is the farthest point
