"""The step of a list of teams: the one path every step takes (issue 32, README deviation 120).

A *team* is one :class:`~taichi_cov.step.simulation.Simulation`'s state, sensing on a field of its own or on
its environment's slab of a field of several (:mod:`taichi_cov.kernels.env_slabs`, :func:`batch_field`).
:func:`step_teams` steps them stage by stage: the flight events of every team, the batteries' voltages (one
evaluation for all teams), the partition and the kernel's inputs, the footprint kernel (one launch per shared
field), its outputs, the commands (the protocol's plan per team, then every plug-in call of every team in one
place, :func:`_plugin_commands`), the motion stage (one launch for the teams that share a
:class:`~taichi_cov.kernels.motion.MotionBatch`) and the end (clock, checks, log). ``Simulation.step`` is the
step of a batch of one; the learning environments, the Monte Carlo batches and ``compare`` call it with B.
Each team's numbers are those of its run alone, bitwise (``tests/system/test_rl_vector.py``,
``tests/system/test_sweep_batch.py``): no stage mixes teams' numbers, only their calls.

The stages are this module's private functions of a team; nothing outside this module calls them
(``tests/unit/test_one_step_path.py``).
"""
from __future__ import annotations

import contextlib
import time as _time
from typing import Sequence

import numpy as np

from .. import kernels as K
from . import act_step
from .act_step import clamped_candidates
from .arch import init_taichi
from .plugin_calls import TeamRows, commands_for_teams, read_only as _ro
from ..control import LocalViews, TrackerViews
from ..domain import build_domain, build_grid
from ..kernels.env_slabs import EnvSlab
from ..kernels.motion import NEEDS_CLAMP, MotionBatch
from ..kernels.pool import layout_key
from ..protocol.hybrid import command_plans, prefetch_cube_sums, settle_arrival_yaws, watchdogs
from ..scenario import Scenario
from geometry.shells import shell_scale

#: (the teams are ``taichi_cov.step.simulation.Simulation``s; that module imports this one, never the reverse)


# ====================================================================== fields of several teams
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


def field_arguments(sc: Scenario, grid, domain, arch: str, chunk: int | None = None) -> dict:
    """What the coverage field of a scenario's simulation is made with (besides its grid): the pool's layout key."""
    from ..scenario import decay_rates

    R = np.array([a.sensing_range for a in sc.agents])
    return dict(c_star=sc.c_star, n_agents=sc.n_agents, max_range=float(R.max()), dtype=sc.dtype,
                shell_scale=shell_scale(domain), chunk=chunk or (256 if arch == "cpu" else 32),
                c1_normalised=sc.c1_units == "normalised", decay_rate=sc.decay_rate, decay_map=decay_rates(sc, grid))


def release_batch(slabs: "list[EnvSlab]") -> None:
    """Give the field of :func:`batch_field`'s slabs back to the process's pool (its simulations closed first)."""
    if slabs:
        K.release_field(slabs[0].field)


# ====================================================================== the step
def step_teams(teams: "Sequence[Simulation]", local_commands: "Sequence[np.ndarray | None] | None" = None) -> None:
    """One step of every team in ``teams`` (each on a field of its own, or on slabs of shared fields: any subset
    of a field's environments), with ``local_commands[k]`` (checked (N, 4) float64 or None) replacing the local
    law's commands of team k's agents in local coverage (``Simulation.step``'s ``local_commands``).

    The stages before and after the commands run over the teams' rows of their :class:`BatchState` (deviations
    134, 135): the state checks, event detection, voltages, partition, the kernel's inputs and its outputs' sums
    are array operations over (B, N); per-team Python runs only for the teams with an event this step (a take-off,
    a landing, a lone flier), with disturbances, or where no batch form applies (a geodesic ρ)."""
    if not teams:
        return
    if local_commands is None:
        local_commands = [None] * len(teams)
    t0 = _time.perf_counter()
    groups = _by_batch(teams)
    lost = _events(teams, groups)
    _voltages(teams, groups)
    _partition(teams, groups, lost)
    outs = _kernels(teams)
    commands = _commands(teams, outs, local_commands)
    _motion(teams, commands, groups)
    wall = (_time.perf_counter() - t0) / len(teams)
    for team in teams:
        team.wall_seconds += wall


_UNLIMITED = contextlib.nullcontext()

#: teams of one batch from which the flight-event detection, the voltages and the partition run in their batch form; fewer
#: run each team's own (the same numbers): the batch form's fixed cost (NumPy calls, ``pm.cbrt``'s vector path)
#: is ~0.3 ms, the per-team form's ~45 µs a team (shell bounds, N = 10: equal at B ≈ 10; deviation 135)
BATCH_MIN = 8


def _limited(team: "Simulation"):
    """``team.plugins.time_limit()``, or a no-op context where the scenario sets no call time limit."""
    return _UNLIMITED if team.plugins.call_time_limit is None else team.plugins.time_limit()


