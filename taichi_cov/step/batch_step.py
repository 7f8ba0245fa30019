"""Simulations of one scenario layout stepped together: one footprint launch for all of them (issue 21).

B simulations, each on its environment's slab of one field (:mod:`taichi_cov.kernels.env_slabs`), step
in lockstep: every simulation's step up to the kernel, one launch for the B teams, then every
simulation's step after it. Each simulation's step is the one it takes alone, in the same order, on the
same numbers, so each run is bitwise its run alone (``tests/system/test_rl_vector.py``). The learning
environments (:mod:`taichi_cov.rl.vector`) use it; so can any study that runs many short runs of one layout.
"""
from __future__ import annotations

import contextlib
import time as _time
from typing import Sequence

import numpy as np

from .. import kernels as K
from .act_step import clamped_candidates
from .arch import init_taichi
from ..domain import build_domain, build_grid
from ..kernels.env_slabs import EnvSlab
from ..kernels.motion import NEEDS_CLAMP, MotionBatch
from ..kernels.pool import layout_key
from .plugin_calls import TeamRows, commands_for_teams
from ..scenario import Scenario
from .simulation import Simulation, field_arguments


def batch_field(scenario: Scenario, n_envs: int, arch: str = "cpu") -> "list[EnvSlab]":
    """A field of ``n_envs`` environments for ``scenario``'s layout, as its slabs (one per environment). Refused
    for a scenario with information decay or a geodesic ρ (one clock per field; a grid of its own per run)."""
    if scenario.decay_rate or scenario.decay_map:
        raise ValueError("num_envs: one field for several environments needs a scenario without information decay")
    if scenario.domain.distance == "geodesic":
        raise ValueError("num_envs: one field for several environments needs a Euclidean domain.distance")
    arch = init_taichi(arch)
    domain = build_domain(scenario)
    grid = build_grid(scenario, domain)
    args = field_arguments(scenario, grid, domain, arch)
    # from the pool, and back to it (release_batch): destroying a Taichi field tree makes Taichi 1.7 recompile
    # every kernel of the process (0.5–1 s each for the large ones) on its next use
    field = K.acquire_field(grid, n_envs=int(n_envs), **args)
    field.layout_key = layout_key(grid, **args)
    return [EnvSlab(field, e) for e in range(int(n_envs))]


def release_batch(slabs: "list[EnvSlab]") -> None:
    """Give the field of :func:`batch_field`'s slabs back to the process's pool (its simulations closed first)."""
    if slabs:
        K.release_field(slabs[0].field)


def share_plan_cache(sims: Sequence[Simulation]) -> None:
    """One :class:`~taichi_cov.protocol.planning.PlanCache` for the simulations of one layout (equal domain and
    grid spacing; deviation 124): what one team's plan computes without Q, another team's plan with the same inputs
    reads. Each cached value is a function of the layout and its key alone, so every run stays bitwise as alone."""
    groups: list = []
    for sim in sims:
        proto = sim.protocol
        if proto is None or getattr(proto, "plan_cache", None) is None or proto.geodesic is not None:
            continue
        key = (sim.scenario.domain, sim.scenario.spacing)
        for k, members in groups:
            if k == key:
                members.append(proto)
                break
        else:
            groups.append((key, [proto]))
    for _, members in groups:
        for proto in members[1:]:
            proto.plan_cache = members[0].plan_cache


