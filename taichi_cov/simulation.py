"""Orchestration: the step loop that sequences protocol, footprint kernel, controllers and kinematics.

No physics lives here: sensing and coverage are in :mod:`taichi_cov.kernels`, the control laws
in ``controllers/``, the equations of motion in :mod:`taichi_cov.kinematics`, the hybrid protocol
in :mod:`taichi_cov.hybrid`. The team's state is one :class:`~taichi_cov.state.AgentState` owned
here; :meth:`Simulation._step_once` is the whole step, one stage per line.
"""
from __future__ import annotations

import copy
import math
import operator
import time as _time
from pathlib import Path
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import kernels as K
from .arch import init_taichi
from .automaton import Mode
from . import disturbances as DIST
from .control import LocalView, LocalViews, TrackerViews, checked_command, checked_commands
from .domain import build_domain, build_grid
from .errors import ScenarioError, SimulationError
from .kinematics import euler_rates, saturate, to_body, wrap_angle, world_velocity
from .plugins import build as build_plugin
from .results import RunResult, TimeSeries
from .scenario import Scenario
from .state import AgentState, TeamState

THRESHOLDS = (0.5, 0.8, 0.9, 0.95)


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
                 allow_unsafe: bool = False):
        self.scenario = sc = scenario
        self.allow_unsafe = allow_unsafe
        self.bound = None
        if sc.protocol == "hybrid":
            from .scenario import team_size_check

            self.bound = team_size_check(sc)
            if not self.bound.feasible and not allow_unsafe:
                raise ScenarioError(sc.source, "agents", f"{sc.n_agents} agents",
                                    f"exceed Theorem 4's bound (eq. 40): {self.bound.message}; "
                                    "pass --allow-unsafe (allow_unsafe=True) to run anyway")
        self.arch = init_taichi(arch, threads)
        self.domain = build_domain(sc)
        self.grid = build_grid(sc, self.domain)
        if self.grid.n_domain == 0:
            raise SimulationError("the domain contains no voxel centre: use a finer grid.spacing")
        n = sc.n_agents
        specs = sc.agents
        self.rng = np.random.default_rng(sc.seed)
        self.dt = sc.dt
        self.time = 0.0
        self.steps = 0
        self.state = AgentState.initial(specs)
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
        self._kernel_in = np.zeros(n, dtype=K_AGENT_DTYPE)
        self._kernel_in["sensing_range"] = self.R
        self._kernel_in["half_angle"] = [a.half_angle for a in specs]
        self._kernel_in["mu"] = [a.mu for a in specs]
        self._kernel_in["body_radius"] = self.body
        self.field = K.acquire_field(self.grid, sc.c_star, n, max_range=float(self.R.max()), dtype=sc.dtype,
                                     chunk=chunk or (256 if self.arch == "cpu" else 32),
                                     c1_normalised=sc.c1_units == "normalised")
        self.vol = self.grid.voxel_volume
        self.n_domain = self.grid.n_domain
        self.E0 = self.n_domain * sc.c_star ** 3 * self.vol  # eq. 8 at Q = 0
        self.E = self.E0
        self.covered = 0
        # controller plug-ins, one instance per agent and role
        self._law_names = [a.controller or sc.local_controller for a in specs]
        self.local_laws = [build_plugin(name, "local", a, sc.plugin_settings, sc.source)
                           for name, a in zip(self._law_names, specs)]
        self._tracker_names = [a.tracker or sc.tracker for a in specs]
        self.trackers = []
        self.controller_time = {"local": [0.0, 0], "tracker": [0.0, 0]}  # seconds, calls
        self._distances: tuple | None = None  # (positions, their pair distances)
        self._group_cache: dict[str, tuple] = {}  # role -> (plug-in ids, group per agent, group keys)
        self.integrals = np.zeros(n, dtype=K_FOOTPRINT_DTYPE)
        self.min_pair_distance = math.inf
        self.collisions = 0
        self._in_collision = np.zeros((n, n), dtype=bool)  # airborne pairs i < j closer than r_i + r_j
        self._upper = np.triu(np.ones((n, n), dtype=bool), 1)
        self._safe_pair = self.body[:, None] + self.body[None, :]
        self.safety_interventions = 0
        self.footprint_voxels = 0
        self.protocol = None
        if sc.protocol == "hybrid":
            from .hybrid import HybridProtocol

            self.trackers = [build_plugin(name, "tracker", a, sc.plugin_settings, sc.source)
                             for name, a in zip(self._tracker_names, specs)]
            self.protocol = HybridProtocol(sc, self.domain, self.grid)
            self.protocol.reset(self.state)
        self._time_to = {k: {f"{x:g}": None for x in THRESHOLDS} for k in ("covered_fraction", "error_reduction")}
        self.series = TimeSeries(n)
        self.snapshots: list[tuple[float, np.ndarray]] = []  # (t, Q on the y = 0 plane)
        self._slice_j = int(np.clip(np.floor((0.0 - self.grid.origin[1]) / self.grid.spacing[1]), 0,
                                    self.grid.shape[1] - 1))
        self._next_snapshot = 0.0
        self._next_log = 0.0
        self.wall_seconds = 0.0
        self.kernel_seconds = 0.0  # wall time inside footprint_step (the Taichi launch and its I/O)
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
    def step(self, n: int = 1) -> None:
        """Advance n time steps."""
        t0 = _time.perf_counter()
        for _ in range(n):
            self._step_once()
        self.wall_seconds += _time.perf_counter() - t0

    def run(self, t_final: float | None = None, progress: Callable[["Simulation"], None] | None = None,
            progress_every: float = 1.0, checkpoint_path: str | Path | None = None,
            checkpoint_every: float | None = None) -> RunResult:
        """Step until ``t_final`` (default: the scenario's) and return the result.

        With ``checkpoint_path``, the state is written atomically every ``checkpoint_every``
        simulated seconds, and once more if the run is interrupted (Ctrl-C) before re-raising.
        """
        t_end = self.scenario.t_final if t_final is None else float(t_final)
        n_total = int(round((t_end - self.time) / self.dt))
        ck_steps = None
        if checkpoint_path is not None and checkpoint_every:
            ck_steps = max(1, int(round(checkpoint_every / self.dt)))
        last = _time.perf_counter()
        stop = {"now": False}

        def on_sigint(signum, frame) -> None:  # finish the current step, then stop between steps
            stop["now"] = True

        import signal
        import threading

        previous = None
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGINT, on_sigint)
        try:
            for _ in range(max(0, n_total)):
                if stop["now"]:
                    if checkpoint_path is not None:
                        self.checkpoint(checkpoint_path)
                    raise KeyboardInterrupt
                self.step(1)
                if ck_steps is not None and self.steps % ck_steps == 0:
                    self.checkpoint(checkpoint_path)
                if progress is not None and _time.perf_counter() - last >= progress_every:
                    progress(self)
                    last = _time.perf_counter()
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        if progress is not None:
            progress(self)
        return self.result()

    def _step_once(self) -> None:
        """One step: protocol events -> kernel -> integrals -> guards and controllers -> move -> protocol -> log."""
        st, proto = self.state, self.protocol
        self._check_state(self.steps + 1)  # a corrupted state is reported as such, before any plug-in sees it
        lost = self._disturb() if self._dist_rng else False  # issue 17: agent losses, sensor dropouts
        if proto is not None:
            proto.before_kernel(st, self.team, self.time)  # take-offs, landings, voltages, partition
            if lost:
                self._note_repartition()
        out = self._sense()  # the footprint kernel: Q += S dt, ê_i and the a_ik integrands
        cmd = self._commands(out)  # guards for the whole team, then the controllers
        old = st.position.copy()
        self._move(cmd)  # saturation, eq. 1–2, the discrete safety guard
        if proto is not None:
            proto.after_move(st, cmd, old, self.dt)
        self._advance_clock()
        self._check_state()
        self._track_distances()
        if self.time + 1e-9 >= self._next_log:
            self._log()
        if self.scenario.snapshot_every and self.time + 1e-9 >= self._next_snapshot:
            self._snapshot()

    def _sense(self) -> np.ndarray:
        """Run the footprint kernel for the current poses and shells; accumulate E and the covered count."""
        st, kin = self.state, self._kernel_in
        kin["position"] = st.position
        kin["yaw"] = st.yaw
        kin["pitch"] = st.pitch
        kin["shell_inner"] = st.shell[:, 0]
        kin["shell_outer"] = st.shell[:, 1]
        t_k = _time.perf_counter()
        active = st.airborne.copy()
        if self.scenario.disturbances.dropout.on:
            active &= ~(self.time < st.sensor_off_until)  # S_i off during a dropout
        out = _footprint_step(self.field, kin, active, self._neighbours(), self.dt)
        self.kernel_seconds += _time.perf_counter() - t_k
        self.integrals = out
        self.footprint_voxels += int(out["n_footprint"].sum())
        self.E += float(out["delta_E"].sum()) * self.vol
        self.covered += int(round(out["delta_covered"].sum()))
        return out

    def _advance_clock(self) -> None:
        self.time = (self.steps + 1) * self.dt
        self.steps += 1
        for key, val in (("covered_fraction", self.covered_fraction), ("error_reduction", self.error_reduction)):
            for thr, when in self._time_to[key].items():
                if when is None and val >= float(thr):
                    self._time_to[key][thr] = self.time

    def _neighbours(self) -> np.ndarray:
        """(N, N) bool: row i marks the airborne agents j ≠ i whose avoidance ball (radius R_i + r_i + r_j,
        eq. 24) can reach i's footprint."""
        d = self._pair_distances()
        reach = 2 * self.R[:, None] + self.body[:, None] + self.body[None, :]
        adj = (d <= reach) & self.state.airborne[None, :]
        np.fill_diagonal(adj, False)
        return adj

    def _pair_distances(self) -> np.ndarray:
        """(N, N) distances between the agents' current positions, computed once per set of positions."""
        pos = self.state.position
        cached = self._distances
        if cached is None or not np.array_equal(cached[0], pos):
            self._distances = cached = (pos.copy(), pair_distances(pos))
        return cached[1]

    def local_integrals(self, out: np.ndarray) -> np.ndarray:
        """a_i0..a_i5 (eq. 16–21) as volume integrals, from the kernel's raw sums; shape (N, 6)."""
        st = self.state
        cp = np.cos(st.pitch)
        cf, sf = np.cos(st.roll), np.sin(st.roll)
        a = np.zeros((len(out), 6))
        a[:, 0] = out["a0"]
        a[:, 1:4] = to_body(out["a_position"], st.roll, st.pitch, st.yaw)  # R_1ᵀ A
        a[:, 4] = out["a_yaw"] * sf / cp + out["a_pitch"] * cf  # eq. 20
        a[:, 5] = out["a_yaw"] * cf / cp - out["a_pitch"] * sf  # eq. 21
        return a * self.vol

    # ------------------------------------------------------------------ controllers
    def _commands(self, out: np.ndarray) -> np.ndarray:
        """(N, 4) body-frame commands: the protocol says who needs which, the plug-ins compute them."""
        st, proto = self.state, self.protocol
        cmd = np.zeros((st.n, 4))
        e_aug = out["e_hat_aug"] * self.vol
        if proto is None:
            local = np.flatnonzero(st.airborne)
        else:
            plan = proto.plan_commands(st, self.team, e_aug, self.field.values_at)
            local = plan.local
        if len(local):
            cmd[local] = self._local_commands(local, out, e_aug)
        if proto is not None:
            cmd[plan.fixed] = plan.fixed_command
            if len(plan.track):
                cmd[plan.track] = self._tracker_commands(plan)
            proto.watchdog(st, self.team, self.time, self.field.values_at)
        return cmd

    def _local_commands(self, idx: np.ndarray, out: np.ndarray, e_aug: np.ndarray) -> np.ndarray:
        st = self.state
        a = self.local_integrals(out)
        views = LocalViews(agent=idx, time=self.time, position=_ro(st.position[idx]), yaw=_ro(st.yaw[idx]),
                           a=_ro(a[idx]), e_hat=_ro(out["e_hat"][idx] * self.vol), e_hat_aug=_ro(e_aug[idx]),
                           positions=_ro(st.position), voltages=_ro(st.voltage), specs=self.scenario.agents)
        return self._call_grouped("local", idx, views, self._law_names, self.local_laws)

    def _tracker_commands(self, plan) -> np.ndarray:
        st, sc = self.state, self.scenario
        idx = plan.track
        pos = st.position
        d = self._pair_distances()[idx]
        near = st.airborne[None, :] & (d < self.R[idx, None])  # σ_ij vanishes beyond R_i
        near[np.arange(len(idx)), idx] = False
        owner, j = np.nonzero(near)
        counts = np.bincount(owner, minlength=len(idx))
        m = len(idx)
        views = TrackerViews(position=_ro(pos[idx]), yaw=_ro(st.yaw[idx]), target=_ro(plan.target),
                             target_yaw=_ro(plan.target_yaw), steer=_ro(plan.steer), others=_ro(pos[j]),
                             r_others=_ro(self.body[j]), owner=_ro(owner),
                             offsets=_ro(np.concatenate([[0], np.cumsum(counts)])), r_self=_ro(self.body[idx]),
                             sensing_range=_ro(self.R[idx]), u_max=_ro(self.u_max[idx]),
                             yaw_rate_max=_ro(self.yaw_rate_max[idx]), yaw_gain=_ro(np.full(m, sc.automaton.yaw_gain)),
                             r_z_fraction=_ro(np.full(m, sc.global_mode.r_z_fraction)),
                             slow_radius=_ro(2.0 * self.u_max[idx] * sc.dt), roll=_ro(st.roll[idx]),
                             pitch=_ro(st.pitch[idx]))
        return self._call_grouped("tracker", idx, views, self._tracker_names, self.trackers)

    def _call_grouped(self, role: str, idx: np.ndarray, views, names: list, plugins: list) -> np.ndarray:
        """Commands for the agents ``idx``: one ``command_batch`` call per group of agents whose plug-ins
        are the same class with the same settings, else one ``command`` call per agent (in agent order)."""
        out = np.zeros((len(idx), 4))
        gid, reps = self._batch_groups(role, names, plugins)
        g = gid[idx]
        for k in np.flatnonzero(g < 0):
            i = int(idx[k])
            out[k] = self.call_controller(role, names[i], plugins[i], views[int(k)])
        for group in np.unique(g[g >= 0]):
            ks = np.flatnonzero(g == group)
            sub = views if len(ks) == len(idx) else _take(views, ks)
            out[ks] = self.call_controller_batch(role, names[idx[ks[0]]], plugins[idx[ks[0]]], sub)
        return out

    def _batch_groups(self, role: str, names: list, plugins: list) -> "tuple[np.ndarray, list]":
        """Per agent, the index of its ``command_batch`` group (−1: no batch entry point); recomputed only
        when the plug-in instances change (their settings are compared by repr, which is slow)."""
        cached = self._group_cache.get(role)  # holds the instances: their ids cannot be reused meanwhile
        if cached is not None and len(cached[0]) == len(plugins) and all(map(operator.is_, cached[0], plugins)):
            return cached[1], cached[2]
        keys: dict[tuple, int] = {}
        gid = np.full(len(plugins), -1, dtype=np.int64)
        for i, plug in enumerate(plugins):
            if hasattr(plug, "command_batch"):
                gid[i] = keys.setdefault((names[i], type(plug), _settings_key(plug)), len(keys))
        self._group_cache[role] = (tuple(plugins), gid, list(keys))
        return gid, list(keys)

    def call_controller(self, role: str, name: str, controller, view) -> np.ndarray:
        """One timed, checked call of a plug-in's ``command``."""
        t0 = _time.perf_counter()
        c = controller.command(view)
        acc = self.controller_time[role]
        acc[0] += _time.perf_counter() - t0
        acc[1] += 1
        return checked_command(name, c)

    def call_controller_batch(self, role: str, name: str, controller, views) -> np.ndarray:
        """One timed, checked call of a plug-in's ``command_batch`` for several agents: (M, 4)."""
        t0 = _time.perf_counter()
        c = controller.command_batch(views)
        acc = self.controller_time[role]
        acc[0] += _time.perf_counter() - t0
        acc[1] += len(views)
        return checked_commands(name, c, len(views))

    # ------------------------------------------------------------------ kinematics and safety
    def _move(self, cmd: np.ndarray) -> None:
        st = self.state
        cmd = saturate(cmd, self.u_max, self.yaw_rate_max)
        st.energy += np.abs(cmd) @ self._gamma * self.dt  # eq. 49 integrand
        dist = self.scenario.disturbances
        if dist.noise.on:  # issue 17: the vehicle does not follow the command exactly
            cmd = cmd + DIST.actuation_noise(dist.noise, self._limits, self._dist_rng["noise"])
        vel = world_velocity(cmd, st.roll, st.pitch, st.yaw)
        if dist.gust.on:
            st.gust[:] = DIST.gust_step(dist.gust, st.gust, self.u_max, self.dt, self._dist_rng["gust"])
            vel += st.gust
        vel[~st.airborne] = 0.0
        new = self._safe_positions(st.position + vel * self.dt)
        rates = euler_rates(cmd[:, 3], st.roll, st.pitch)
        st.roll[:] = st.roll + rates[:, 0] * self.dt
        st.pitch[:] = st.pitch + rates[:, 1] * self.dt
        st.yaw[:] = wrap_angle(st.yaw + np.where(st.airborne, rates[:, 2], 0.0) * self.dt)
        st.position[:] = new

    def _safe_positions(self, new: np.ndarray) -> np.ndarray:
        """Keep agents in the domain and apart: a discrete-time guard on top of the paper's laws.

        Positions are projected into the domain; a pair that would end closer than r_i + r_j
        keeps its previous (safe) positions for this step. Counted as safety interventions.
        """
        st = self.state
        pos, body = st.position, self.body
        new = np.where(st.airborne[:, None], self.domain.clamp(new, 0.0), pos)
        air = np.flatnonzero(st.airborne)
        if len(air) < 2:
            return new
        d_new = pair_distances(new)
        d = d_new[np.ix_(air, air)]
        np.fill_diagonal(d, np.inf)
        if np.all(d > body[air, None] + body[None, air]):
            self._distances = (new, d_new)  # the positions of the next step, unless a protocol event moves one
            return new  # the usual case: nobody too close
        # Only pairs that can come closer than r_i + r_j while each agent stays within its step of its
        # old position can ever fail the test below; the others are skipped, with the same result.
        reach = np.linalg.norm(new - pos, axis=1)
        d0 = self._pair_distances()[np.ix_(air, air)]
        cand = np.triu(d0 - reach[air, None] - reach[None, air] <= body[air, None] + body[None, air], 1)
        pairs = [(int(air[a]), int(air[b])) for a, b in zip(*np.nonzero(cand))]
        for attempt in range(len(air) + 2):
            bad = False
            for i, j in pairs:
                if np.linalg.norm(new[i] - new[j]) > body[i] + body[j]:
                    continue
                bad = True
                if attempt == 0:
                    # remove each agent's approach component toward the other; sliding past is allowed
                    n = pos[i] - pos[j]
                    n /= max(np.linalg.norm(n), 1e-12)
                    for k, sgn in ((i, -1.0), (j, 1.0)):
                        step = new[k] - pos[k]
                        approach = float(step @ (sgn * n))
                        if approach > 0:
                            new[k] = pos[k] + step - approach * sgn * n
                else:
                    new[i], new[j] = pos[i], pos[j]
            if not bad:
                break
            self.safety_interventions += 1
        return new

    # ------------------------------------------------------------------ disturbances (issue 17)
    def _disturb(self) -> bool:
        """This step's agent losses and dropout onsets (before the protocol); True when an agent was lost."""
        st, d, t, rng = self.state, self.scenario.disturbances, self.time, self._dist_rng
        lost_any = False
        if d.loss.on:
            due = set(DIST.scheduled_losses(d.loss, t, self.dt))
            due |= set(np.flatnonzero(DIST.random_losses(d.loss, st.airborne & ~st.lost, self.dt, rng["loss"])).tolist())
            limit = d.loss_limit(st.n)
            for i in sorted(due):
                if st.lost[i] or len(self.team.losses) >= limit:
                    continue
                self._lose(int(i), t)
                lost_any = True
        if d.dropout.on:
            until, start = DIST.dropout_step(d.dropout, st.sensor_off_until, st.airborne, t, self.dt, rng["dropout"])
            st.sensor_off_until[:] = until
            for i in np.flatnonzero(start):
                self.disturbance_log["dropouts"].append({"agent": int(i), "start": t, "end": float(until[i])})
        return lost_any

    def _lose(self, i: int, t: float) -> None:
        st = self.state
        if self.protocol is not None:
            self.protocol.lose(st, self.team, i, t)
            return
        self.team.losses.append({"agent": i, "time": t, "airborne": bool(st.airborne[i]), "mode": "local",
                                 "position": [float(x) for x in st.position[i]], "voltage": None,
                                 "agents_left": int(np.count_nonzero(~st.lost)) - 1})
        st.lost[i] = True
        st.airborne[i] = False
        st.mode[i] = int(Mode.GROUND)

    def _note_repartition(self) -> None:
        """The partition of this step is the first without the agents lost now: record when, and the shells."""
        st = self.state
        air = np.flatnonzero(st.airborne)
        self.disturbance_log["repartitions"].append({
            "time": self.time, "after_loss_of": [int(d["agent"]) for d in self.team.losses if d["time"] == self.time],
            "airborne": air.tolist(), "shells": [[float(a), float(b)] for a, b in st.shell[air]]})

    def _check_state(self, step: int | None = None) -> None:
        st = self.state
        for name, arr in (("position", st.position), ("yaw", st.yaw)):
            bad = ~np.all(np.isfinite(arr.reshape(st.n, -1)), axis=1)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise SimulationError(f"non-finite {name} for agent {i} in mode {Mode(int(st.mode[i])).name} "
                                      f"at step {self.steps if step is None else step} (t = {self.time:.3f} s)")

    def _track_distances(self) -> None:
        """Minimum pair distance and collision onsets (pairs newly closer than r_i + r_j), airborne pairs only."""
        st = self.state
        pairs = self._upper & st.airborne[:, None] & st.airborne[None, :]
        if not pairs.any():
            self._in_collision[:] = False
            return
        d = self._pair_distances()
        self.min_pair_distance = min(self.min_pair_distance, float(d[pairs].min()))
        now = pairs & (d < self._safe_pair)
        self.collisions += int(np.count_nonzero(now & ~self._in_collision))
        self._in_collision = now

    def _snapshot(self) -> None:
        """Keep the y = 0 cross-section of Q (for Fig. 20 and the animation)."""
        self.snapshots.append((self.time, self.field.to_numpy()[:, self._slice_j, :].astype(np.float32)))
        self._next_snapshot = self.time + self.scenario.snapshot_every - 1e-9

    def _log(self) -> None:
        st = self.state
        self.series.append(self.time, self.E, self.covered_fraction, self.error_reduction,
                           st.position, st.yaw, st.mode, st.voltage)
        self._next_log = self.time + self.scenario.log_every - 1e-9

    # ------------------------------------------------------------------ checkpoints
    _STATE = ("time", "steps", "E", "covered", "min_pair_distance", "collisions", "_in_collision",
              "safety_interventions", "footprint_voxels", "series", "_next_log", "_time_to", "wall_seconds",
              "kernel_seconds", "local_laws", "trackers", "controller_time", "snapshots", "_next_snapshot",
              "disturbance_log")

    def state_dict(self) -> dict:
        """Everything needed to continue this run exactly: field, agents, protocol, metrics, RNG."""
        st = {name: copy.deepcopy(getattr(self, name)) for name in self._STATE}
        st["agents"] = self.state.arrays()
        st["team"] = self.team.to_dict()
        st["Q"] = self.field.to_numpy()
        st["rng"] = self.rng.bit_generator.state
        st["disturbance_rng"] = {k: g.bit_generator.state for k, g in self._dist_rng.items()}
        return st

    def set_state(self, st: dict) -> None:
        """Restore a state produced by :meth:`state_dict` on a simulation of the same scenario."""
        for name in self._STATE:
            setattr(self, name, copy.deepcopy(st[name]))
        self.state.load(st["agents"])
        self.team.load(st["team"])
        self.field.load(st["Q"])
        self.rng.bit_generator.state = st["rng"]
        for k, g in self._dist_rng.items():
            g.bit_generator.state = st["disturbance_rng"][k]

    def checkpoint(self, path: str | Path) -> Path:
        """Write the state atomically (temp file, fsync, rename) in the code-free format of :mod:`.checkpoint`."""
        from .checkpoint import scenario_digest, write_checkpoint

        return write_checkpoint(path, self.state_dict(), scenario_digest(self.scenario))

    def restore(self, path: str | Path) -> None:
        """Continue from a checkpoint written by :meth:`checkpoint` for this scenario (else CheckpointError)."""
        from .checkpoint import CheckpointError, read_checkpoint, scenario_digest

        st = read_checkpoint(path, scenario_digest(self.scenario))
        try:
            self.set_state(st)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            raise CheckpointError(f"{path}: the state does not fit this simulation: {type(exc).__name__}: {exc}") from None

    # ------------------------------------------------------------------ results
    @property
    def safe_distance(self) -> float:
        """Smallest r_i + r_j over agent pairs."""
        b = np.sort(self.body)
        return float(b[0] + b[1]) if len(b) > 1 else float("nan")

    def summary(self) -> dict:
        return {
            "scenario": self.scenario.name,
            "covered_fraction": self.covered_fraction,
            "error_reduction": self.error_reduction,
            "coverage_error": self.E,
            "coverage_error_initial": self.E0,
            "time_to": {k: dict(v) for k, v in self._time_to.items()},
            "min_pair_distance": None if math.isinf(self.min_pair_distance) else self.min_pair_distance,
            "safe_distance": self.safe_distance,
            "collisions": self.collisions,
            "safety_interventions": self.safety_interventions,
            "energy_used": float(self.energy.sum()),
            "energy_used_per_agent": [float(e) for e in self.energy],
            "steps": self.steps,
            "dt": self.dt,
            "sim_seconds": self.time,
            "wall_seconds": self.wall_seconds,
            "real_time_factor": self.time / self.wall_seconds if self.wall_seconds > 0 else None,
            "wall_breakdown": self._wall_breakdown(),
            "footprint_voxels": self.footprint_voxels,
            "arch": self.arch,
            "n_agents": self.scenario.n_agents,
            "domain_voxels": self.n_domain,
            "grid_shape": list(self.grid.shape),
            "seed": self.scenario.seed,
            "protocol": self.scenario.protocol,
            "controllers": self._controller_summary(),
        } | self._hybrid_summary() | self._disturbance_summary()

    def _disturbance_summary(self) -> dict:
        """Issue 17: what the disturbances did (only when the scenario has any: undisturbed summaries are as before)."""
        d = self.scenario.disturbances
        if not d.on:
            return {}
        log = self.disturbance_log
        drops = log["dropouts"]
        deps = self.team.deployments
        lifes = [r["lifespan"] for r in deps]
        return {"disturbances": {
            "sources": [name for name in DIST.SUBSECTIONS if getattr(d, name).on],
            "losses": self.team.losses,
            "agents_lost": len(self.team.losses),
            "repartitions": log["repartitions"],
            "dropout_intervals": len(drops),
            "dropout_seconds": float(sum(min(r["end"], self.time) - r["start"] for r in drops)),
            "dropouts": drops,
            "lifespans": lifes,
            "strandings": len(self.team.strandings),
            "collisions": self.collisions,
            "safety_interventions": self.safety_interventions,
            "min_pair_distance": None if math.isinf(self.min_pair_distance) else self.min_pair_distance,
        }}

    def _wall_breakdown(self) -> dict:
        """Where the stepping time went: the footprint kernel, the plug-ins, and the rest (Python)."""
        ctl = sum(total for total, _ in self.controller_time.values())
        wall = self.wall_seconds
        rest = max(0.0, wall - self.kernel_seconds - ctl)
        return {"kernel_seconds": self.kernel_seconds, "controller_seconds": ctl, "other_seconds": rest,
                "python_share": (wall - self.kernel_seconds) / wall if wall > 0 else None,
                "ms_per_step": 1e3 * wall / self.steps if self.steps else None}

    def _controller_summary(self) -> dict:
        """Names, call counts and mean times per role, plus the counters plug-ins report (``counters()``)."""
        out = {"local": sorted(set(self._law_names))}
        for role, (total, calls) in self.controller_time.items():
            out[f"{role}_mean_ms"] = 1e3 * total / calls if calls else None
            out[f"{role}_calls"] = calls
        if self.protocol is not None:
            out["tracker"] = sorted(set(self._tracker_names))
        for plug in (*self.local_laws, *self.trackers):
            counters = getattr(plug, "counters", None)
            for key, val in (counters() if callable(counters) else {}).items():
                out[key] = out.get(key, 0) + val
        return out

    def _hybrid_summary(self) -> dict:
        if self.protocol is None:
            return {}
        out = self.protocol.summary(self.state, self.team)
        b = self.bound
        out["team_size_bound"] = {"n_max": b.n_max, "f": b.f, "feasible": b.feasible, "message": b.message}
        out["allow_unsafe"] = self.allow_unsafe
        if not b.feasible:
            out["unsafe"] = f"run with --allow-unsafe: {b.message}"
        return out

    def result(self, complete: bool = True) -> RunResult:
        if self.series.t[-1] < self.time - 1e-9:
            self._log()
        summary = self.summary()
        summary["complete"] = complete
        return RunResult(self.scenario, summary, self.series, self.coverage, self.grid, self.snapshots,
                         self._slice_j)