def _by_batch(teams: "Sequence[Simulation]") -> list:
    """The teams by the :class:`BatchState` their state is a row of: (batch, their indices in ``teams``, their
    rows: a slice for all of the batch's rows in order, else an index array)."""
    b0 = teams[0].batch
    if all(team.batch is b0 for team in teams):
        found = [(b0, list(range(len(teams))))]
    else:
        by: dict = {}
        for k, team in enumerate(teams):
            by.setdefault(id(team.batch), (team.batch, []))[1].append(k)
        found = list(by.values())
    out = []
    for batch, ks in found:
        rows = np.fromiter((teams[k].batch_row for k in ks), dtype=np.intp, count=len(ks))
        full = len(ks) == batch.n_teams and bool((rows == np.arange(len(ks))).all())
        out.append((batch, ks, slice(None) if full else rows))
    return out


def _rows(sel, n: int) -> np.ndarray:
    """A group's rows as an index array."""
    return np.arange(n) if isinstance(sel, slice) else sel


# ---------------------------------------------------------------------- before the kernel
def _events(teams: "Sequence[Simulation]", groups: list) -> list:
    """State checks (over the batch; a corrupted state is reported per team, before any plug-in sees it),
    disturbances (losses, dropouts) of the teams that have them, and the protocol's flight events (landings at
    cutoff, take-offs) of the teams that have one due this step (detected over the batch); per team, whether an
    agent was lost."""
    lost = [False] * len(teams)
    for batch, ks, sel in groups:
        if not (np.isfinite(batch.position[sel]).all() and np.isfinite(batch.yaw[sel]).all()):
            for k in ks:
                teams[k]._check_state(teams[k].steps + 1)
        hybrid = []
        for k in ks:
            team = teams[k]
            if team._dist_rng:  # issue 17: agent losses, sensor dropouts
                lost[k] = team._disturb()
                if team.protocol is not None:
                    team.protocol.sync_schedule(team.team)  # a loss (or a restored state's losses) re-times it
            if team.protocol is not None:
                hybrid.append(k)
        if hybrid and len(hybrid) < BATCH_MIN:  # a few teams: each tests its own (the same tests)
            for k in hybrid:
                teams[k].protocol.flight_events(teams[k].state, teams[k].team, teams[k].time)
        elif hybrid:
            for j in _flight_events_due(teams, hybrid, batch):
                team = teams[hybrid[j]]
                team.protocol.flight_events(team.state, team.team, team.time)
    return lost


def _flight_events_due(teams: "Sequence[Simulation]", ks: list, batch) -> np.ndarray:
    """Which of the hybrid teams ``ks`` (rows of ``batch``) have a landing at cutoff or a take-off due now, as
    ``HybridProtocol.flight_events`` tests them, over their (B, N) rows at once (their positions in ``ks``)."""
    rows = np.fromiter((teams[k].batch_row for k in ks), dtype=np.intp, count=len(ks))
    takeoffs, last = _takeoff_stack(batch, [teams[k].protocol.takeoffs for k in ks], rows)
    t = np.fromiter((teams[k].time for k in ks), dtype=np.float64, count=len(ks))[:, None]
    air = batch.airborne[rows]
    land = air & (t + 1e-9 >= batch.t_deploy[rows] + batch.lifespan[rows])
    nxt = np.take_along_axis(takeoffs, np.minimum(batch.next_sortie[rows], last[:, None])[..., None], axis=2)[..., 0]
    take = ~air & ~batch.stranded[rows] & ~batch.lost[rows] & (t + 1e-9 >= nxt)
    return np.flatnonzero((land | take).any(axis=1))


def _takeoff_stack(batch, schedules: list, rows: np.ndarray) -> tuple:
    """The teams' take-off schedules (``HybridProtocol.takeoffs``, (N, S_b) each) as one (len(rows), N, S) array
    padded with +inf, and each team's last column S_b − 1; kept in ``batch.derived`` and refreshed for a row
    whose schedule object changed (a re-timing, a new episode's protocol)."""
    stack, last, src = batch.derived.get("takeoffs", (None, None, None))
    width = max(s.shape[1] for s in schedules)
    if stack is None or stack.shape[2] < width:
        stack = np.full((batch.n_teams, batch.n_agents, width), np.inf)
        last = np.zeros(batch.n_teams, dtype=np.intp)
        src = [None] * batch.n_teams
        batch.derived["takeoffs"] = (stack, last, src)
    for b, s in zip(rows.tolist(), schedules):
        if src[b] is not s:
            stack[b] = np.inf
            stack[b, :, :s.shape[1]] = s
            last[b] = s.shape[1] - 1
            src[b] = s
    return stack[rows], last[rows]


def _voltages(teams: "Sequence[Simulation]", groups: list) -> None:
    """Every airborne battery's voltage at its team's time, as ``HybridProtocol.voltages`` sets it: one
    evaluation of the (element-wise) discharge curve over the (B, N) rows of the teams that share it."""
    for batch, ks, _ in groups:
        hybrid = [k for k in ks if teams[k].protocol is not None]
        if len(hybrid) < BATCH_MIN:  # a few teams: each its own (HybridProtocol.voltages, the same numbers)
            for k in hybrid:
                teams[k].protocol.voltages(teams[k].state, teams[k].time)
            continue
        curve = teams[hybrid[0]].protocol.curve
        same = all(teams[k].protocol.curve is curve or teams[k].protocol.curve == curve for k in hybrid)
        for members in ([hybrid] if same else [[k] for k in hybrid]):
            rows = np.fromiter((teams[k].batch_row for k in members), dtype=np.intp, count=len(members))
            t = np.fromiter((teams[k].time for k in members), dtype=np.float64, count=len(members))
            bi, ai = np.nonzero(batch.airborne[rows])
            if not len(bi):
                continue
            br = rows[bi]
            batch.voltage[br, ai] = teams[members[0]].protocol.curve.voltage(t[bi] - batch.t_deploy[br, ai],
                                                                             batch.lifespan[br, ai])