def step_together(sims: Sequence[Simulation], local_commands: Sequence["np.ndarray | None"]) -> None:
    """One step of each simulation in ``sims`` (all on slabs of one field, any subset of its environments), with
    ``local_commands[i]`` as :meth:`Simulation.step`'s ``local_commands`` of simulation i."""
    if not sims:
        return
    field = sims[0].field.field
    n = field.n_agents
    if len({sim.q_dt for sim in sims}) != 1:
        raise ValueError("step_together: the simulations must have one time step (q_dt)")
    rows = np.zeros(field.n_rows, dtype=K.AGENT_DTYPE)
    active = np.zeros(field.n_rows, dtype=bool)
    nbrs = np.zeros((field.n_rows, n), dtype=bool)
    pending = []
    t0 = _time.perf_counter()
    lost = []
    for sim in sims:
        if sim.field.field is not field:
            raise ValueError("step_together: the simulations must sense on slabs of one field")
        with _limited(sim):
            lost.append(sim._step_events())
    _voltages(sims)
    for sim, was_lost in zip(sims, lost):
        slab = sim.field
        with _limited(sim):
            sim._step_partition(was_lost)
            kin, act, nb, epi, guards = sim._sense_inputs()
        rows[slab.rows] = kin
        active[slab.rows] = act
        nbrs[slab.rows] = nb
        pending.append((epi, guards))
    t_k = _time.perf_counter()
    out = field.footprint_batch(rows, active, nbrs, sims[0].q_dt)
    stage = field.stage_outputs_all() if any(epi is not None for epi, _ in pending) else None
    share = (_time.perf_counter() - t_k) / len(sims)
    motion = getattr(field, "motion_batch", None)
    if motion is None:
        motion = field.motion_batch = MotionBatch(field.n_envs)
    commands = []
    for sim, cmd, (epi, guards) in zip(sims, local_commands, pending):
        slab = sim.field
        sim.kernel_seconds += share
        so = None if epi is None else stage[slab.rows]
        with _limited(sim):
            res = sim._sense_outputs(out[slab.rows], so, guards)
            commands.append(sim._commands(res, cmd, defer_trackers=True, defer_local=True))
    _plugins_together(sims, commands)
    launch = []
    for sim, cmd in zip(sims, commands):
        with _limited(sim):
            if sim._move_begin(cmd):
                motion.attach(sim.motion, sim.field.env)
                launch.append(sim.field.env)
    status = {}
    if launch:  # the motion stages of every team that has one: one launch
        motion.launch(launch)
        status = {sim.field.env: sim.motion.status() for sim in sims if sim.motion is not None}
        clamp = [sim for sim in sims if status.get(sim.field.env) == NEEDS_CLAMP]
        if clamp:  # points outside the domain: clamped on the host together (clamp is per point), resumed together
            _clamp_together(clamp)
            motion.launch([sim.field.env for sim in clamp])
            status.update({sim.field.env: sim.motion.status() for sim in clamp})
    for sim in sims:
        with _limited(sim):
            sim._act_end(status.get(sim.field.env))
        sim.field.now = sim.time
    wall = (_time.perf_counter() - t0) / len(sims)
    for sim in sims:
        sim.wall_seconds += wall


_UNLIMITED = contextlib.nullcontext()


def _limited(sim: Simulation):
    """``sim.plugins.time_limit()``, or a no-op context where the scenario sets no call time limit."""
    return _UNLIMITED if sim.plugins.call_time_limit is None else sim.plugins.time_limit()


def _plugins_together(sims: Sequence[Simulation], commands: "list[np.ndarray]") -> None:
    """The rows each simulation's step left to the batch (``Simulation.deferred_local``, then
    ``deferred_trackers``, the order of a step alone): each role's plug-ins called for all teams at once
    (:func:`~taichi_cov.step.plugin_calls.commands_for_teams`; deviation 123), written into ``commands``."""
    for role, attr, names, plugins in (("local", "deferred_local", "_law_names", "local_laws"),
                                       ("tracker", "deferred_trackers", "_tracker_names", "trackers")):
        rows, owners = [], []
        for sim, cmd in zip(sims, commands):
            deferred = getattr(sim, attr)
            if deferred is not None:
                idx, views = deferred
                rows.append(TeamRows(sim.plugins, idx, views, getattr(sim, names), getattr(sim, plugins), sim.time,
                                     sim.steps + 1))
                owners.append(cmd)
        if rows:
            for cmd, tr, c in zip(owners, rows, commands_for_teams(role, rows)):
                cmd[tr.idx] = c


def _clamp_together(sims: Sequence[Simulation]) -> None:
    """Each simulation's motion candidates clamped into its domain (``domain.clamp`` is per point: one call for the
    simulations whose domains are equal), prepared for a launch from phase 1."""
    groups: list = []
    for sim in sims:
        for g in groups:
            if g[0].domain == sim.domain:
                g.append(sim)
                break
        else:
            groups.append([sim])
    for g in groups:
        clamped = g[0].domain.clamp(np.concatenate([s.motion.candidates for s in g]), 0.0)
        for k, sim in enumerate(g):
            n = sim.state.n
            sim.motion.prepare(1, clamped_candidates(sim, clamped[k * n:(k + 1) * n]))


def _voltages(sims: Sequence[Simulation]) -> None:
    """Every airborne battery's voltage at its simulation's time, as ``HybridProtocol.before_kernel`` sets it: one
    evaluation of the (element-wise) discharge curve for all simulations that share it."""
    hybrid = [s for s in sims if s.protocol is not None]
    if not hybrid:
        return
    curve = hybrid[0].protocol.curve
    if not all(s.protocol.curve == curve for s in hybrid):  # a curve of its own: each evaluates its own
        groups = [[s] for s in hybrid]
    else:
        groups = [hybrid]
    for group in groups:
        air = [s.state.airborne.nonzero()[0] for s in group]
        tau = np.concatenate([s.time - s.state.t_deploy[a] for s, a in zip(group, air)])
        if not len(tau):
            continue
        life = np.concatenate([s.state.lifespan[a] for s, a in zip(group, air)])
        v = group[0].protocol.curve.voltage(tau, life)
        k = 0
        for s, a in zip(group, air):
            s.state.voltage[a] = v[k:k + len(a)]
            k += len(a)
