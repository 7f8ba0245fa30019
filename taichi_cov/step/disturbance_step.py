"""Orchestration of the disturbances (issue 17) within a step: agent losses, dropout onsets, the repartition record.

The draws and the laws are pure math in :mod:`taichi_cov.protocol.disturbances`; these functions apply them to a
:class:`~taichi_cov.step.simulation.Simulation`'s state (``sim``) and its disturbance log.
"""
from __future__ import annotations

import numpy as np

from ..protocol import disturbances as DIST
from ..protocol.automaton import Mode


def disturb(sim: "Simulation") -> bool:
    """This step's agent losses and dropout onsets (before the protocol); True when an agent was lost."""
    st, d, t, rng = sim.state, sim.scenario.disturbances, sim.time, sim._dist_rng
    lost_any = False
    if d.loss.on:
        due = set(DIST.scheduled_losses(d.loss, t, sim.dt))
        due |= set(np.flatnonzero(DIST.random_losses(d.loss, st.airborne & ~st.lost, sim.dt, rng["loss"])).tolist())
        limit = d.loss_limit(st.n)
        for i in sorted(due):
            if st.lost[i] or len(sim.team.losses) >= limit:
                continue
            lose(sim, int(i), t)
            lost_any = True
    if d.dropout.on:
        until, start = DIST.dropout_step(d.dropout, st.sensor_off_until, st.airborne, t, sim.dt, rng["dropout"])
        st.sensor_off_until[:] = until
        for i in np.flatnonzero(start):
            sim.disturbance_log["dropouts"].append({"agent": int(i), "start": t, "end": float(until[i])})
    return lost_any


def lose(sim: "Simulation", i: int, t: float) -> None:
    """Agent ``i`` is lost at ``t``: the protocol's record and mode change, or (no protocol) grounded here."""
    st = sim.state
    if sim.protocol is not None:
        sim.protocol.lose(st, sim.team, i, t)
        return
    sim.team.losses.append({"agent": i, "time": t, "airborne": bool(st.airborne[i]), "mode": "local",
                            "position": [float(x) for x in st.position[i]], "voltage": None,
                            "agents_left": int(np.count_nonzero(~st.lost)) - 1})
    st.lost[i] = True
    st.airborne[i] = False
    st.mode[i] = int(Mode.GROUND)


def note_repartition(sim: "Simulation") -> None:
    """The partition of this step is the first without the agents lost now: record when, and the shells."""
    st = sim.state
    air = np.flatnonzero(st.airborne)
    sim.disturbance_log["repartitions"].append({
        "time": sim.time, "after_loss_of": [int(d["agent"]) for d in sim.team.losses if d["time"] == sim.time],
        "airborne": air.tolist(), "shells": [[float(a), float(b)] for a, b in st.shell[air]]})