def _partition(teams: "Sequence[Simulation]", groups: list, lost: list) -> None:
    """The partition (shell bounds) after the voltages, for the teams of one battery and automaton in one call
    (``protocol.hybrid.partition_teams``, deviation 135; a geodesic ρ alone); a loss is noted as a repartition."""
    from ..protocol.hybrid import lone_fliers, partition_teams

    for batch, ks, _ in groups:
        keyed: dict = {}
        for k in ks:
            proto = teams[k].protocol
            if proto is None:
                continue
            key = proto.partition_key() if len(ks) >= BATCH_MIN else None
            if key is None:
                proto.partition(teams[k].state, teams[k].team, teams[k].time)
            else:
                keyed.setdefault(key, []).append(k)
        for members in keyed.values():
            rows = np.fromiter((teams[k].batch_row for k in members), dtype=np.intp, count=len(members))
            protos = [teams[k].protocol for k in members]
            tms = [teams[k].team for k in members]
            shells, lone = partition_teams(protos, tms, batch.voltage[rows], batch.airborne[rows])
            batch.shell[rows] = shells
            if lone:
                lone_fliers(protos, [teams[k].state for k in members], tms, [teams[k].time for k in members], lone)
    for k, was_lost in enumerate(lost):
        if was_lost and teams[k].protocol is not None:
            teams[k]._note_repartition()


def _kernel_inputs(team: "Simulation", batched: bool = False) -> tuple:
    """The kernel's inputs of this step: (agent records, active, neighbours, epilogue I/O or None, guards).
    ``batched``: the team's rows of a shared field are written over the batch (:func:`_batch_inputs`): only its
    neighbours, epilogue I/O, guard flag and compiled law are taken here (records and active None)."""
    st, kin = team.state, team._kernel_in
    field = team.field  # an RL vector env swaps in a shared field after construction
    if field is not team._epilogue_of[0]:  # (attribute reads of a Taichi data-oriented object cost ~1 µs)
        team._epilogue_of = (field, (field.stage_inputs, field.stage_outputs) if field.epilogue else None)
    epi = team._epilogue_of[1] if team._use_epilogue else None
    stage = None if epi is None else epi[0]
    if batched:
        law = team._compiled_laws() if stage is not None else None
        guards = stage is not None and team.protocol is not None
        return None, None, team._neighbours(), epi, guards, law
    kin["position"] = st.position
    kin["yaw"] = st.yaw
    kin["pitch"] = st.pitch
    if team.geodesic is None:
        kin["shell_inner"] = st.shell[:, 0]
        kin["shell_outer"] = st.shell[:, 1]
    else:  # README deviation 80: the kernel's Euclidean test keeps {|p| <= outer}, a superset of {g <= outer}
        kin["shell_inner"] = -1.0
        kin["shell_outer"] = st.shell[:, 1]
    guards = False
    if stage is not None:  # the epilogue's inputs: attitude, the guards' (hybrid), the linear local law
        stage["roll"] = st.roll
        if team.protocol is not None:
            guards = team.protocol.stage_guard_inputs(st, team.team, stage)
        law = team._compiled_laws()
        if law is not None:
            stage["gains"] = law[0]
            stage["a_columns"] = law[1]
    active = st.airborne.copy()
    if team.scenario.disturbances.dropout.on:
        active &= ~(team.time < st.sensor_off_until)  # S_i off during a dropout
    return kin, active, team._neighbours(), epi, guards


# ---------------------------------------------------------------------- the kernel
def _kernels(teams: "Sequence[Simulation]") -> list:
    """The footprint kernel for every team: one launch per field (a team's own, or the shared field of its
    slab), then each team's outputs taken (:func:`_kernel_outputs`); the teams' (N,) records."""
    outs: list = [None] * len(teams)
    shared: dict = {}
    for k, team in enumerate(teams):
        if isinstance(team.field, EnvSlab):
            shared.setdefault(id(team.field.field), []).append(k)
            continue
        with _limited(team):
            kin, active, nb, epi, guards = _kernel_inputs(team)
        t_k = _time.perf_counter()
        out = team.field.footprint_step(kin, active, nb, team.q_dt, t=team.time)
        team.kernel_seconds += _time.perf_counter() - t_k
        outs[k] = _kernel_outputs(team, out, None if epi is None else epi[1](), guards)
    for members in shared.values():
        field = teams[members[0]].field.field
        q_dt = teams[members[0]].q_dt
        if any(teams[k].q_dt != q_dt for k in members):
            raise ValueError("step_teams: the teams on one field must have one time step (q_dt)")
        if _batchable(teams, members, field):
            _shared_batch(teams, members, field, q_dt, outs)
        else:
            _shared_teams(teams, members, field, q_dt, outs)
    return outs


