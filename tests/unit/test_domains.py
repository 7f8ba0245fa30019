"""Domains: analytic geometry agrees with meshes, grids converge, files are validated."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from geometry.domains import Cuboid, Hemisphere, MeshDomain
from geometry.grid import Grid

RNG = np.random.default_rng(20240611)


def _random_points(domain, n=1500, pad=0.2):
    lo, hi = domain.bounds
    span = hi - lo
    return RNG.uniform(lo - pad * span, hi + pad * span, size=(n, 3))


def test_hemisphere_contains_agrees_with_its_mesh_away_from_the_surface():
    dom = Hemisphere(2.0)
    mesh = dom.to_trimesh(resolution=64)
    p = _random_points(dom)
    # Keep out of the tessellation band: the inscribed mesh sags by up to R (pi/64)^2 ~ 5e-3 R.
    band = 1e-2 * dom.radius
    keep = (np.abs(np.linalg.norm(p, axis=1) - dom.radius) > band) & (np.abs(p[:, 2]) > 1e-3)
    p = p[keep]
    assert np.array_equal(dom.contains(p), mesh.contains(p))
    assert 0.2 < dom.contains(p).mean() < 0.8  # both answers are exercised


def test_cuboid_contains_agrees_with_its_mesh():
    dom = Cuboid((2.55, 2.55, 2.3))
    mesh = dom.to_trimesh()
    p = _random_points(dom)
    lo, hi = dom.bounds
    keep = np.min(np.minimum(np.abs(p - lo), np.abs(p - hi)), axis=1) > 1e-3
    p = p[keep]
    assert np.array_equal(dom.contains(p), mesh.contains(p))
    assert 0.2 < dom.contains(p).mean() < 0.8


@pytest.mark.parametrize("dom", [Hemisphere(1.5), Cuboid((2.0, 3.0, 1.0))], ids=["hemisphere", "cuboid"])
def test_meshes_are_closed_and_have_the_analytic_volume(dom):
    mesh = dom.to_trimesh()
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(dom.volume, rel=5e-3)
    assert np.allclose(mesh.bounds, np.array(dom.bounds), atol=1e-9)


def test_hemisphere_volume_and_bounds_are_analytic():
    dom = Hemisphere(3.0)
    assert dom.volume == pytest.approx(2 / 3 * math.pi * 27)
    lo, hi = dom.bounds
    assert np.allclose(lo, [-3, -3, 0]) and np.allclose(hi, [3, 3, 3])
    assert dom.contains(np.array([[0, 0, 0], [0, 0, 3], [3, 0, 0], [0, 0, -1e-9], [0, 0, 3 + 1e-9]])).tolist() == [
        True,
        True,
        True,
        False,
        False,
    ]


@pytest.mark.parametrize("dom", [Hemisphere(1.0), Cuboid((1.0, 0.7, 0.45))], ids=["hemisphere", "cuboid"])
def test_mask_volume_converges_to_domain_volume(dom):
    errors = []
    for h in (0.2, 0.1, 0.05, 0.025):
        g = dom.make_grid(h)
        errors.append(abs(g.n_domain * g.voxel_volume - dom.volume) / dom.volume)
    assert errors[-1] < 0.02
    assert errors[-1] <= errors[0]


def test_make_grid_starts_at_lower_bound_and_covers_the_bounds():
    dom = Cuboid((1.0, 0.7, 0.45))
    g = dom.make_grid((0.1, 0.15, 0.2))
    lo, hi = dom.bounds
    assert isinstance(g, Grid)
    assert np.allclose(g.origin, lo)
    assert g.shape == (10, 5, 3)  # ceil(1/0.1), ceil(0.7/0.15), ceil(0.45/0.2)
    assert np.all(g.upper >= hi - 1e-12)
    assert np.array_equal(g.mask.ravel(), dom.contains(g.centres().reshape(-1, 3)))


def test_mesh_domain_from_exported_stl_reproduces_the_primitive_mask(tmp_path):
    dom = Hemisphere(1.0)
    path = dom.export(tmp_path / "dome.stl")
    loaded = MeshDomain.from_file(path)
    assert loaded.volume == pytest.approx(dom.volume, rel=1e-2)
    a = dom.make_grid(0.125)
    b = loaded.make_grid(0.125)
    assert a.shape == b.shape and np.allclose(a.origin, b.origin)
    differ = int(np.sum(a.mask != b.mask))
    # boundary voxels: domain voxels with an outside neighbour
    m = a.mask
    padded = np.pad(m, 1)
    interior = m.copy()
    for ax in range(3):
        interior &= np.roll(padded, 1, ax)[1:-1, 1:-1, 1:-1] & np.roll(padded, -1, ax)[1:-1, 1:-1, 1:-1]
    n_boundary = int(np.sum(m & ~interior))
    assert differ <= 0.05 * n_boundary
    assert loaded.contains(np.array([[0.0, 0.0, 0.5]]))[0]
    assert "dome.stl" in loaded.describe()


def test_cuboid_exported_as_obj_and_ply_loads_back(tmp_path):
    dom = Cuboid((2.0, 1.0, 0.5))
    for ext in ("obj", "ply"):
        loaded = MeshDomain.from_file(dom.export(tmp_path / f"box.{ext}"))
        assert loaded.volume == pytest.approx(dom.volume)
        assert np.allclose(np.array(loaded.bounds), np.array(dom.bounds))


def test_non_watertight_mesh_is_refused_naming_the_file(tmp_path):
    box = trimesh.creation.box()
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)
    path = tmp_path / "leaky.stl"
    open_box.export(path)
    with pytest.raises(ValueError, match=r"leaky\.stl.*not watertight"):
        MeshDomain.from_file(path)


@pytest.mark.parametrize("content", [b"", b"this is not a mesh at all"], ids=["empty", "garbage"])
def test_unreadable_or_empty_mesh_file_is_refused_naming_the_file(tmp_path, content):
    path = tmp_path / "broken.stl"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=r"broken\.stl"):
        MeshDomain.from_file(path)


def test_missing_mesh_file_is_refused_naming_the_file(tmp_path):
    with pytest.raises(ValueError, match=r"nowhere\.ply"):
        MeshDomain.from_file(tmp_path / "nowhere.ply")


def test_export_refuses_to_overwrite_unless_asked(tmp_path):
    dom = Hemisphere(1.0)
    path = tmp_path / "d.stl"
    dom.export(path)
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        Cuboid((1.0, 1.0, 1.0)).export(path)
    assert path.read_bytes() == before
    Cuboid((1.0, 1.0, 1.0)).export(path, overwrite=True)
    assert path.read_bytes() != before


def test_export_rejects_unknown_format(tmp_path):
    with pytest.raises(ValueError, match="xyz"):
        Hemisphere(1.0).export(tmp_path / "d.xyz")


@pytest.mark.parametrize("margin", [0.0, 0.05, 0.3])
def test_hemisphere_clamp_projects_into_the_shrunk_domain(margin):
    dom = Hemisphere(1.0)
    p = _random_points(dom, n=3000, pad=0.5)
    q = dom.clamp(p, margin)
    tol = 1e-12
    assert np.all(np.linalg.norm(q, axis=1) <= dom.radius - margin + tol)
    assert np.all(q[:, 2] >= margin - tol)
    inner = (np.linalg.norm(p, axis=1) <= dom.radius - margin) & (p[:, 2] >= margin)
    assert np.array_equal(q[inner], p[inner])  # points already inside are untouched
    assert np.allclose(dom.clamp(q, margin), q)  # a projection is idempotent
    # and it is the nearest point: no sampled point of the shrunk set is closer
    cand = _random_points(dom, n=4000, pad=0.0)
    cand = cand[(np.linalg.norm(cand, axis=1) <= dom.radius - margin) & (cand[:, 2] >= margin)]
    d_q = np.linalg.norm(p[:50] - q[:50], axis=1)
    d_c = np.linalg.norm(p[:50, None, :] - cand[None], axis=2).min(axis=1)
    assert np.all(d_q <= d_c + 1e-12)


def test_cuboid_clamp_clips_into_the_shrunk_box():
    dom = Cuboid((2.0, 1.0, 0.5))
    p = _random_points(dom, n=2000, pad=0.5)
    q = dom.clamp(p, 0.1)
    lo, hi = dom.bounds
    assert np.all(q >= lo + 0.1 - 1e-12) and np.all(q <= hi - 0.1 + 1e-12)
    assert dom.contains(q).all()


def test_mesh_clamp_moves_outside_points_inside(tmp_path):
    loaded = MeshDomain.from_file(Cuboid((2.0, 1.0, 0.5)).export(tmp_path / "b.stl"))
    p = RNG.uniform([-2, -2, -1], [2, 2, 1.5], size=(300, 3))
    for margin in (0.0, 0.05):
        q = loaded.clamp(p, margin)
        assert loaded.contains(q).all()
        inside = Cuboid((2.0, 1.0, 0.5)).contains(p)
        deep = inside & np.all(np.abs(p - [0, 0, 0.25]) < np.array([1.0, 0.5, 0.25]) - 0.06, axis=1)
        assert np.allclose(q[deep], p[deep])


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: Hemisphere(0.0), "radius"),
        (lambda: Hemisphere(-1.0), "radius"),
        (lambda: Hemisphere(float("nan")), "radius"),
        (lambda: Cuboid((1.0, 0.0, 1.0)), r"size\[1\]"),
        (lambda: Cuboid((1.0, 1.0)), "size"),
        (lambda: Hemisphere(1.0).make_grid(0.0), "spacing"),
        (lambda: Hemisphere(1.0).make_grid((0.1, 0.1)), "spacing"),
        (lambda: Hemisphere(1.0).clamp(np.zeros((1, 3)), margin=0.6), "margin"),
        (lambda: Cuboid((1.0, 1.0, 1.0)).clamp(np.zeros((1, 3)), margin=-0.1), "margin"),
    ],
)
def test_bad_parameters_raise_value_error_naming_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_domains_are_frozen_and_reject_unknown_keywords():
    dom = Hemisphere(1.0)
    with pytest.raises(Exception):
        dom.radius = 2.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        Hemisphere(1.0, centre=(0, 0, 0))  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        dom.make_grid(0.1, padding=1)  # type: ignore[call-arg]
    assert "hemisphere" in dom.describe() and "cuboid" in Cuboid((1, 2, 3)).describe()


def test_domain_voxels_in_ball_match_a_full_scan():
    """The bounding-box ball query returns exactly the domain voxels a brute-force scan finds, in mask order."""
    grid = Hemisphere(radius=6.0).make_grid(0.5)
    pts = grid.centres()[grid.mask]
    rng = np.random.default_rng(3)
    for centre, radius in [(rng.uniform(-7, 7, 3), rng.uniform(0.3, 4.0)) for _ in range(25)] + [((0, 0, 0), 20.0),
                                                                                               ((50, 0, 0), 1.0)]:
        want = np.flatnonzero(np.sum((pts - np.asarray(centre)) ** 2, axis=1) <= radius ** 2)
        got = grid.domain_voxels_in_ball(centre, radius)
        assert np.array_equal(got, want)
    assert grid.domain_voxels_in_ball((0, 0, 1), 20.0).size == grid.n_domain


def test_domain_ijk_in_ball_are_the_ball_query_in_c_order():
    grid = Hemisphere(radius=6.0).make_grid(0.5)
    ijk_all = np.argwhere(grid.mask)
    rng = np.random.default_rng(8)
    for _ in range(20):
        c, r = rng.uniform(-7, 7, 3), rng.uniform(0.3, 4.0)
        np.testing.assert_array_equal(grid.domain_ijk_in_ball(c, r), ijk_all[grid.domain_voxels_in_ball(c, r)])


def test_the_mask_is_built_plane_by_plane_as_contains_of_every_centre():
    for dom in (Hemisphere(3.0), Cuboid((2.0, 1.0, 1.5))):
        g = dom.make_grid(0.1)
        np.testing.assert_array_equal(g.mask.ravel(), dom.contains(g.centres().reshape(-1, 3)))
