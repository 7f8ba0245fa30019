"""The act half of a step: saturation, eq. 1–2, the domain clamp and the safety guard, collision tracking.

Functions of the simulation's state (the simulation passed in, never held). :func:`move` runs the
compiled motion stage (:mod:`taichi_cov.kernels.motion`) where the simulation has one and otherwise
the NumPy code here, which stays the stage's reference (tests/reference/test_motion_matches_reference.py).
"""
from __future__ import annotations

import numpy as np

from ..protocol import disturbances as DIST
from ..kernels.motion import NEEDS_CLAMP, TOO_CLOSE
from ..model.kinematics import euler_rates, level_flight, saturate, world_velocity, wrap_angle
from ..model.waypoints import actuation_increments
from geometry import portable as pm


def move(sim: "Simulation", cmd: np.ndarray) -> np.ndarray:
    """Saturate the commands, apply eq. 1–2 and the safety guard; return the applied (saturated) commands."""
    if sim.motion is not None:
        return move_compiled(sim, cmd)
    st = sim.state
    cmd = applied = saturate(cmd, sim.u_max, sim.yaw_rate_max)
    st.energy += actuation_increments(cmd, sim._gamma, sim.dt)  # eq. 49 integrand
    dist = sim.scenario.disturbances
    if dist.noise.on:  # issue 17: the vehicle does not follow the command exactly
        cmd = cmd + DIST.actuation_noise(dist.noise, sim._limits, sim._dist_rng["noise"])
    vel = world_velocity(cmd, st.roll, st.pitch, st.yaw)
    if dist.gust.on:
        st.gust[:] = DIST.gust_step(dist.gust, st.gust, sim.u_max, sim.dt, sim._dist_rng["gust"])
        vel += st.gust
    vel[~st.airborne] = 0.0
    new = safe_positions(sim, st.position + vel * sim.dt)
    if level_flight(st.roll, st.pitch):  # eq. 2 with Φ = Θ = 0: Φ̇ = Θ̇ = 0, Ψ̇ = s (the same numbers)
        yaw_rate = cmd[:, 3]
    else:
        rates = euler_rates(cmd[:, 3], st.roll, st.pitch)
        st.roll[:] = st.roll + rates[:, 0] * sim.dt
        st.pitch[:] = st.pitch + rates[:, 1] * sim.dt
        yaw_rate = rates[:, 2]
    st.yaw[:] = wrap_angle(st.yaw + np.where(st.airborne, yaw_rate, 0.0) * sim.dt)
    st.position[:] = new
    return applied  # Γ_i counts the saturated commands, not the actuation noise (README deviation 46)


def move_compiled(sim: "Simulation", cmd: np.ndarray) -> np.ndarray:
    """:meth:`_move` and ``HybridProtocol.after_move`` as one launch of the motion stage; the host finishes
    the rare steps its fast paths refuse (a point to clamp into the domain, a pair too close) in NumPy."""
    begin_move(sim, cmd)
    return end_move(sim, sim.motion.resume(0))


def begin_move(sim: "Simulation", cmd: np.ndarray) -> None:
    """The motion stage's inputs (the disturbances' draws included), for a launch from phase 0."""
    st, m, dist = sim.state, sim.motion, sim.scenario.disturbances
    noise = DIST.actuation_noise(dist.noise, sim._limits, sim._dist_rng["noise"]) if dist.noise.on else None
    if dist.gust.on:
        st.gust[:] = DIST.gust_step(dist.gust, st.gust, sim.u_max, sim.dt, sim._dist_rng["gust"])
    m.fill(st, cmd, noise, st.gust if dist.gust.on else None, sim._in_collision)


def end_move(sim: "Simulation", status: int) -> np.ndarray:
    """After the phase-0 launch with ``status``: the host's fallbacks, then the state; the applied commands."""
    st, m = sim.state, sim.motion
    if status == NEEDS_CLAMP:
        status = m.resume(1, clamped_candidates(sim, sim.domain.clamp(m.candidates, 0.0)))
    if status == TOO_CLOSE:
        m.resume(2, separate(sim, m.candidates.copy(), np.flatnonzero(st.airborne)))
    applied = m.commit(st)
    sim._distances = (st.position.copy(), m.distances)
    return applied