def _shared_teams(teams: "Sequence[Simulation]", members: list, field, q_dt: float, outs: list) -> None:
    """One launch of a shared field for teams whose states are no rows of one batch in the field's order: each
    team's inputs copied into its rows, each team's outputs taken."""
    rows = np.zeros(field.n_rows, dtype=K.AGENT_DTYPE)
    active = np.zeros(field.n_rows, dtype=bool)
    nbrs = np.zeros((field.n_rows, field.n_agents), dtype=bool)
    inputs = {}
    for k in members:
        slab = teams[k].field
        with _limited(teams[k]):
            inputs[k] = _kernel_inputs(teams[k])
        rows[slab.rows], active[slab.rows], nbrs[slab.rows] = inputs[k][:3]
    t_k = _time.perf_counter()
    out = field.footprint_batch(rows, active, nbrs, q_dt)
    stage = field.stage_outputs_all() if any(inputs[k][3] is not None for k in members) else None
    share = (_time.perf_counter() - t_k) / len(members)
    for k in members:
        team, slab = teams[k], teams[k].field
        team.kernel_seconds += share
        so = None if inputs[k][3] is None else stage[slab.rows]
        with _limited(team):
            outs[k] = _kernel_outputs(team, out[slab.rows], so, inputs[k][4])


def _batchable(teams: "Sequence[Simulation]", members: list, field) -> bool:
    """Whether the teams on ``field`` are rows of one batch laid out as the field's environments (row b on env b)
    with one protocol kind and a Euclidean ρ: then :func:`_shared_batch` writes their inputs in one assignment."""
    b0 = teams[members[0]].batch
    if b0 is None or b0.n_agents != field.n_agents or b0.n_teams != field.n_envs:
        return False
    hybrid = teams[members[0]].protocol is not None
    return all(teams[k].batch is b0 and teams[k].batch_row == teams[k].field.env and teams[k].geodesic is None
               and (teams[k].protocol is not None) == hybrid and not teams[k].decay for k in members)


def _shared_batch(teams: "Sequence[Simulation]", members: list, field, q_dt: float, outs: list) -> None:
    """One launch of a shared field whose teams are rows of one batch (deviation 135): the agent records, active
    flags and epilogue inputs of all of them written from the (B, N, …) arrays in one assignment each, the
    outputs' sums (E, covered, sensed, footprint) per team by one reshape-sum."""
    batch = teams[members[0]].batch
    n_envs, n = field.n_envs, field.n_agents
    ms = [teams[k] for k in members]
    envs = np.fromiter((t.batch_row for t in ms), dtype=np.intp, count=len(ms))
    full = len(ms) == n_envs and bool((envs == np.arange(n_envs)).all())
    sel = slice(None) if full else envs
    consts, src = _agent_constants(field, ms)
    rows = consts.copy() if full else np.zeros(field.n_rows, dtype=K.AGENT_DTYPE)
    R = rows.reshape(n_envs, n)
    if not full:
        R[sel] = consts.reshape(n_envs, n)[sel]
    R["position"][sel] = batch.position[sel]
    R["yaw"][sel] = batch.yaw[sel]
    R["pitch"][sel] = batch.pitch[sel]
    R["shell_inner"][sel] = batch.shell[sel][..., 0]
    R["shell_outer"][sel] = batch.shell[sel][..., 1]
    active = np.zeros((n_envs, n), dtype=bool)
    on = batch.airborne[sel]
    drop = np.fromiter((t.scenario.disturbances.dropout.on for t in ms), dtype=bool, count=len(ms))
    if drop.any():  # S_i off during a dropout
        t_now = np.fromiter((t.time for t in ms), dtype=np.float64, count=len(ms))[:, None]
        on = on & ~(drop[:, None] & (t_now < batch.sensor_off_until[sel]))
    active[sel] = on
    inputs = []
    for team in ms:
        with _limited(team):
            inputs.append(_kernel_inputs(team, batched=True))
    nbrs = np.zeros((n_envs, n, n), dtype=bool)
    nbrs[sel] = np.stack([i[2] for i in inputs])
    epi = [i[3] is not None for i in inputs]
    if any(epi):
        _stage_inputs(field, ms, inputs, batch, sel, envs)
    t_k = _time.perf_counter()
    out = field.footprint_batch(rows, active.reshape(-1), nbrs.reshape(field.n_rows, n), q_dt)
    stage = field.stage_outputs_all() if any(epi) else None
    share = (_time.perf_counter() - t_k) / len(ms)
    O = out.reshape(n_envs, n)[sel]
    sums = {f: O[f].sum(axis=1).tolist() for f in ("n_footprint", "delta_E", "delta_covered", "delta_sensed")}
    S = None if stage is None else stage.reshape(n_envs, n)
    for j, (k, team) in enumerate(zip(members, ms)):
        team.kernel_seconds += share
        so = None if not epi[j] else S[envs[j]]
        outs[k] = _take_outputs(team, O[j], so, inputs[j][4], {f: v[j] for f, v in sums.items()})


