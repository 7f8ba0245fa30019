r"""The 13 sub-waypoints of waypoint scan mode (paper §3.4, Fig. 5-7, Theorem 5).

At each sub-waypoint the agent holds pitch 0 and yaws through 360 degrees. A spherical-sector
sensor (range R, half-angle alpha about its horizontal centre line) then sweeps

    swept(s) = {q : 0 < |q - s| < R  and  |elevation(q - s)| < alpha},

the points in range seen less than alpha above or below the horizontal: everything except two
blind cones straight above and below s. The cube D^j has side a = sqrt(2) R (§3.2); write
h = a/2 = R/sqrt(2) and put W^j at the origin.

Layout (Fig. 6 is not in the text; this is reconstructed from the proof of Theorem 5)
-----------------------------------------------------------------------------------
All 13 points lie in the vertical x-z plane through W^j ("a vertical plane bisecting D^j"):

* five on the vertical axis, at z = 0, +h, +h/2, -h/2, -h ("above and below W^j"). Their blind
  cones leave four gaps between neighbours, each a double cone of height h/4 = (sqrt(2)/8) R and
  radius (h/4) cot(alpha) -- exactly the gap size the proof states, which pins this spacing;
* eight lateral points, two per gap, at x = -h/2 and x = +h/2 and the gap's mid-height
  z = +3h/4, +h/4, -h/4, -3h/4.

Visiting order (wp = 1..13): 1 W^j; 2 top (z = h); 3 z = h/2 -- so that 2 and 3 bound the top gap
as in Fig. 7; 4 and 5 the left and right points of the top gap ("sub-waypoint 4 sweeps the left
half of the top gap"); 6-11 the other gaps' lateral points, snaking downwards ("sub-waypoints
5-11 sweep the remaining gaps"); 12 z = -h/2; 13 the bottom (z = -h).

Deviation from the paper: it puts the lateral points on the gaps' horizontal vertices, at
x = +-(h/4) cot(alpha). There the coverage only grazes: each axis sub-waypoint, and the segments
from it to the lateral points, are seen at exactly alpha, which the open sensor set excludes (at
alpha = pi/4 the axis points are never swept), and as alpha -> pi/2 the lateral points fall onto
the axis so the cube's vertical edges, at horizontal distance R from the axis, drop out of range.
At x = +-h/2 instead, independent of alpha:

Why it covers the whole closed cube [-h, h]^3 for every alpha in [pi/4, pi/2)
---------------------------------------------------------------------------
Let q = (x, y, z) in the cube, rho = sqrt(x^2 + y^2) <= R. Let A be the axis point nearest in
height, delta = |z - z_A| <= h/4, and m the lateral height nearest to z, |z - m| <= h/4.

1. A sweeps q unless (a) delta >= rho tan(alpha), or (b) rho^2 + delta^2 >= R^2 = 2 h^2.
2. Case (a): rho <= delta <= h/4 since tan(alpha) >= 1. Take the lateral point at height m on
   the side opposite to x. Its horizontal distance to q is >= h/2 > h/4 >= |z - m|, so the
   elevation is below atan(1/2) < pi/4 <= alpha; its distance is <= sqrt((3h/4)^2 + (h/4)^2)
   < R. (This also covers the axis points themselves.)
3. Case (b): rho^2 >= 2h^2 - h^2/16 forces |x|, |y| >= (sqrt(15)/4) h (near a vertical edge).
   Take the lateral point at height m on the same side as x. Horizontally it is >= |y| > h/4 >=
   |z - m| away (elevation < atan(0.26)), and its squared distance is <= (h/2)^2 + h^2 + (h/4)^2
   = (21/16) h^2 < 2h^2 = R^2.

So the union of the 13 swept sets is the whole cube, and since the swept sets only grow with
alpha, for every alpha in [pi/4, pi/2). There is slack, too: at alpha = pi/4 every point of the
cube is seen by some sub-waypoint at least 0.18 rad inside the sector edge *and* 0.18 R inside
the range (the cube corners are tightest, 1 - sqrt(21/32) = 0.19). That slack matters because
the beta term of eq. 3a blinds the real sensor at and above 45 degrees elevation whatever alpha
is, and dims it just below. ``tests/unit/test_subwaypoints.py`` checks coverage and slack on
dense lattices and shows that axis-only and on-vertex layouts leave gaps.
"""
from __future__ import annotations

