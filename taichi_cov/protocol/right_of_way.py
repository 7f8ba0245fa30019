"""Right of way between flights that meet head-on along the geodesic routes (issue 34, README deviation 98).

Under ``domain.distance = "geodesic"`` every flight round an inner corner of the domain aims at the same
route points (the voxel chain hugs the corner), so two agents rounding it in opposite directions meet
head-on, each aiming through the other. The barrier tracker (eq. 52–56) then holds both still: the
attraction to the aim point and the barrier's repulsion cancel on the line between them, a stable
equilibrium, not a saddle that noise breaks. In a courtyard building two agents so stopped at the
court's corner for 110 s left one stranded 7.2 m from O with a full reserve: the guard's reserve was
right about the route, the route was blocked.

:func:`give_way` breaks the tie from the state alone (no memory, so checkpoints and resume are
unchanged). Another airborne agent is *in the way* of a tracking agent when within the barrier's
reach (R_z plus both bodies), ahead of it and within R_z of its line to its aim point (the route's
next point: the route goes on past it). Two tracking agents each in the other's way meet head-on:
the one with the lower right of way aims a side step of R_z off the other's line of flight, on a
segment inside the domain's voxels, else (no side in the domain) a step back, every step while they
so meet, until it is out of the other's way. The right of way: a transfer (ζ2, a critical agent on
its way home) over anything else, then the lower agent id. Nothing else yields: an agent behind one
under way, or before one that hovers (a scan's yaw sweep, local mode), keeps its route.

Why not only once they are *stopped* (the first versions): a yield while the yielder was stopped
fired at every deployment at O (speed 0 from the ground or a yaw sweep); a yield to a held agent
never held: the discrete safety guard reverts the pair's steps on alternate steps, so the held
agent's ``last_speed`` (computed before the guard) reads U_max every other step, and the yielder
stepped aside and back every 0.6 s for 110 s in the courtyard and stranded the other as before.
A run with no head-on meeting within R_z + 2 r is unchanged bitwise.
"""
from __future__ import annotations

import numpy as np


def _blockers(i: int, pos: np.ndarray, aim: np.ndarray, airborne: np.ndarray, reach: np.ndarray,
              r_z: np.ndarray) -> list[int]:
    """The airborne agents in agent i's way to ``aim``, nearest first."""
    u = aim - pos[i]
    L = float(np.linalg.norm(u))
    if L <= 1e-9:
        return []
    u = u / L
    d = pos - pos[i]
    dist = np.linalg.norm(d, axis=1)
    ahead = d @ u
    lateral = np.linalg.norm(d - ahead[:, None] * u[None, :], axis=1)
    # not "nearer than the aim": the aim is the route's next point, the route goes on through the other
    # (the building's stairwell door: the aim 0.5 m ahead, the other 0.8 m, both held still)
    way = airborne & (dist <= reach[i]) & (ahead > 0.0) & (lateral < r_z[i])
    way[i] = False
    js = np.flatnonzero(way)
    return [int(j) for j in js[np.argsort(dist[js], kind="stable")]]


def _segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip((q - a) @ ab / max(float(ab @ ab), 1e-18), 0.0, 1.0))
    return float(np.linalg.norm(q - (a + t * ab)))


def give_way(geodesic, st, track: np.ndarray, aims: np.ndarray, transfer: np.ndarray, body: np.ndarray,
             sensing_range: np.ndarray, r_z_fraction: float) -> np.ndarray:
    """The aim points of the tracking agents ``track`` (rows of ``aims``, ``transfer`` where in ζ2) after
    the right of way; ``aims`` itself when nobody yields (the usual case: no copy, the same numbers)."""
    pos, air = st.position, st.airborne
    n = len(pos)
    if len(track) < 2:
        return aims
    row = np.full(n, -1, dtype=np.int64)
    row[track] = np.arange(len(track))
    # R_z of the barrier for agent i against a neighbour of its own body (eq. 52's zone), per agent
    r_z = 2.0 * body + r_z_fraction * (sensing_range - 2.0 * body)
    reach = r_z + 2.0 * body
    rank = {int(i): (bool(t), -int(i)) for i, t in zip(track, transfer)}  # the right of way: larger goes first
    ways = {int(track[k]): _blockers(int(track[k]), pos, aims[k], air, reach, r_z) for k in range(len(track))}
    out = aims
    for k, i in enumerate(track.tolist()):
        # head-on: j tracks, each is in the other's way, and j goes first (nearest such j)
        js = [j for j in ways[i] if j in ways and i in ways[j] and rank[j] > rank[i]]
        if not js:
            continue
        j = js[0]
        if out is aims:
            out = aims.copy()
        out[k] = _side_step(geodesic, pos, i, j, aims[row[j]], r_z[i])
    return out


def _side_step(geodesic, pos: np.ndarray, i: int, j: int, aim_j: np.ndarray, step: float) -> np.ndarray:
    """Where agent i yields to j: a step of ``step`` sideways (horizontal, across the line i-j), in sight
    inside the domain, the side farther off j's line of flight (to ``aim_j``); back only where neither side is."""
    p = pos[i]
    d = pos[j] - p
    dn = d / max(float(np.linalg.norm(d)), 1e-12)
    side = np.array([-dn[1], dn[0], 0.0])
    if float(np.linalg.norm(side)) < 1e-9:
        side = np.array([1.0, 0.0, 0.0])
    side /= float(np.linalg.norm(side))
    cands = np.stack([p + step * side, p - step * side, p - step * dn])
    ok = geodesic.visible(np.broadcast_to(p, cands.shape), cands, 0.0)
    if not ok.any():
        return p.copy()  # hold: nowhere to go this step
    score = np.array([_segment_distance(c, pos[j], aim_j) for c in cands])  # largest: off j's way
    if ok[:2].any():  # a step back only where neither side is in the domain: j's route follows it back
        ok[2] = False
    score = np.where(ok, score, -np.inf)
    return cands[int(np.argmax(score))].copy()