def _agent_constants(field, ms: list) -> tuple:
    """The field's (n_rows,) agent records with each team's fixed entries (sensing range, half angle, μ, body
    radius) from its ``_kernel_in``, kept on the field and refreshed for an environment whose team changed."""
    cached = getattr(field, "agent_constants", None)
    if cached is None:
        cached = field.agent_constants = (np.zeros(field.n_rows, dtype=K.AGENT_DTYPE), [None] * field.n_envs)
    consts, src = cached
    for team in ms:
        e = team.field.env
        if src[e] is not team:
            consts[team.field.rows] = team._kernel_in
            src[e] = team
    return cached


def _stage_inputs(field, ms: list, inputs: list, batch, sel, envs: np.ndarray) -> None:
    """The epilogue inputs of the teams ``ms`` (rows ``sel`` of ``batch``, environments ``envs``) written into
    the field's stage rows from the batch arrays: attitude, the guards' inputs (``HybridProtocol.stage_guard_inputs``
    over (B, N)) and the compiled local laws (stacked: one assignment)."""
    n_envs, n = field.n_envs, field.n_agents
    S = field.stage_rows.reshape(n_envs, n)
    S["roll"][sel] = batch.roll[sel]
    if ms[0].protocol is not None:
        from ..protocol.hybrid import stage_guard_rows

        outer = np.fromiter((t.team.outer_agent for t in ms), dtype=np.int64, count=len(ms))
        stage_guard_rows(S, sel, batch, outer, [t.protocol for t in ms])
    laws = [i[5] for i in inputs]
    if all(law is not None for law in laws):
        S["gains"][sel] = np.stack([law[0] for law in laws])
        S["a_columns"][sel] = np.stack([law[1] for law in laws])
    else:
        for e, law in zip(envs.tolist(), laws):
            if law is not None:
                S["gains"][e] = law[0]
                S["a_columns"][e] = law[1]


def _kernel_outputs(team: "Simulation", out: np.ndarray, stage_out: "np.ndarray | None", guards: bool) -> np.ndarray:
    """Take the kernel's records (and epilogue outputs) of this step: integrals, E, the covered count."""
    sums = {f: out[f].sum() for f in ("n_footprint", "delta_E", "delta_covered", "delta_sensed")}
    return _take_outputs(team, out, stage_out, guards, sums)


def _take_outputs(team: "Simulation", out: np.ndarray, so: "np.ndarray | None", guards: bool, sums: dict) -> np.ndarray:
    """A team's outputs of this step from its records and their sums (``sums``: by field, over its agents)."""
    team._stage_out = so
    team._proposed = so["next_mode"] if guards else None
    team.integrals = out
    team.footprint_voxels += int(sums["n_footprint"])
    if not team.decay:  # with decay E changes where nobody senses: _full_pass at log times instead
        team.E += float(sums["delta_E"]) * team.vol
        team.covered += int(round(sums["delta_covered"]))
    team.sensed += int(round(sums["delta_sensed"]))  # ever sensed: decay never brings Q back to 0
    return out


# ---------------------------------------------------------------------- the commands
def _commands(teams: "Sequence[Simulation]", outs: list, local_commands: Sequence) -> "list[np.ndarray]":
    """Every team's (N, 4) body-frame commands: the protocol's plan per team (who needs which command; the
    fixed ones; the kernel's compiled local law), then the plug-ins for the rows still open, for all teams in
    one place (:func:`_plugin_commands`)."""
    e_augs, edges, asked = [], [], []
    for k, (team, out) in enumerate(zip(teams, outs)):  # every team's mode edges, from the guards
        e_aug = out["e_hat_aug"] * team.vol
        e_augs.append(e_aug)
        proto = team.protocol
        edges.append(None if proto is None else proto.mode_edges(team.state, team.team, e_aug, team._proposed))
        if proto is not None:
            for i in proto.global_entries(edges[-1]).tolist():
                req = proto.cube_sums_request(team.state, i)
                if req is not None:
                    asked.append((k, i, req))
    sums: list = [{} for _ in teams]
    if asked:  # the per-cube sums of every plan of the step, one launch per field (deviation 142)
        t0 = _time.perf_counter()
        for (k, i, _), got in zip(asked, prefetch_cube_sums([req for _, _, req in asked])):
            sums[k][i] = got
        share = (_time.perf_counter() - t0) / len(asked)
        for k, _, _ in asked:
            teams[k].team.plan_seconds += share
    yaws: list = []
    for team, e, got in zip(teams, edges, sums):  # the entries, each team's in its agents' order
        if e is not None:
            with _limited(team):
                team.protocol.apply_edges(team.state, team.team, e, team.field.values_at, yaws, got)
    settle_arrival_yaws(yaws)  # the entries' eq. 51 searches of all teams in one (deviation 140)
    hybrid = [k for k, team in enumerate(teams) if team.protocol is not None]
    plans: list = [None] * len(teams)  # the command plans of all teams in one pass (deviation 143)
    for k, plan in zip(hybrid, command_plans([teams[k].protocol for k in hybrid], [teams[k].state for k in hybrid])):
        plans[k] = plan
    commands, asks, tracking = [], [], []
    for k, (team, out, given, e_aug) in enumerate(zip(teams, outs, local_commands, e_augs)):
        with _limited(team):
            cmd, ask, plan = _plan(team, out, given, e_aug, plans[k])
        commands.append(cmd)
        asks.append(ask)
        if plan is not None and len(plan.track):
            tracking.append((k, plan))
    # the tracker views of every team in one pass (deviation 141), before the watchdogs (which write no
    # array the views read: the plug-ins see the state the plan saw)
    views, joint = _tracker_views_all([(teams[k], plan) for k, plan in tracking])
    for (k, plan), v in zip(tracking, views):
        asks[k].append(("tracker", plan.track, v))
    replans: list = []
    hyb = [teams[k] for k in hybrid]
    watchdogs([t.protocol for t in hyb], [t.state for t in hyb], [t.team for t in hyb], [t.time for t in hyb],
              [t.field.values_at for t in hyb], replans)
    settle_arrival_yaws(replans)  # the watchdogs' re-plans' searches, before any plug-in or move
    _plugin_commands(teams, commands, asks, joint)
    return commands