import math

import numpy as np

from . import portable as pm

__all__ = ["sub_waypoints", "swept_by_scan", "cube_half_side", "N_SUB_WAYPOINTS"]

N_SUB_WAYPOINTS = 13

# (lateral x, z) offsets in units of h = a/2 = R / sqrt(2), in visiting order wp = 1..13.
_LAYOUT = np.array(
    [
        (0.0, 0.0),  # 1  W^j
        (0.0, 1.0),  # 2  top of the axis
        (0.0, 0.5),  # 3
        (-0.5, 0.75),  # 4  top gap, left
        (0.5, 0.75),  # 5  top gap, right
        (0.5, 0.25),  # 6
        (-0.5, 0.25),  # 7
        (-0.5, -0.25),  # 8
        (0.5, -0.25),  # 9
        (0.5, -0.75),  # 10
        (-0.5, -0.75),  # 11 bottom gap, left
        (0.0, -0.5),  # 12
        (0.0, -1.0),  # 13 bottom of the axis
    ]
)


def _check_R(R: float) -> float:
    R = float(R)
    if not math.isfinite(R) or R <= 0:
        raise ValueError(f"R (sensing range) must be a finite number > 0, got {R!r}")
    return R


def cube_half_side(R: float) -> float:
    """h = a/2 with a = sqrt(2) R, the cube side of §3.2."""
    return _check_R(R) / math.sqrt(2.0)


def sub_waypoints(center: np.ndarray, R: float, alpha: float) -> np.ndarray:
    """The 13 sub-waypoints about W^j = ``center``, shape (13, 3), row k is wp = k + 1.

    ``alpha`` must lie in [pi/4, pi/2), where Theorem 5 holds; the layout itself does not depend
    on it (see the module docstring for why).
    """
    c = np.asarray(center, dtype=np.float64).reshape(3)
    h = cube_half_side(R)
    alpha = float(alpha)
    if not (math.pi / 4 <= alpha < math.pi / 2):
        raise ValueError(f"alpha must be in [pi/4, pi/2) for Theorem 5, got {alpha!r}")
    out = np.zeros((N_SUB_WAYPOINTS, 3))
    out[:, 0] = _LAYOUT[:, 0] * h
    out[:, 2] = _LAYOUT[:, 1] * h
    return c + out


def swept_by_scan(points: np.ndarray, subwaypoints: np.ndarray, R: float, alpha: float) -> np.ndarray:
    """Boolean (n,): points swept by a 360-degree yaw at pitch 0 at any of ``subwaypoints``.

    Swept from s means 0 < |q - s| < R and |elevation(q - s)| < alpha, i.e. |dz| < tan(alpha) * (horizontal distance).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(subwaypoints, dtype=np.float64).reshape(-1, 3)
    R = _check_R(R)
    alpha = float(alpha)
    if not (0.0 < alpha <= math.pi / 2):
        raise ValueError(f"alpha must be in (0, pi/2], got {alpha!r}")
    out = np.zeros(len(p), dtype=bool)
    sa, ca = (float(v) for v in pm.sincos(alpha))
    s2, c2 = sa * sa, ca * ca
    for sk in s:  # 13 passes over the points: no (n, 13, 3) temporary
        d = p - sk
        horiz2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
        dz2 = d[:, 2] * d[:, 2]
        dist2 = horiz2 + dz2
        # |elevation| < alpha, with elevation = atan2(|dz|, horiz) in [0, pi/2], as squares: no angle, no
        # transcendental per point (issue 34): dz² cos²α < horiz² sin²α
        out |= (dist2 > 0) & (dist2 < R * R) & (dz2 * c2 < horiz2 * s2)
    return out
