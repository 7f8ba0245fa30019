"""Issue 23: box unions, the geodesic distance g from O, the descent tree, routes and flights along g."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as hst

from geometry.boxes import BoxUnion
from geometry.geodesic import ROUTE_FACTOR, GeodesicInputError, geodesic_field, hidden_voxels
from geometry.grid import Grid

#: the issue's TARDIS case rebuilt from boxes: a station room and a part behind a one-voxel wall, joined
#: by a passage at one end (0.5 m voxels)
H = 0.5  #: voxel edge of the property test [m]
TARDIS = [[-3, -3, 0, 4, 4, 3], [4, 2.5, 0, 4.5, 4, 3], [4.5, -3, 0, 9, 4, 3]]


def _flight_length(f, p):
    fl = f.flight(p)
    return fl, float(np.sum(np.linalg.norm(np.diff(fl, axis=0), axis=1)))


def test_box_union_answers_membership_volume_and_mesh_exactly():
    b = BoxUnion.from_rows([[0, 0, 0, 4, 2, 2], [3, 0, 0, 4, 6, 2]])
    assert b.volume == pytest.approx(24.0)
    m = b.to_trimesh()
    assert m.is_watertight and m.volume == pytest.approx(24.0)
    assert b.contains(np.array([[3.5, 5, 1], [1, 1, 1], [1, 4, 1]])).tolist() == [True, True, False]


def test_box_union_clamp_is_the_nearest_point_of_the_union():
    b = BoxUnion.from_rows([[0, 0, 0, 4, 2, 2], [3, 0, 0, 4, 6, 2]])
    out = b.clamp(np.array([[2.0, 4.0, 1.0], [1.0, 1.0, 1.0], [5.0, 5.0, 3.0]]))
    np.testing.assert_allclose(out, [[3.0, 4.0, 1.0], [1.0, 1.0, 1.0], [4.0, 5.0, 2.0]])


def test_box_union_rejects_a_box_without_volume():
    with pytest.raises(ValueError, match="box 1 has hi"):
        BoxUnion.from_rows([[0, 0, 0, 1, 1, 1], [0, 0, 0, 1, 0, 1]])


def test_geodesic_distance_in_a_convex_room_is_the_straight_distance():
    b = BoxUnion.from_rows([[-6, -6, 0, 6, 6, 4]])
    f = geodesic_field(b.make_grid(0.5))
    c = f.grid.centres()[f.grid.mask]
    straight = np.linalg.norm(c, axis=1)
    far = straight > 2.0
    rel = (f.voxel_g[far] - straight[far]) / straight[far]
    assert np.abs(rel).max() < 0.03  # second-order fast marching, first order next to the walls (deviation 77)
    assert np.median(np.abs(rel)) < 0.005
    assert f.unreachable == 0
    assert hidden_voxels(b, b.make_grid(0.5)) == 0


def test_geodesic_distance_goes_round_a_wall():
    b = BoxUnion.from_rows(TARDIS)
    grid = b.make_grid(0.5)
    f = geodesic_field(grid)
    p = np.array([6.0, 0.0, 1.0])
    # behind the wall: the way round through the passage at y in [2.5, 4] is much longer than |p|
    via = np.linalg.norm([4.25, 2.75, 0.75]) + np.linalg.norm(p - [4.25, 2.75, 0.75])
    assert via - 0.5 <= f(p)[0] <= via + 0.5
    assert f(p)[0] > 1.4 * np.linalg.norm(p)
    assert hidden_voxels(b, grid) > 0


def test_every_voxel_has_a_way_down_to_the_station():
    f = geodesic_field(BoxUnion.from_rows(TARDIS).make_grid(0.5))
    par = f.parent.ravel()
    g = f.g.ravel()
    vox = np.flatnonzero(f.grid.mask.ravel())
    has = par[vox] >= 0
    assert np.all(g[par[vox[has]]] < g[vox[has]])  # strictly down g: a tree, no cycles
    roots = vox[~has]
    assert np.all(np.linalg.norm(f.centre(roots), axis=1) <= np.linalg.norm(f.grid.spacing) + 1e-9)


def test_unreachable_voxels_are_counted_and_dropped():
    b = BoxUnion.from_rows([[-3, -3, 0, 3, 3, 3], [5, -3, 0, 8, 3, 3]])  # a second room with no door
    grid = b.make_grid(0.5)
    f = geodesic_field(grid)
    assert f.unreachable == int(np.count_nonzero(grid.mask & (grid.centres()[..., 0] > 4)))
    assert f.grid.n_domain == grid.n_domain - f.unreachable
    assert np.all(np.isinf(f.g[~f.grid.mask]))


def test_nothing_reachable_names_the_numbers():
    grid = Grid(np.array([3.0, 3.0, 0.0]), np.full(3, 0.5), np.ones((4, 4, 4), dtype=bool))
    with pytest.raises(GeodesicInputError, match="no domain voxel centre lies within 0.866 m of the station O"):
        geodesic_field(grid)


def test_volume_map_gives_shells_of_equal_volume():
    f = geodesic_field(BoxUnion.from_rows(TARDIS).make_grid(0.5))
    vm = f.volume_map()
    r_cr = 1.5
    b = vm.boundaries(f.R_D, r_cr, 5)
    assert b[0] == f.R_D and b[-1] == r_cr and np.all(np.diff(b) <= 0)
    vols = -np.diff(f.volume_below(b))
    assert np.ptp(vols) <= 2 * f.grid.voxel_volume * 8  # equal up to the voxels on the shells' level sets



@hst.composite
def box_unions(draw):
    """2-4 boxes on a 0.5 m lattice, O on the first box's floor, each box joined to the one before by an
    opening at least 1.5 m (3 voxels) wide and high: the resolution README's rule asks of doors."""
    q = lambda lo, hi: draw(hst.integers(int(round(lo * 2)), int(round(hi * 2)))) / 2.0
    rows = [[q(-3, -1), q(-3, -1), 0.0, q(0.5, 3), q(0.5, 3), q(1.5, 3)]]
    for _ in range(draw(hst.integers(1, 3))):
        p = rows[-1]
        ax = draw(hst.integers(0, 1))
        cr = 1 - ax
        c0 = q(p[cr], p[cr + 3] - 1.5)
        c1 = q(c0 + 1.5, p[cr + 3])
        start = q(p[ax], p[ax + 3])
        length = q(3, 6)
        a0, a1 = (start, start + length) if draw(hst.booleans()) else (start - length, start)
        row = [0.0] * 6
        row[ax], row[ax + 3], row[cr], row[cr + 3] = a0, a1, c0, c1
        row[5] = q(1.5, 3)
        rows.append(row)
    return rows


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(box_unions())
def test_every_return_flight_stays_inside_and_is_nearly_shortest(rows):
    """Every voxel's flight home stays in the domain, is within 5 % of the geodesic distance (a 4x finer
    fast marching as the reference), and the guard's bound ROUTE_FACTOR g(p) covers its length (so the
    return time L / U_max is at most ROUTE_FACTOR g / U_max <= 1.5 R_D / U_max, the lone agent's guard)."""
    b = BoxUnion.from_rows(rows)
    f = geodesic_field(b.make_grid(H))
    fine = geodesic_field(b.make_grid(H / 4))
    vox = np.flatnonzero(f.grid.mask.ravel())
    for v in vox:
        c = f.centre(v)
        fl, L = _flight_length(f, c)
        assert np.allclose(fl[-1], 0.0)  # it gets home
        t = np.linspace(0.0, 1.0, 11)[:, None, None]  # every leg (<= H / 2 long) at H / 20: inside the boxes
        assert np.all(b.contains((fl[:-1] + t * np.diff(fl, axis=0)).reshape(-1, 3))), c
        d = float(fine(c)[0])
        # 5 % beyond six voxels from O; nearer, where a route's voxel-centre corners weigh most, 0.3 voxel
        assert abs(L - d) <= (0.05 * d if d >= 6 * H else 0.3 * H), (c, L, d)
        g = float(f.g.ravel()[v])
        assert L <= ROUTE_FACTOR * g + 1e-9, (c, L, g)


def test_box_ranges_bound_g_over_each_box():
    f = geodesic_field(BoxUnion.from_rows(TARDIS).make_grid(0.5))
    lo = np.array([[0, 0, 0], [16, 0, 0], [14, 0, 0]])
    hi = np.array([[4, 4, 4], [24, 16, 8], [15, 11, 8]])  # the last box lies in the wall: no reachable voxel
    rmin, rmax = f.box_ranges(lo, hi)
    for k in range(2):
        sub = f.g[lo[k, 0]:hi[k, 0], lo[k, 1]:hi[k, 1], lo[k, 2]:hi[k, 2]]
        sub = sub[np.isfinite(sub)]
        assert (rmin[k], rmax[k]) == (sub.min(), sub.max())
    assert rmin[2] == np.inf and rmax[2] == -np.inf