def pair_distances(p: np.ndarray) -> np.ndarray:
    """(N, N) Euclidean distances, bitwise as ``np.linalg.norm(p[:, None] - p[None], axis=-1)``, without the
    (N, N, 3) temporary."""
    dx = p[:, None, 0] - p[None, :, 0]
    dy = p[:, None, 1] - p[None, :, 1]
    dz = p[:, None, 2] - p[None, :, 2]
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def _ro(a) -> np.ndarray:
    """A read-only copy for a plug-in's view."""
    a = np.array(a)
    a.setflags(write=False)
    return a


def _take(views, ks: np.ndarray):
    """The sub-batch of ``views`` (LocalViews or TrackerViews) for the rows ``ks``."""
    if isinstance(views, TrackerViews):
        sub = [views[int(k)] for k in ks]
        return TrackerViews.of(sub)
    return LocalViews(agent=views.agent[ks], time=views.time, position=_ro(views.position[ks]),
                      yaw=_ro(views.yaw[ks]), a=_ro(views.a[ks]), e_hat=_ro(views.e_hat[ks]),
                      e_hat_aug=_ro(views.e_hat_aug[ks]), positions=views.positions, voltages=views.voltages,
                      specs=views.specs)


def _settings_key(plugin) -> str:
    """Plug-ins of one class whose attributes print the same are one batch group."""
    try:
        return repr(sorted(vars(plugin).items()))
    except TypeError:  # no __dict__ (slots): one group per instance
        return str(id(plugin))


