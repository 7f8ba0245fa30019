"""Orchestration: the step loop that sequences protocol, footprint kernel, controllers and kinematics.

No physics lives here: sensing and coverage are in :mod:`taichi_cov.kernels`, the control laws
in ``controllers/``, the equations of motion in :mod:`taichi_cov.model.kinematics`, the hybrid protocol
in :mod:`taichi_cov.protocol.hybrid`. The team's state is one :class:`~taichi_cov.protocol.state.AgentState` owned
here; its step is the step of a batch of one team (:func:`taichi_cov.step.teams.step_teams`, the one path every
step takes: README deviation 120). Around the step, in modules
of their own that take the simulation: the run loop (checkpoints, Ctrl-C, the watchdog) in
:mod:`taichi_cov.step.run_loop`, the plug-in calls (batches, timing, the time limit) in
:mod:`taichi_cov.step.plugin_calls`, logging, summary and result in :mod:`taichi_cov.step.run_summary`, the state
as a dict in :mod:`taichi_cov.step.run_state`, the disturbances' step in :mod:`taichi_cov.step.disturbance_step`, the
act half of the step (motion stage or its NumPy reference, safety guard, collisions) in :mod:`taichi_cov.step.act_step`.

Over 500 lines because it is the one owner of the state and of the step's order of stages; what could
leave has left for the modules above.
"""
from __future__ import annotations

import math
import time as _time
from pathlib import Path
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .. import kernels as K
from .arch import init_taichi
from ..protocol.automaton import N_MODES, Mode
from . import act_step, disturbance_step, run_loop, run_state, run_summary
from .act_step import pair_distances
from ..protocol import disturbances as DIST
from ..control import LinearLocalLaw
from ..domain import build_domain, build_grid
from ..errors import SimulationError
from ..model.kinematics import body_integrals
from ..kernels.motion import MotionStage
from .plugin_calls import PluginCaller
from .teams import field_arguments, step_teams
from ..control.registry import build as build_plugin
from ..control.registry import one_lookup, require as require_plugin
from ..files.results import CoverageBlocks, RunResult, TimeSeries
from ..scenario import Scenario
from ..protocol.state import AgentState, BatchState, TeamState, batch_of

THRESHOLDS = (0.5, 0.8, 0.9, 0.95)
#: the three coverage figures (summary.json ``time_to`` keys): Q ≥ C*, 1 − E/E(0), Q > 0
METRICS = ("covered_fraction", "error_reduction", "sensed_fraction")


@dataclass(frozen=True)
class AgentView:
    """Read-only snapshot of one agent."""

    index: int
    position: np.ndarray
    yaw: float
    sensing_range: float
    half_angle: float
    mu: float
    body_radius: float
    mode: Mode
    voltage: float
    airborne: bool


