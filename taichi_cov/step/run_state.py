"""Orchestration: a :class:`~taichi_cov.step.simulation.Simulation`'s whole state as one dict, and back.

:func:`state_dict` is what a checkpoint holds (:mod:`taichi_cov.files.checkpoint` writes it code-free) and what
``run`` keeps as its last consistent state; :func:`set_state` puts it back exactly (field, agents,
protocol, metrics, generators).

What only grows (:func:`growing`: the time series' columns, the snapshots, the event records) is not in the
state: it holds each list's length (``grown``), and the records themselves go to the checkpoint's append-only
log (:mod:`taichi_cov.files.run_logs`, deviation 100). The lists are append-only, their records never changed
once appended, so a state's lengths name a prefix of the live lists: :func:`set_state` cuts them back to it.
A deployment record is changed when its agent lands; the state holds those from the first still open on
(``open_deployments``: at most the sorties flying now and those that took off after) and the log the closed
ones before them.
"""
from __future__ import annotations

import copy
from dataclasses import fields

#: the simulation's attributes a state holds as they are (deep copies)
STATE = ("time", "steps", "E", "covered", "sensed", "min_pair_distance", "collisions", "_in_collision",
         "safety_interventions", "footprint_voxels", "_next_log", "_time_to", "wall_seconds",
         "kernel_seconds", "local_laws", "trackers", "controller_time", "_next_snapshot")
#: the time series' columns that grow (one entry per log sample); ``series.extra.<key>`` too
SERIES_COLUMNS = ("t", "E", "covered_fraction", "error_reduction", "pos", "yaw", "mode", "voltage", "sensed_fraction")
#: the team's event records (TeamState lists); ``deployments`` up to the first open one
TEAM_EVENTS = ("landings", "strandings", "losses", "deployments")
#: the disturbances' event records (``Simulation.disturbance_log``)
DISTURBANCE_EVENTS = ("dropouts", "losses", "repartitions")


def growing(sim: "Simulation") -> dict[str, list]:
    """The live lists that only grow, by name (``series.t``, ``series.extra.q_mean``, ``snapshots``,
    ``team.landings``, ``disturbance_log.dropouts``, ...)."""
    ser = sim.series
    out = {f"series.{k}": getattr(ser, k) for k in SERIES_COLUMNS}
    out.update({f"series.extra.{k}": v for k, v in ser.extra.items()})
    out["snapshots"] = sim.snapshots
    out.update({f"team.{k}": getattr(sim.team, k) for k in TEAM_EVENTS})
    out.update({f"disturbance_log.{k}": sim.disturbance_log[k] for k in DISTURBANCE_EVENTS})
    return out


def _closed_deployments(deps: list) -> int:
    """How many deployment records come before the first still open one (no landing yet)."""
    for k, d in enumerate(deps):
        if d.get("landing") is None:
            return k
    return len(deps)


def state_dict(sim: "Simulation") -> dict:
    """Everything needed to continue this run exactly: field, agents, protocol, metrics, RNG; of the lists that
    only grow, their lengths (``grown``)."""
    st = {name: copy.deepcopy(getattr(sim, name)) for name in STATE}
    lists = growing(sim)
    grown = {k: len(v) for k, v in lists.items()}
    closed = _closed_deployments(sim.team.deployments)
    grown["team.deployments"] = closed
    st["grown"] = grown
    st["open_deployments"] = copy.deepcopy(sim.team.deployments[closed:])
    st["agents"] = sim.state.arrays()
    st["team"] = {f.name: copy.deepcopy(getattr(sim.team, f.name)) for f in fields(sim.team)
                  if f.name not in TEAM_EVENTS}
    st["field"] = sim.field.raw_state()  # by block: the stored words (and update times), for an exact resume
    if sim.decay:
        st["persistent"] = copy.deepcopy(sim.persistent)
    st["rng"] = sim.rng.bit_generator.state
    st["disturbance_rng"] = {k: g.bit_generator.state for k, g in sim._dist_rng.items()}
    return st


def load_lists(sim: "Simulation", lists: dict[str, list]) -> None:
    """Make the growing lists those of ``lists`` (a checkpoint's log, :func:`taichi_cov.files.run_logs.read_log`),
    as the run had them; :func:`set_state` then cuts them to its state's lengths."""
    from ..files.results import TimeSeries

    ser = TimeSeries(sim.series.n_agents)
    for k in SERIES_COLUMNS:
        getattr(ser, k).extend(lists.get(f"series.{k}", []))
    pre = "series.extra."
    ser.extra = {k[len(pre):]: list(v) for k, v in lists.items() if k.startswith(pre)}
    sim.series = ser
    sim.snapshots = list(lists.get("snapshots", []))
    for k in TEAM_EVENTS:
        setattr(sim.team, k, list(lists.get(f"team.{k}", [])))
    sim.disturbance_log = {k: list(lists.get(f"disturbance_log.{k}", [])) for k in DISTURBANCE_EVENTS}


def _cut(sim: "Simulation", st: dict) -> None:
    """Cut the growing lists back to the state's lengths; the open deployments from the state."""
    grown = st["grown"]
    lists = growing(sim)
    for k, n in grown.items():
        have = lists.get(k)
        if have is None and k.startswith("series.extra."):
            have = sim.series.extra[k[len("series.extra."):]] = []
        if have is None or len(have) < n:
            raise ValueError(f"the state's {k} has {n} records, this simulation {0 if have is None else len(have)}")
        del have[n:]
    for k in [k for k in sim.series.extra if f"series.extra.{k}" not in grown]:
        del sim.series.extra[k]
    sim.team.deployments.extend(copy.deepcopy(st["open_deployments"]))


def set_state(sim: "Simulation", st: dict) -> None:
    """Restore a state produced by :func:`state_dict` on a simulation of the same scenario: the growing lists
    are this simulation's (or a log's, :func:`load_lists`) cut to the state's lengths."""
    _cut(sim, st)
    for name in STATE:
        setattr(sim, name, copy.deepcopy(st[name]))
    sim.state.load(st["agents"])
    for k, v in st["team"].items():
        setattr(sim.team, k, copy.deepcopy(v))
    sim.field.load_raw_state(st["field"])
    if sim.decay:
        sim.persistent = copy.deepcopy(st["persistent"])
    sim.rng.bit_generator.state = st["rng"]
    for k, g in sim._dist_rng.items():
        g.bit_generator.state = st["disturbance_rng"][k]


def load_host_state(sim: "Simulation", st: dict) -> None:
    """The host-side part of :func:`set_state` (no copies, neither the Taichi field nor the generators): for
    the watchdog thread's partial result while the main thread is stuck in a plug-in."""
    _cut(sim, st)
    for name in STATE:
        setattr(sim, name, st[name])
    sim.state.load(st["agents"])
    for k, v in st["team"].items():
        setattr(sim.team, k, v)
    if sim.decay:
        sim.persistent = st["persistent"]