def _plan(team: "Simulation", out: np.ndarray, given: "np.ndarray | None", e_aug: np.ndarray, plan) -> tuple:
    """Team ``team``'s commands as far as they need no plug-in, after its mode entries
    (``HybridProtocol.enter_modes``, :func:`_commands`), what its local laws are asked (a list of (role,
    agents, views) whose rows :func:`_plugin_commands` fills) and its ``CommandPlan`` (``plan``: made for all teams
    by ``hybrid.command_plans``; None without a protocol): :func:`_commands` adds the trackers' asks of all teams
    and runs the watchdogs after."""
    st, proto = team.state, team.protocol
    cmd = np.zeros((st.n, 4))
    if proto is None:
        local = np.flatnonzero(st.airborne)
    else:
        local = plan.local
    team.acting = np.zeros(st.n, dtype=bool)
    team.acting[local] = True
    ask = []
    if len(local) and given is not None:
        cmd[local] = given[local]
    elif len(local):
        done = _compiled_local(team, local)
        if done is not None:
            cmd[local] = done
        else:
            ask.append(("local", local, _local_views(team, local, out, e_aug)))
    if proto is None:
        return cmd, ask, None
    cmd[plan.fixed] = plan.fixed_command
    return cmd, ask, plan


def _compiled_local(team: "Simulation", idx: np.ndarray) -> "np.ndarray | None":
    """The local laws' commands for the agents ``idx`` from the kernel's epilogue (issue 22) when every law
    offers a compiled form (:class:`~taichi_cov.control.LinearLocalLaw`) and they are finite; None: call the
    plug-ins (their checked commands then name the bad row)."""
    so = team._stage_out
    if so is None or team._compiled is None or team._compiled[1] is None:
        return None
    t0 = _time.perf_counter()
    cmd = so["command"][idx]
    if not np.isfinite(cmd).all():
        return None
    acc = team.controller_time["local"]  # no plug-in call: ~0 s, counted as batch rows are
    acc[0] += _time.perf_counter() - t0
    acc[1] += len(idx)
    return cmd


def _local_views(team: "Simulation", idx: np.ndarray, out: np.ndarray, e_aug: np.ndarray) -> LocalViews:
    """The local laws' views of the agents ``idx``: on the kernel's a_ik (or, without an epilogue, on
    ``Simulation.local_integrals``)."""
    st, so = team.state, team._stage_out
    a = team.local_integrals(out) if so is None else so["a"]
    return LocalViews(agent=idx, time=team.time, position=_fresh(st.position[idx]), yaw=_fresh(st.yaw[idx]),
                      a=_fresh(a[idx]), e_hat=_fresh(out["e_hat"][idx] * team.vol), e_hat_aug=_fresh(e_aug[idx]),
                      positions=_ro(st.position), voltages=_ro(st.voltage), specs=team.scenario.agents)


def _tracker_views(team: "Simulation", plan) -> TrackerViews:
    """The views of the plan's tracking agents (``plan.track``) for the tracker plug-ins."""
    st, sc = team.state, team.scenario
    idx = plan.track
    pos = st.position
    d = team._pair_distances()[idx]
    near = st.airborne[None, :] & (d < team.R[idx, None])  # σ_ij vanishes beyond R_i
    near[np.arange(len(idx)), idx] = False
    owner, j = np.nonzero(near)
    counts = np.bincount(owner, minlength=len(idx))
    m = len(idx)
    return TrackerViews(position=_fresh(pos[idx]), yaw=_fresh(st.yaw[idx]), target=_fresh(plan.target),
                        target_yaw=_fresh(plan.target_yaw), steer=_fresh(plan.steer), others=_fresh(pos[j]),
                        r_others=_fresh(team.body[j]), owner=_fresh(owner),
                        offsets=_fresh(np.concatenate([[0], np.cumsum(counts)])), r_self=_fresh(team.body[idx]),
                        sensing_range=_fresh(team.R[idx]), u_max=_fresh(team.u_max[idx]),
                        yaw_rate_max=_fresh(team.yaw_rate_max[idx]),
                        yaw_gain=_fresh(np.full(m, sc.automaton.yaw_gain)),
                        r_z_fraction=_fresh(np.full(m, sc.global_mode.r_z_fraction)),
                        slow_radius=_fresh(2.0 * team.u_max[idx] * sc.dt), roll=_fresh(st.roll[idx]),
                        pitch=_fresh(st.pitch[idx]))