class Simulation:
    """One run of a scenario: ``step(n)``, ``run(t_final)``; state readable between steps."""

    def __init__(self, scenario: Scenario, arch: str = "cpu", threads: int | None = None, chunk: int | None = None,
                 allow_unsafe: bool = False, compiled_stages: bool | None = None, field=None,
                 state: AgentState | None = None):
        """``compiled_stages``: run the step's compiled stages (:mod:`taichi_cov.kernels.motion`) instead of their
        NumPy references; None (default): on the CPU only, where Taichi's 64-bit cos and sin are libm's (README
        deviation 82); True on a backend without 64-bit trigonometry (Vulkan) is refused.

        ``field``: an environment's slab of a field of several (:class:`~taichi_cov.kernels.env_slabs.EnvSlab`,
        made for this scenario's layout by :func:`taichi_cov.step.teams.batch_field`) to sense on instead of a
        field of its own; such a simulation is stepped with its batch (:func:`taichi_cov.step.teams.step_teams`).

        ``state``: a row of a :class:`~taichi_cov.protocol.state.BatchState` (its ``row(b)``) to hold this run's
        agent state, set here to the scenario's initial state in place; None: a batch of one of its own
        (deviation 134). The teams of one batch are stepped over its (B, N, …) arrays.

        The plug-ins' entry points are read once for the whole construction (``registry.one_lookup``: each of its
        ~18 lookups read them again, ~20 ms apiece, most of a new layout's start-up once nothing compiles)."""
        with one_lookup():
            self._build(scenario, arch, threads, chunk, allow_unsafe, compiled_stages, field, state)

    def _build(self, scenario: Scenario, arch: str, threads: int | None, chunk: int | None, allow_unsafe: bool,
               compiled_stages: bool | None, field, state: AgentState | None = None) -> None:
        """The body of :meth:`__init__`."""
        self.scenario = sc = scenario
        self.allow_unsafe = allow_unsafe
        self.bound = None
        #: issue 23: g from O through the domain (domain.distance = "geodesic"), before anything else, so a
        #: station that reaches too little is refused first; its grid holds only the voxels O reaches
        self.geodesic = None
        self.load_warnings: list[str] = []  #: issue 34: why the domain may not be served safely (logged once)
        if sc.domain.distance == "geodesic":
            from ..domain import geodesic_for

            dom = build_domain(sc)
            self.geodesic = geodesic_for(sc, dom, build_grid(sc, dom))
            self.load_warnings += narrow_passage_warnings(sc, self.geodesic)
        if sc.protocol == "hybrid":
            from ..scenario import check_team_bound

            self.bound = check_team_bound(sc, allow_unsafe, None if self.geodesic is None else self.geodesic.R_D)
        from ..files.checkpoint import scenario_digest

        #: the scenario and the named files' content (mesh, decay map, trace) as read now, for checkpoints
        self.scenario_digest = scenario_digest(sc)
        self.arch = init_taichi(arch, threads)
        if self.geodesic is None:
            self.domain = build_domain(sc)
            self.grid = build_grid(sc, self.domain)
        else:
            self.domain, self.grid = dom, self.geodesic.grid
        if self.grid.n_domain == 0:
            raise SimulationError("the domain contains no voxel centre: use a finer grid.spacing")
        n = sc.n_agents
        specs = sc.agents
        self.rng = np.random.default_rng(sc.seed)
        self.dt = sc.dt
        self.time = 0.0
        self.steps = 0
        if state is None:  # a batch of one (deviation 134)
            state = BatchState(1, n).row(0)
        elif batch_of(state)[0] is None or state.n != n:
            raise ValueError(f"state: expected a row of a BatchState of {n} agents (BatchState.row(b))")
        state.load(AgentState.initial(specs).arrays())  # in place: the row stays a view of its batch
        self.state = state
        #: the batch this team's state is a row of, and its row (deviation 134)
        self.batch, self.batch_row = batch_of(state)
        self.team = TeamState()
        # fixed per-agent parameters
        self.body = np.array([a.body_radius for a in specs])
        self.R = np.array([a.sensing_range for a in specs])
        self.u_max = np.array([a.u_max for a in specs])
        self.yaw_rate_max = np.array([a.yaw_rate_max for a in specs])
        self._gamma = np.asarray(sc.global_mode.gamma, dtype=np.float64)
        # issue 17: one generator per per-step disturbance source, none when the scenario has none
        self._dist_rng = DIST.step_generators(sc.seed) if sc.disturbances.on else {}
        self.disturbance_log: dict = {"dropouts": [], "losses": [], "repartitions": []}
        self._limits = np.column_stack([self.u_max, self.u_max, self.u_max, self.yaw_rate_max])
        self._kernel_in = np.zeros(n, dtype=K.AGENT_DTYPE)
        self._kernel_in["sensing_range"] = self.R
        self._kernel_in["half_angle"] = [a.half_angle for a in specs]
        self._kernel_in["mu"] = [a.mu for a in specs]
        self._kernel_in["body_radius"] = self.body
        # the kernel's shell masks (eq. 29, 38) use the protocol's shell norm (geometry.shells.shell_norm)
        args = field_arguments(sc, self.grid, self.domain, self.arch, chunk)
        if field is None:
            self.field = K.acquire_field(self.grid, **args)
        else:
            if field.layout_key is None or field.layout_key != K.layout_key(self.grid, **args):
                raise ValueError("field: this environment slab's field was made for another layout (grid, team size, "
                                 "sensing range, dtype or chunk): make it with teams.batch_field")
            field.reset()
            self.field = field
        #: information decay (issue 16): E and the covered count then come from a full pass when logged
        self.decay = self.field.decay
        #: take the guards, a_ik and compiled local commands from the footprint kernel's epilogue (issue 22) where
        #: the field has one (not on SPIR-V); False: the NumPy references (tests)
        self._use_epilogue = True
        self._epilogue_of: tuple = (None, None)  # (field, its (stage_inputs, stage_outputs) or None): see _sense
        self._stage_out = None  # this step's epilogue outputs (STAGE_OUT_DTYPE), when the kernel computed them
        self._proposed = None  # this step's modes proposed by the kernel's guards, when it evaluated them
        self._compiled: tuple | None = None  # (local-law instances, (gains, a columns) or None, (their ids, their entry points))
        self.persistent = {"full_passes": 0, "full_pass_seconds": 0.0, "q_mean": 0.0, "age": [0.0, 0.0, 0.0]}
        self._persistent_bound = None  # taichi_cov.model.bounds.PersistentBound, computed for the first summary
        self.vol = self.grid.voxel_volume
        self.n_domain = self.grid.n_domain
        self.E0 = self.n_domain * sc.c_star ** 3 * self.vol  # eq. 8 at Q = 0
        self.E = self.E0
        self.covered = 0
        self.sensed = 0  # domain voxels with Q > 0
        # Q's increment per step is S·q_dt: dt (eq. 6), or dt / control_period (S once per control iteration)
        self.q_dt = self.dt if sc.accumulation == "continuous" else self.dt / sc.control_period
        # controller plug-ins, one instance per agent and role
        self._law_names = [a.controller or sc.local_controller for a in specs]
        for role, attr, default in (("local", "controller", "local"), ("tracker", "tracker", "tracker")):
            if role == "tracker" and sc.protocol != "hybrid":
                continue
            asked = set()
            for k, a in enumerate(specs):  # an unknown name: the file and the field, before any work
                own = getattr(a, attr)
                name = own or (sc.local_controller if role == "local" else sc.tracker)
                field = f"agents[{k}].{attr}" if own else f"controllers.{default}"
                if (name, own) not in asked:
                    asked.add((name, own))
                    require_plugin(name, role, sc.source, field)
        self.local_laws = [build_plugin(name, "local", a, sc.plugin_settings, sc.source)
                           for name, a in zip(self._law_names, specs)]
        self._tracker_names = [a.tracker or sc.tracker for a in specs]
        self.trackers = []
        self.plugins = PluginCaller(sc.call_time_limit)  # plug-in calls: timing, time limit, batch groups
        self._distances: tuple | None = None  # (positions, their pair distances)
        self.integrals = np.zeros(n, dtype=K.FOOTPRINT_DTYPE)
        self.min_pair_distance = math.inf
        self.collisions = 0
        self._in_collision = np.zeros((n, n), dtype=bool)  # airborne pairs i < j closer than r_i + r_j
        self._upper = np.triu(np.ones((n, n), dtype=bool), 1)
        self._safe_pair = self.body[:, None] + self.body[None, :]
        self.safety_interventions = 0
        self.footprint_voxels = 0
        self.acting = np.zeros(n, dtype=bool)  #: agents in local coverage on the last step (their law's command used)
        self.protocol = None
        if sc.protocol == "hybrid":
            from ..protocol.hybrid import HybridProtocol

            self.trackers = [build_plugin(name, "tracker", a, sc.plugin_settings, sc.source)
                             for name, a in zip(self._tracker_names, specs)]
            self.protocol = HybridProtocol(sc, self.domain, self.grid, geodesic=self.geodesic)
            # waypoint planning sums Q by cube on the field's blocks (NumPy by block for a geodesic ρ)
            self.protocol.use_field(self.field)
            self.protocol.reset(self.state)
        #: the motion stage (saturation, eq. 1–2, the guards' fast paths, after_move, distances) in one launch;
        #: None: the NumPy reference (``_move`` and friends)
        self.motion = None
        if _compiled(compiled_stages, self.arch):
            self.motion = MotionStage(n, self.dt, self.u_max, self.yaw_rate_max, self.body, self.R, self._gamma,
                                      self.domain, noise=sc.disturbances.noise.on, gust=sc.disturbances.gust.on,
                                      hybrid=self.protocol is not None, n_modes=N_MODES, scan_mode=int(Mode.SCAN_YAW))
        self._time_to = {k: {f"{x:g}": None for x in THRESHOLDS} for k in METRICS}
        self._open_floor = None  # (the _time_to dict, its lowest open threshold per figure): _advance_clock
        self.series = TimeSeries(n)
        self.snapshots: list[tuple[float, np.ndarray]] = []  # (t, Q on the y = 0 plane)
        self._slice_j = int(np.clip(np.floor((0.0 - self.grid.origin[1]) / self.grid.spacing[1]), 0,
                                    self.grid.shape[1] - 1))
        self._next_snapshot = 0.0
        self._next_log = 0.0
        self.wall_seconds = 0.0
        self.kernel_seconds = 0.0  # wall time inside footprint_step (the Taichi launch and its I/O)
        self.checkpoint_seconds = 0.0  # wall time writing checkpoints in this process (not in the state)
        self._run_log = None  # the checkpoint's log of the growing lists (files.run_logs.RunLog): deviation 100
        self._field_chain = None  # the writer of a big field's checkpoint files (files.field_chain): deviation 117
        self._log()
        if sc.snapshot_every:
            self._snapshot()

    def close(self) -> None:
        """Hand the coverage field back for reuse by a later simulation of the same layout."""
        field, self.field = getattr(self, "field", None), None
        if field is not None:
            K.release_field(field)

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - never raise from a finaliser (e.g. at interpreter exit)
            pass

    def __enter__(self) -> "Simulation":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ read-only views
    @property
    def coverage(self) -> np.ndarray:
        """Q as a dense array on the grid (0 outside the domain)."""
        return self.field.to_numpy()

    @property
    def covered_fraction(self) -> float:
        """Volume fraction of the domain with Q ≥ C*."""
        return self.covered / self.n_domain

    @property
    def sensed_fraction(self) -> float:
        """Volume fraction of the domain with Q > 0 (ever sensed)."""
        return self.sensed / self.n_domain

    @property
    def error_reduction(self) -> float:
        """1 − E(t)/E(0)."""
        return 1.0 - self.E / self.E0

    @property
    def agents(self) -> tuple[AgentView, ...]:
        sc, st = self.scenario, self.state
        return tuple(AgentView(i, st.position[i].copy(), float(st.yaw[i]), float(self.R[i]), sc.agents[i].half_angle,
                               sc.agents[i].mu, float(self.body[i]), Mode(int(st.mode[i])), float(st.voltage[i]),
                               bool(st.airborne[i])) for i in range(sc.n_agents))

    # the state's arrays under their short names (live: writing into them changes the state)
    pos = property(lambda self: self.state.position, lambda self, v: self.state.position.__setitem__(..., v))
    yaw = property(lambda self: self.state.yaw, lambda self, v: self.state.yaw.__setitem__(..., v))
    pitch = property(lambda self: self.state.pitch)
    roll = property(lambda self: self.state.roll)
    mode = property(lambda self: self.state.mode)
    airborne = property(lambda self: self.state.airborne)
    voltage = property(lambda self: self.state.voltage)
    shell = property(lambda self: self.state.shell)
    energy = property(lambda self: self.state.energy)

    # ------------------------------------------------------------------ stepping
    def step(self, n: int = 1, local_commands: np.ndarray | None = None) -> None:
        """Advance n time steps.

        ``local_commands`` ((N, 4) body-frame commands, e.g. a learned policy's actions from
        :mod:`taichi_cov.rl`) replaces the local law's commands of the agents the protocol puts in local
        coverage on these steps; every other mode, the saturation and the safety guard are unchanged.
        :attr:`acting` marks the agents whose row was used on the last step.
        """
        if local_commands is not None:
            local_commands = np.asarray(local_commands, dtype=np.float64)
            if local_commands.shape != (self.state.n, 4):
                raise ValueError(f"local_commands: shape {local_commands.shape}, expected ({self.state.n}, 4)")
        one, given = [self], [local_commands]
        with self.plugins.time_limit():
            for _ in range(n):
                step_teams(one, given)  # the step of a batch of one (README deviation 120)

    def run(self, t_final: float | None = None, progress: Callable[["Simulation"], None] | None = None,
            progress_every: float = 1.0, checkpoint_path: str | Path | None = None,
            checkpoint_every: float | None = None, on_interrupt: Callable[[], None] | None = None,
            on_abandon: Callable[[RunResult, str], None] | None = None, streamed: bool = False) -> RunResult:
        """Step until ``t_final`` (default: the scenario's) and return the result (``streamed``: its Q read from
        the field when saved, for a result saved before the simulation steps on: :meth:`result`).

        With ``checkpoint_path``, the state is written atomically every ``checkpoint_every``
        simulated seconds. Ctrl-C (SIGINT, main thread only) finishes the current step, writes a
        checkpoint and raises KeyboardInterrupt; ``on_interrupt`` is called at that first Ctrl-C. A
        second Ctrl-C raises KeyboardInterrupt at once, wherever it lands (inside a plug-in too). A
        process that ignores SIGINT (SIG_IGN, e.g. a sweep worker) keeps ignoring it.

        Whatever ends a step half-way (the second Ctrl-C, a :class:`~taichi_cov.errors.PluginFailure`,
        a SimulationError, ...) leaves the simulation in its last consistent state before it
        propagates: the state of the last checkpoint written by this call, else the state this call
        started from (which is then written to ``checkpoint_path`` if this call wrote none), so that
        partial results and the checkpoint on disk describe the same completed step.

        A plug-in that escapes both (catches BaseException, cancels SIGALRM) is stopped by a watchdog
        thread (:class:`~taichi_cov.step.run_loop.Watchdog`): it writes that last consistent state to
        ``checkpoint_path``, hands ``on_abandon(partial result, message)`` the partial result (default: the
        message on stderr) and ends the process with exit status 1 (``os._exit``: the plug-in keeps the
        main thread).
        """
        return run_loop.run(self, t_final, progress, progress_every, checkpoint_path, checkpoint_every,
                            on_interrupt, on_abandon, streamed)

    def _full_pass(self) -> None:
        """With decay: E, the covered count, the mean level and the age of information over the whole domain at
        the field's time (one pass over the domain, then the ages from the per-voxel update times; timed)."""
        t0 = _time.perf_counter()
        r = self.field.full_pass()
        self.E = r["h_sum"] * self.vol
        self.covered = r["covered"]
        p = self.persistent
        p["q_mean"] = r["q_sum"] / self.n_domain
        p["age"] = [r["age_mean"], r["age_p95"], r["age_max"]]
        p["full_passes"] += 1
        p["full_pass_seconds"] += _time.perf_counter() - t0

    def _advance_clock(self) -> None:
        """The clock one step on, and the first time each figure reached each threshold (``summary.json``'s
        ``time_to``). The lowest threshold still open per figure is kept beside the dict it was read from (a
        restored state brings a new dict, read again), so a step that reaches none skips the dict."""
        self.time = (self.steps + 1) * self.dt
        self.steps += 1
        vals = (self.covered_fraction, self.error_reduction, self.sensed_fraction)
        floor = self._open_floor
        if floor is None or floor[0] is not self._time_to:
            floor = self._open_floor = (self._time_to, _open_thresholds(self._time_to))
        if vals[0] < floor[1][0] and vals[1] < floor[1][1] and vals[2] < floor[1][2]:
            return
        for key, val in zip(METRICS, vals):
            for thr, when in self._time_to[key].items():
                if when is None and val >= float(thr):
                    self._time_to[key][thr] = self.time
        self._open_floor = (self._time_to, _open_thresholds(self._time_to))

    def _neighbours(self) -> np.ndarray:
        """(N, N) bool: row i marks the airborne agents j ≠ i whose avoidance ball (radius R_i + r_i + r_j,
        eq. 24) can reach i's footprint."""
        d = self._pair_distances()
        if self.motion is not None and d is self.motion.distances:  # the motion stage's, for these positions
            return self.motion.neighbours(self.state.airborne)
        reach = 2 * self.R[:, None] + self.body[:, None] + self.body[None, :]
        adj = (d <= reach) & self.state.airborne[None, :]
        np.fill_diagonal(adj, False)
        return adj

    def _pair_distances(self) -> np.ndarray:
        """(N, N) distances between the agents' current positions, computed once per set of positions."""
        pos = self.state.position
        cached = self._distances
        if cached is None or not (cached[0] == pos).all():  # NaN never equals: recomputed, then _check_state reports it
            self._distances = cached = (pos.copy(), pair_distances(pos))
        return cached[1]

    def local_integrals(self, out: np.ndarray) -> np.ndarray:
        """a_i0..a_i5 (eq. 16–21) as volume integrals, from the kernel's raw sums; shape (N, 6). The reference
        of the footprint kernel's epilogue, which computes the same in the launch (``_stage_out["a"]``)."""
        st = self.state
        return body_integrals(out, st.roll, st.pitch, st.yaw, self.vol)

    # ------------------------------------------------------------------ controllers
    def _compiled_laws(self) -> "tuple[np.ndarray, np.ndarray] | None":
        """Per agent, the gains and a columns of its local law's compiled form, (N, 4) each; None when some
        plug-in offers none (``compiled_form()`` missing or None). Asked again only when the instances change."""
        laws = self.local_laws
        cached = self._compiled  # holds the instances: their ids cannot be reused meanwhile
        key = (tuple(map(id, laws)), _entry_points(laws))
        if cached is not None and key == cached[2]:
            return cached[1]
        forms = [getattr(law, "compiled_form", None) for law in laws]
        forms = [f() if callable(f) else None for f in forms]
        out = None
        if forms and all(isinstance(f, LinearLocalLaw) for f in forms):
            out = (np.array([f.gains for f in forms], dtype=np.float64),
                   np.array([f.a_columns for f in forms], dtype=np.float64))
        self._compiled = (tuple(laws), out, key)
        return out

    def _call_grouped(self, role: str, idx: np.ndarray, views, names: list, plugins: list) -> np.ndarray:
        """Commands for the agents ``idx``, batched by plug-in class and settings (:meth:`PluginCaller.grouped`)."""
        return self.plugins.grouped(role, idx, views, names, plugins, self.time, self.steps + 1)

    def call_controller(self, role: str, name: str, controller, view, agents: tuple[int, ...] | None = None
                        ) -> np.ndarray:
        """One timed, checked call of a plug-in's ``command`` (``agents``: the agent it is for, for messages)."""
        return self.plugins.call(role, name, controller, view, agents, self.time, self.steps + 1)

    def call_controller_batch(self, role: str, name: str, controller, views,
                              agents: tuple[int, ...] | None = None) -> np.ndarray:
        """One timed, checked call of a plug-in's ``command_batch`` for several agents: (M, 4)."""
        return self.plugins.call_batch(role, name, controller, views, agents, self.time, self.steps + 1)

    @property
    def controller_time(self) -> dict:
        """Seconds and calls per role spent in the plug-ins (checkpointed)."""
        return self.plugins.controller_time

    @controller_time.setter
    def controller_time(self, value: dict) -> None:
        self.plugins.controller_time = value

    # ------------------------------------------------------------------ kinematics and safety
    def _move(self, cmd: np.ndarray) -> np.ndarray:
        """Saturate the commands, apply eq. 1–2 and the safety guard (:func:`taichi_cov.step.act_step.move`)."""
        return act_step.move(self, cmd)

    def _safe_positions(self, new: np.ndarray) -> np.ndarray:
        """The domain clamp and the discrete safety guard (:func:`taichi_cov.step.act_step.safe_positions`)."""
        return act_step.safe_positions(self, new)

    # ------------------------------------------------------------------ disturbances (issue 17)
    def _disturb(self) -> bool:
        """This step's agent losses and dropout onsets (:func:`taichi_cov.step.disturbance_step.disturb`)."""
        return disturbance_step.disturb(self)

    def _note_repartition(self) -> None:
        disturbance_step.note_repartition(self)

    def _check_state(self, step: int | None = None) -> None:
        st = self.state
        if np.isfinite(st.position).all() and np.isfinite(st.yaw).all():
            return
        for name, arr in (("position", st.position), ("yaw", st.yaw)):
            bad = ~np.all(np.isfinite(arr.reshape(st.n, -1)), axis=1)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise SimulationError(f"non-finite {name} for agent {i} in mode {Mode(int(st.mode[i])).name} "
                                      f"at step {self.steps if step is None else step} (t = {self.time:.3f} s)")

    def _track_distances(self) -> None:
        """Minimum pair distance and collision onsets (:func:`taichi_cov.step.act_step.track_distances`)."""
        act_step.track_distances(self)

    def _snapshot(self) -> None:
        run_summary.snapshot(self)

    def _log(self) -> None:
        run_summary.log(self)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Everything needed to continue this run exactly: field, agents, protocol, metrics, RNG."""
        return run_state.state_dict(self)

    def set_state(self, st: dict) -> None:
        """Restore a state produced by :meth:`state_dict` on a simulation of the same scenario."""
        run_state.set_state(self, st)

    def checkpoint(self, path: str | Path) -> Path:
        """Write the state atomically (temp file, fsync, rename) in the code-free format of :mod:`.checkpoint`,
        after appending the growing lists' new records to the log beside it (``checkpoint.log``: deviation 100)."""
        run_loop.write_state(self, path, self.state_dict())
        return Path(path)

    def restore(self, path: str | Path) -> None:
        """Continue from a checkpoint written by :meth:`checkpoint` for this scenario (else CheckpointError)."""
        from ..files.checkpoint import CheckpointError, check_field_format, read_checkpoint

        from ..files.state_schema import check_state, layout_of

        from ..files.run_logs import read_log
        from ..files.state_schema import check_logged
        from ..files.field_chain import block_offsets, is_chain, read_chain

        st = read_checkpoint(path, self.scenario_digest)
        check_field_format(st, path)
        chain = st.get("field") if is_chain(st.get("field")) else None
        if chain is not None:  # a big field: its full file and deltas beside the checkpoint (deviation 117)
            st["field"] = read_chain(path, chain, self.scenario_digest, block_offsets(self.field.layout.cells))
        lay = layout_of(self)
        check_state(st, str(path), lay)  # every leaf by value, plug-in classes (deviations 87, 88)
        lists, log = read_log(path, st["log"], self.scenario_digest)  # deviation 100: the growing lists
        check_logged(lists, st["grown"], str(log.path), lay)
        try:
            run_state.load_lists(self, lists)
            self.set_state(st)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            raise CheckpointError(f"{path}: the state does not fit this simulation: {type(exc).__name__}: {exc}") from None
        self._run_log = log
        writer = run_loop.field_chain(self, path)
        if chain is not None:
            writer.adopt(chain["chain"], st["field"])

    # ------------------------------------------------------------------ results
    @property
    def safe_distance(self) -> float:
        """Smallest r_i + r_j over agent pairs."""
        b = np.sort(self.body)
        return float(b[0] + b[1]) if len(b) > 1 else float("nan")

    def summary(self) -> dict:
        """What summary.json holds for the current state (:func:`taichi_cov.step.run_summary.summary`)."""
        return run_summary.summary(self)

    def result(self, complete: bool = True, streamed: bool = False) -> RunResult:
        """The run's result now: summary, time series, Q by block, snapshots. ``streamed``: Q is read from the
        field block-chunk by block-chunk when the result is saved, with no whole-domain float64 copy
        (deviation 126); such a result refuses to read Q once the simulation has stepped on."""
        return run_summary.result(self, complete, streamed)

    def coverage_blocks(self) -> CoverageBlocks:
        """Q (at the field's time) by block: what coverage.npz holds."""
        return run_summary.coverage_blocks(self.field)


