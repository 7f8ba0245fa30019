"""Theorem 5: yawing at the 13 sub-waypoints sweeps the whole cube for pi/4 <= alpha < pi/2."""
from __future__ import annotations

import math

import numpy as np
import pytest

from geometry.subwaypoints import N_SUB_WAYPOINTS, cube_half_side, sub_waypoints, swept_by_scan

ALPHAS = [math.pi / 4, 0.9, 1.0, math.pi / 3, 1.3, 1.5, math.pi / 2 - 1e-6]
RANGES = [0.4, 1.0, 3.7]


def _cube_samples(center, R, n_lattice=40, n_random=20000, seed=0):
    h = cube_half_side(R)
    g = np.linspace(-h, h, n_lattice)  # includes faces, edges and corners
    lattice = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    rand = np.random.default_rng(seed).uniform(-h, h, size=(n_random, 3))
    corners = np.array([[sx, sy, sz] for sx in (-h, h) for sy in (-h, h) for sz in (-h, h)])
    return center + np.vstack([lattice, rand, corners])


@pytest.mark.parametrize("R", RANGES)
@pytest.mark.parametrize("alpha", ALPHAS)
def test_thirteen_sub_waypoints_sweep_every_point_of_the_cube(alpha, R):
    center = np.array([3.0, -1.0, 2.5])
    wps = sub_waypoints(center, R, alpha)
    assert wps.shape == (N_SUB_WAYPOINTS, 3)
    pts = _cube_samples(center, R)
    pts = np.vstack([pts, wps])  # the sub-waypoints themselves must be seen from another one
    assert swept_by_scan(pts, wps, R, alpha).all()


def test_coverage_keeps_slack_in_angle_and_range():
    # a sensor 0.15 rad narrower than pi/4 and 15 % shorter still sweeps the cube
    R = 1.0
    wps = sub_waypoints(np.zeros(3), R, math.pi / 4)
    pts = _cube_samples(np.zeros(3), R, n_lattice=30, n_random=5000)
    assert swept_by_scan(pts, wps, 0.85 * R, math.pi / 4 - 0.15).all()


def test_layout_lies_in_the_bisecting_plane_inside_the_cube_centre_first():
    center = np.array([1.0, 2.0, 3.0])
    R = 2.0
    h = cube_half_side(R)
    wps = sub_waypoints(center, R, 1.0)
    assert np.allclose(wps[0], center)  # wp 1 is W^j
    assert np.allclose(wps[:, 1], center[1])  # vertical plane through W^j
    assert np.all(np.abs(wps - center) <= h + 1e-12)
    axis = np.isclose(wps[:, 0], center[0])
    assert axis.sum() == 5 and np.allclose(np.sort(wps[axis, 2] - center[2]), [-h, -h / 2, 0, h / 2, h])
    lateral = ~axis
    assert np.allclose(np.abs(wps[lateral, 0] - center[0]), h / 2)
    assert np.allclose(np.sort(np.unique(np.round((wps[lateral, 2] - center[2]) / h, 9))), [-0.75, -0.25, 0.25, 0.75])
    # 2 and 3 bound the top gap, 4 and 5 are its left and right points (paper's Fig. 7 text)
    assert np.allclose(wps[1:3, 2] - center[2], [h, h / 2])
    assert np.allclose(wps[3:5, 2] - center[2], 0.75 * h) and wps[3, 0] < center[0] < wps[4, 0]


def _naive_layout(center, R):
    """Sub-waypoints straight above and below W^j only (the paper's Fig. 5a)."""
    h = cube_half_side(R)
    return center + np.array([[0, 0, z] for z in (0.0, h, h / 2, -h / 2, -h)])


@pytest.mark.parametrize("alpha", [math.pi / 4, 1.0, 1.3])
def test_above_and_below_only_leaves_gaps(alpha):
    R = 1.0
    h = cube_half_side(R)
    c = np.zeros(3)
    pts = _cube_samples(c, R)
    swept = swept_by_scan(pts, _naive_layout(c, R), R, alpha)
    assert not swept.all()
    # the blind double cones between axis points and the far vertical edges are missed
    gap_centre = np.array([[0.0, 0.0, 0.75 * h + 1e-3], [h, h, 0.75 * h]])
    assert not swept_by_scan(gap_centre, _naive_layout(c, R), R, alpha).any()
    assert swept_by_scan(gap_centre, sub_waypoints(c, R, alpha), R, alpha).all()


def _on_vertex_layout(center, R, alpha):
    """The paper's literal choice: lateral points on the gaps' vertices, (h/4) cot(alpha) out."""
    h = cube_half_side(R)
    r = h / 4 / math.tan(alpha)
    lat = [[sx * r, 0.0, z] for z in (0.75 * h, 0.25 * h, -0.25 * h, -0.75 * h) for sx in (-1, 1)]
    return np.vstack([_naive_layout(center, R), center + np.array(lat)])


def test_lateral_points_on_the_gap_vertices_only_graze_the_gaps():
    R = 1.0
    h = cube_half_side(R)
    c = np.zeros(3)
    # at alpha = pi/4 the axis sub-waypoints are seen exactly on the sector edge: not swept
    literal = _on_vertex_layout(c, R, math.pi / 4)
    assert not swept_by_scan(_naive_layout(c, R), literal, R, math.pi / 4).all()
    # near pi/2 the lateral points collapse onto the axis and the vertical edges fall out of range
    literal = _on_vertex_layout(c, R, 1.5)
    edge = np.array([[h, h, 0.97 * h], [-h, h, 0.45 * h], [h, -h, -0.03 * h]])
    assert not swept_by_scan(edge, literal, R, 1.5).any()
    assert swept_by_scan(edge, sub_waypoints(c, R, 1.5), R, 1.5).all()


def test_swept_set_is_range_and_elevation_limited():
    s = np.zeros((1, 3))
    R, alpha = 1.0, math.pi / 4
    pts = np.array(
        [
            [0.5, 0.0, 0.0],  # horizontal, in range
            [0.0, 0.0, 0.5],  # straight above: blind
            [0.5, 0.0, 0.49],  # just below 45 degrees
            [0.5, 0.0, 0.51],  # just above 45 degrees
            [1.0, 0.0, 0.0],  # exactly at range: open set
            [0.0, 0.0, 0.0],  # the sub-waypoint itself
            [-0.3, 0.4, -0.2],  # any azimuth, below the horizontal
        ]
    )
    assert swept_by_scan(pts, s, R, alpha).tolist() == [True, False, True, False, False, False, True]


@pytest.mark.parametrize("alpha", [0.7, math.pi / 2, -1.0])
def test_alpha_outside_theorem_5_range_is_refused(alpha):
    with pytest.raises(ValueError, match="alpha"):
        sub_waypoints(np.zeros(3), 1.0, alpha)


def test_bad_range_is_refused():
    with pytest.raises(ValueError, match="R"):
        sub_waypoints(np.zeros(3), 0.0, 1.0)