def clamped_candidates(sim: "Simulation", clamped: np.ndarray) -> np.ndarray:
    """The motion stage's positions to resume at phase 1 from its candidates clamped into the domain: the clamped
    ones for airborne agents, the current ones else (the first step of :func:`safe_positions`)."""
    st = sim.state
    return np.where(st.airborne[:, None], clamped, st.position)


def safe_positions(sim: "Simulation", new: np.ndarray) -> np.ndarray:
    """Keep agents in the domain and apart: a discrete-time guard on top of the paper's laws.

    Positions are projected into the domain; a pair that would end closer than r_i + r_j
    keeps its previous (safe) positions for this step. Counted as safety interventions.
    """
    st = sim.state
    pos, body = st.position, sim.body
    new = np.where(st.airborne[:, None], sim.domain.clamp(new, 0.0), pos)
    air = np.flatnonzero(st.airborne)
    if len(air) < 2:
        return new
    d_new = pair_distances(new)
    d = d_new[np.ix_(air, air)]
    np.fill_diagonal(d, np.inf)
    if np.all(d > body[air, None] + body[None, air]):
        sim._distances = (new, d_new)  # the positions of the next step, unless a protocol event moves one
        return new  # the usual case: nobody too close
    return separate(sim, new, air)


def separate(sim: "Simulation", new: np.ndarray, air: np.ndarray) -> np.ndarray:
    """The guard's slow path for the clamped positions ``new`` (changed in place and returned) of which an
    airborne pair (``air``: the airborne agents) is too close."""
    pos, body = sim.state.position, sim.body
    # Only pairs that can come closer than r_i + r_j while each agent stays within its step of its
    # old position can ever fail the test below; the others are skipped, with the same result.
    reach = np.linalg.norm(new - pos, axis=1)
    d0 = sim._pair_distances()[np.ix_(air, air)]
    cand = np.triu(d0 - reach[air, None] - reach[None, air] <= body[air, None] + body[None, air], 1)
    pairs = [(int(air[a]), int(air[b])) for a, b in zip(*np.nonzero(cand))]
    for attempt in range(len(air) + 2):
        bad = False
        for i, j in pairs:
            if pm.norm3(new[i] - new[j]) > body[i] + body[j]:  # no BLAS (issue 34)
                continue
            bad = True
            if attempt == 0:
                # remove each agent's approach component toward the other; sliding past is allowed
                n = pos[i] - pos[j]
                n /= max(pm.norm3(n), 1e-12)
                for k, sgn in ((i, -1.0), (j, 1.0)):
                    step = new[k] - pos[k]
                    approach = pm.dot3(step, sgn * n)
                    if approach > 0:  # sliding may cross ∂D (the floor, say): back into the domain, and the
                        # next attempt reverts the pair if that brings it too close again
                        new[k] = sim.domain.clamp((pos[k] + step - approach * sgn * n)[None], 0.0)[0]
            else:
                new[i], new[j] = pos[i], pos[j]
        if not bad:
            break
        sim.safety_interventions += 1
    return new


def track_distances(sim: "Simulation") -> None:
    """Minimum pair distance and collision onsets (pairs newly closer than r_i + r_j), airborne pairs only."""
    st, m = sim.state, sim.motion
    if m is not None and m.tracking and sim._pair_distances() is m.distances:  # the motion stage's tracking
        pairs, min_d, onsets, sim._in_collision = m.track()
        if pairs:
            sim.min_pair_distance = min(sim.min_pair_distance, min_d)
            sim.collisions += onsets
        return
    pairs = sim._upper & st.airborne[:, None] & st.airborne[None, :]
    if not pairs.any():
        sim._in_collision[:] = False
        return
    d = sim._pair_distances()
    sim.min_pair_distance = min(sim.min_pair_distance, float(d[pairs].min()))
    now = pairs & (d < sim._safe_pair)
    sim.collisions += int(np.count_nonzero(now & ~sim._in_collision))
    sim._in_collision = now


def pair_distances(p: np.ndarray) -> np.ndarray:
    """(…, N, N) Euclidean distances of (…, N, 3) points (each leading index its own team), bitwise as
    ``np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1)``, without the (…, N, N, 3) temporary."""
    dx = p[..., :, None, 0] - p[..., None, :, 0]
    dy = p[..., :, None, 1] - p[..., None, :, 1]
    dz = p[..., :, None, 2] - p[..., None, :, 2]
    return np.sqrt(dx * dx + dy * dy + dz * dz)