def _open_thresholds(time_to: dict) -> tuple:
    """The lowest threshold not yet reached of each figure of ``METRICS`` (inf: all reached)."""
    return tuple(min((float(thr) for thr, when in time_to[key].items() if when is None), default=math.inf)
                 for key in METRICS)


def _entry_points(laws: list) -> tuple:
    """The local laws' command entry points — each class's ``command``/``command_batch`` and whether any
    instance replaced one: when this changes, their compiled forms are asked again (a form stands in for
    these calls only while they are the law's own; a law with a replaced one offers none)."""
    classes = dict.fromkeys(map(type, laws))
    replaced = any("command" in d or "command_batch" in d for d in (getattr(law, "__dict__", {}) for law in laws))
    return tuple((c, getattr(c, "command", None), getattr(c, "command_batch", None)) for c in classes), replaced


def _compiled(choice: bool | None, arch: str) -> bool:
    """Whether a simulation on ``arch`` runs the compiled stages (``Simulation``'s ``compiled_stages``)."""
    if choice is None:
        return arch == "cpu"
    if choice and arch == "vulkan":
        raise ValueError("compiled_stages=True: the Vulkan backend has no 64-bit cos and sin; use arch cpu")
    return bool(choice)


def narrow_passage_warnings(sc, geo) -> "list[str]":
    """Issue 34 (README deviation 99): a warning, logged at load, when some of the domain lies beyond a passage
    narrower than the barrier's zone R_z (eq. 52), where two agents cannot pass each other and one may strand."""
    import logging

    from geometry.geodesic import narrow_passages

    r = np.array([a.body_radius for a in sc.agents], dtype=np.float64)
    R = np.array([a.sensing_range for a in sc.agents], dtype=np.float64)
    if len(r) < 2:
        return []
    r_z = float(np.max(2.0 * r + sc.global_mode.r_z_fraction * (R - 2.0 * r)))
    beyond = narrow_passages(geo, r_z)
    if not beyond:
        return []
    msg = (f"{sc.name}: domain: {beyond} of {geo.grid.n_domain} domain voxels lie beyond a passage narrower than "
           f"the barrier's zone R_z = {r_z:.3g} m (global.r_z_fraction = {sc.global_mode.r_z_fraction:g}): two agents "
           f"cannot pass each other there and an agent on its way home may strand; widen the doors or lower "
           f"global.r_z_fraction")
    logging.getLogger("taichi_cov").warning("taichi-cov: warning: %s", msg)
    return [msg]