# ----------------------------------------------------------------------------- kernel I/O (named columns)
K_AGENT_DTYPE = getattr(K, "AGENT_DTYPE", None) or np.dtype([
    ("position", np.float64, (3,)), ("yaw", np.float64), ("pitch", np.float64), ("sensing_range", np.float64),
    ("half_angle", np.float64), ("mu", np.float64), ("body_radius", np.float64), ("shell_inner", np.float64),
    ("shell_outer", np.float64)])
K_FOOTPRINT_DTYPE = getattr(K, "FOOTPRINT_DTYPE", None) or np.dtype([
    ("e_hat", np.float64), ("e_hat_aug", np.float64), ("a0", np.float64), ("a_position", np.float64, (3,)),
    ("a_yaw", np.float64), ("a_pitch", np.float64), ("n_footprint", np.float64), ("delta_E", np.float64),
    ("delta_covered", np.float64)])


def _footprint_step(field, agents: np.ndarray, active: np.ndarray, neighbours: np.ndarray, dt: float) -> np.ndarray:
    if hasattr(K, "AGENT_DTYPE"):
        return field.footprint_step(agents, active, neighbours, dt)
    out = field.footprint_step(agents.view(np.float64).reshape(len(agents), -1), active, neighbours, dt)
    return np.ascontiguousarray(out).view(K_FOOTPRINT_DTYPE).reshape(len(agents))