def _tracker_views_all(entries: list) -> "tuple[list[TrackerViews], TrackerViews | None]":
    """The tracker views of several teams' plans (``entries``: (team, plan) with tracking agents), each what
    :func:`_tracker_views` gives it, bitwise, and their joint views (None: not built): for teams of one size N
    in one pass over their stacked arrays (deviation 141), each team's views then slices of the joint arrays,
    the joint views what ``concatenate_tracker_views(views, teams=True)`` makes of them, for the plug-in call
    that takes all the teams at once (:func:`~taichi_cov.step.plugin_calls.commands_for_teams`)."""
    if len(entries) < 2 or any(team.state.n != entries[0][0].state.n for team, _ in entries):
        return [_tracker_views(team, plan) for team, plan in entries], None
    teams = [team for team, _ in entries]
    sts = [team.state for team in teams]
    lens = np.array([len(plan.track) for _, plan in entries])
    m = len(lens)
    tk = np.repeat(np.arange(m), lens)
    ia = np.concatenate([plan.track for _, plan in entries])
    rows = np.arange(len(ia))
    P = np.stack([st.position for st in sts])
    R = np.stack([team.R for team in teams])
    body = np.stack([team.body for team in teams])
    u_max = np.stack([team.u_max for team in teams])[tk, ia]
    d = np.stack([team._pair_distances() for team in teams])[tk, ia]
    near = np.stack([st.airborne for st in sts])[tk] & (d < R[tk, ia][:, None])  # σ_ij vanishes beyond R_i
    near[rows, ia] = False
    owner, j = np.nonzero(near)
    counts = np.bincount(owner, minlength=len(ia))
    offsets = np.concatenate([[0], np.cumsum(counts)])
    sc = [team.scenario for team in teams]
    cat = dict(position=P[tk, ia], yaw=np.stack([st.yaw for st in sts])[tk, ia],
               target=np.concatenate([plan.target for _, plan in entries]),
               target_yaw=np.concatenate([plan.target_yaw for _, plan in entries]),
               steer=np.concatenate([plan.steer for _, plan in entries]),
               others=P[tk[owner], j], r_others=body[tk[owner], j], r_self=body[tk, ia], sensing_range=R[tk, ia],
               u_max=u_max, yaw_rate_max=np.stack([team.yaw_rate_max for team in teams])[tk, ia],
               yaw_gain=np.repeat(np.array([s.automaton.yaw_gain for s in sc], dtype=np.float64), lens),
               r_z_fraction=np.repeat(np.array([s.global_mode.r_z_fraction for s in sc], dtype=np.float64), lens),
               slow_radius=2.0 * u_max * np.repeat(np.array([s.dt for s in sc], dtype=np.float64), lens),
               roll=np.stack([st.roll for st in sts])[tk, ia], pitch=np.stack([st.pitch for st in sts])[tk, ia])
    for a in (*cat.values(), owner, offsets):
        a.setflags(write=False)
    mk = np.concatenate([[0], np.cumsum(lens)])
    out = []
    for k in range(m):
        a, b = mk[k], mk[k + 1]
        pa, pb = offsets[a], offsets[b]
        out.append(TrackerViews(owner=_fresh(owner[pa:pb] - a), offsets=_fresh(offsets[a:b + 1] - pa),
                                **{name: v[a:b] if name not in ("others", "r_others") else v[pa:pb]
                                   for name, v in cat.items()}))
    # the joint call's views, as concatenate_tracker_views(out, teams=True) makes them (float64 fields)
    joint = TrackerViews(owner=owner, offsets=offsets, team=_fresh(tk),
                         **{name: _fresh(np.asarray(v, dtype=np.float64)) if v.dtype != np.float64 else v
                            for name, v in cat.items()})
    return out, joint


def _plugin_commands(teams: "Sequence[Simulation]", commands: "list[np.ndarray]", asks: list,
                     joint_trackers: "TrackerViews | None" = None) -> None:
    """The one place the commands stage calls plug-ins, for every team at once: ``asks[k]`` lists team k's
    (role, agents, views) and their rows of ``commands[k]`` are written here. Each role's plug-ins for all teams
    in one call where they can share it (:func:`~taichi_cov.step.plugin_calls.commands_for_teams`, deviation
    123), local laws before trackers (a team's order alone); a batch of one is its own grouped call.
    ``joint_trackers``: the tracker rows of all teams' asks as one batch (:func:`_tracker_views_all`), for a
    joint call of them all (deviation 141)."""
    for role in ("local", "tracker"):
        rows, owners = [], []
        for team, cmd, ask in zip(teams, commands, asks):
            for r, idx, views in ask:
                if r == role:
                    names, plugins = ((team._law_names, team.local_laws) if role == "local"
                                      else (team._tracker_names, team.trackers))
                    rows.append(TeamRows(team.plugins, idx, views, names, plugins, team.time, team.steps + 1))
                    owners.append((team, cmd))
        if len(rows) == 1:  # alone: the team's own grouped call, no joint key to build
            (team, cmd), tr = owners[0], rows[0]
            with _limited(team):
                cmd[tr.idx] = tr.caller.grouped(role, tr.idx, tr.views, tr.names, tr.plugins, tr.t, tr.step)
        elif rows:
            joint = joint_trackers if role == "tracker" else None
            for (_, cmd), tr, c in zip(owners, rows, commands_for_teams(role, rows, joint)):
                cmd[tr.idx] = c


