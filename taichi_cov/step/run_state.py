"""Orchestration: a :class:`~taichi_cov.step.simulation.Simulation`'s whole state as one dict, and back.

:func:`state_dict` is what a checkpoint holds (:mod:`taichi_cov.files.checkpoint` writes it code-free) and what
``run`` keeps as its last consistent state; :func:`set_state` puts it back exactly (field, agents,
protocol, metrics, generators).
"""
from __future__ import annotations

import copy

#: the simulation's attributes a state holds as they are (deep copies)
STATE = ("time", "steps", "E", "covered", "sensed", "min_pair_distance", "collisions", "_in_collision",
         "safety_interventions", "footprint_voxels", "series", "_next_log", "_time_to", "wall_seconds",
         "kernel_seconds", "local_laws", "trackers", "controller_time", "snapshots", "_next_snapshot",
         "disturbance_log")


def state_dict(sim: "Simulation") -> dict:
    """Everything needed to continue this run exactly: field, agents, protocol, metrics, RNG."""
    st = {name: copy.deepcopy(getattr(sim, name)) for name in STATE}
    st["agents"] = sim.state.arrays()
    st["team"] = sim.team.to_dict()
    st["field"] = sim.field.raw_state()  # by block: the stored words (and update times), for an exact resume
    if sim.decay:
        st["persistent"] = copy.deepcopy(sim.persistent)
    st["rng"] = sim.rng.bit_generator.state
    st["disturbance_rng"] = {k: g.bit_generator.state for k, g in sim._dist_rng.items()}
    return st


def set_state(sim: "Simulation", st: dict) -> None:
    """Restore a state produced by :func:`state_dict` on a simulation of the same scenario."""
    for name in STATE:
        setattr(sim, name, copy.deepcopy(st[name]))
    sim.state.load(st["agents"])
    sim.team.load(st["team"])
    sim.field.load_raw_state(st["field"])
    if sim.decay:
        sim.persistent = copy.deepcopy(st["persistent"])
    sim.rng.bit_generator.state = st["rng"]
    for k, g in sim._dist_rng.items():
        g.bit_generator.state = st["disturbance_rng"][k]


def load_host_state(sim: "Simulation", st: dict) -> None:
    """The host-side part of :func:`set_state` (no copies, neither the Taichi field nor the generators): for
    the watchdog thread's partial result while the main thread is stuck in a plug-in."""
    for name in STATE:
        setattr(sim, name, st[name])
    sim.state.load(st["agents"])
    sim.team.load(st["team"])
    if sim.decay:
        sim.persistent = st["persistent"]