def share_plan_cache(teams: "Sequence[Simulation]") -> None:
    """One :class:`~taichi_cov.protocol.planning.PlanCache` for the teams of one layout (equal domain and grid
    spacing; deviation 124): what one team's plan computes without Q, another team's plan with the same inputs
    reads. Each cached value is a function of the layout and its key alone, so every run stays bitwise as alone."""
    groups: list = []
    for team in teams:
        proto = team.protocol
        if proto is None or getattr(proto, "plan_cache", None) is None or proto.geodesic is not None:
            continue
        key = (team.scenario.domain, team.scenario.spacing)
        for k, members in groups:
            if k == key:
                members.append(proto)
                break
        else:
            groups.append((key, [proto]))
    for _, members in groups:
        for proto in members[1:]:
            proto.plan_cache = members[0].plan_cache


# ---------------------------------------------------------------------- the motion stage and the end
def _motion(teams: "Sequence[Simulation]", commands: "list[np.ndarray]", groups: list) -> None:
    """The move of every team (saturation, eq. 1–2, the safety guard, the protocol's after_move): the compiled
    motion stages of the teams on one shared field in one launch (their ``MotionBatch``), a team on a field of
    its own through ``Simulation._move``; then each team's end (:func:`_end`)."""
    status: dict = {}
    batches: dict = {}
    for k, (team, cmd) in enumerate(zip(teams, commands)):
        with _limited(team):
            if team.motion is not None and isinstance(team.field, EnvSlab):
                act_step.begin_move(team, cmd)
                field = team.field.field
                motion = getattr(field, "motion_batch", None)
                if motion is None:
                    motion = field.motion_batch = MotionBatch(field.n_envs)
                motion.attach(team.motion, team.field.env)
                batches.setdefault(id(motion), (motion, []))[1].append(k)
            else:
                _move_alone(team, cmd)
    for motion, members in batches.values():  # the motion stages of every team that has one: one launch
        motion.launch([teams[k].field.env for k in members])
        for k in members:
            status[k] = teams[k].motion.status()
        clamp = [teams[k] for k in members if status[k] == NEEDS_CLAMP]
        if clamp:  # points outside the domain: clamped on the host together (clamp is per point), resumed together
            _clamp_together(clamp)
            motion.launch([team.field.env for team in clamp])
            for k in members:
                if status[k] == NEEDS_CLAMP:
                    status[k] = teams[k].motion.status()
    _end(teams, status, groups)


def _move_alone(team: "Simulation", cmd: np.ndarray) -> None:
    """The move of a team on its own (``Simulation._move``: the motion stage's launch, or its NumPy reference)
    and, for the NumPy path, the protocol's after_move (the motion stage does after_move itself)."""
    st, proto = team.state, team.protocol
    old = st.position.copy() if team.motion is None else None
    applied = team._move(cmd)
    if proto is not None and team.motion is None:
        proto.after_move(st, applied, old, team.dt)  # Γ_i and the swept yaw integrate the applied inputs


def _clamp_together(teams: "Sequence[Simulation]") -> None:
    """Each team's motion candidates clamped into its domain (``domain.clamp`` is per point: one call for the
    teams whose domains are equal), prepared for a launch from phase 1."""
    groups: list = []
    for team in teams:
        for g in groups:
            if g[0].domain == team.domain:
                g.append(team)
                break
        else:
            groups.append([team])
    for g in groups:
        clamped = g[0].domain.clamp(np.concatenate([s.motion.candidates for s in g]), 0.0)
        for k, team in enumerate(g):
            n = team.state.n
            team.motion.prepare(1, clamped_candidates(team, clamped[k * n:(k + 1) * n]))


def _end(teams: "Sequence[Simulation]", status: dict, groups: list) -> None:
    """The motion stage's end of each team (with its phase-0 status, for a batch's launch) and its clock; the
    state checks over each batch's rows at once (a corrupted state then reported per team, as
    ``Simulation._check_state`` words it); then each team's distances, log and snapshot when due."""
    for k, team in enumerate(teams):
        with _limited(team):
            if status.get(k) is not None:
                act_step.end_move(team, status[k])
            team._advance_clock()
    for batch, ks, sel in groups:
        if not (np.isfinite(batch.position[sel]).all() and np.isfinite(batch.yaw[sel]).all()):
            for k in ks:
                teams[k]._check_state()
    for team in teams:
        with _limited(team):
            team._track_distances()
            if team.time + 1e-9 >= team._next_log:
                team._log()
            if team.scenario.snapshot_every and team.time + 1e-9 >= team._next_snapshot:
                team._snapshot()
        if isinstance(team.field, EnvSlab):
            team.field.now = team.time


def _fresh(a: np.ndarray) -> np.ndarray:
    """Mark an array nobody else holds (a fancy-indexing or arithmetic result) read-only, without a copy."""
    a.setflags(write=False)
    return a
