"""The paper's energy-aware hybrid protocol (appendix 6.1) as functions of the team's state.

:class:`HybridProtocol` holds only what is fixed for a run (the scenario, the domain, the battery
curve, the schedule, caches derived from the grid); the state lives in an
:class:`~taichi_cov.protocol.state.AgentState` and a :class:`~taichi_cov.protocol.state.TeamState` that the caller
owns and passes in. Each stage updates those arrays and returns what the step loop needs:

* :meth:`before_kernel` — landings at cutoff, take-offs from the schedule (Remark 3 / Theorem 3),
  battery voltages (§2.2) and the energy-aware partition (eq. 27–38) that sets every shell; its three
  parts :meth:`flight_events`, :meth:`voltages` and :meth:`partition` are what the simulation calls (a
  batch of simulations evaluates every battery's voltage at once between them);
* :meth:`plan_commands` — the twelve guards for the whole team in one pass, mode entries
  (waypoint planning, eq. 48–51, Fig. 6) and which agent needs which controller with which target;
* :meth:`watchdog` — the deadlock re-plan (§3.2), after the commands;
* :meth:`after_move` — Γ_i (eq. 49), the scan's swept yaw, mode times.

The math lives in battery, deployment, partition, automaton, waypoints and geometry; the
controllers are called by the step loop, never from here.

One module (over 500 lines) because it is the automaton's one owner of order: guards, entries,
planning, take-offs and landings happen in the paper's order within a step, and that order is read here.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import numpy as np

from geometry.cubes import CubeGrid
from geometry.shells import domain_radius, shell_norm
from geometry.subwaypoints import sub_waypoints

from .automaton import (MODE_NAMES, TWO_PI, Guards, GuardInput, Mode, N_MODES, next_modes, scan_counters_after,
                        watchdog_update)
from .battery import battery_curve
from .deployment import retime_after_losses, schedule_for
from .disturbances import sortie_lifespan
from ..model.kinematics import wrap_angle
from .partition import shell_bounds, shell_bounds_batch
from .right_of_way import give_way
from .planning import (CubeBoxes, CubeSums, PlanCache, ShellBlocks, arrival_points, arrival_voxels, augmented, in_balls,
                       sums_from_kernel)
from .planning import cube_sums as planning_sums
from ..model.reference import Sensor
from geometry import portable as pm
from .state import AgentState, TeamState
from ..model.waypoints import (ArrivalProblem, actuation_increments, arrival_yaw, arrival_yaws, choose_waypoint,
                               transfer_yaws)

#: per mode code: does an agent in it fly to a target with the tracker (ζ1, ζ2, ζ3)?
_TRACKING = np.isin(np.arange(N_MODES), (int(Mode.GLOBAL), int(Mode.TRANSFER), int(Mode.SCAN_MOVE)))
#: per mode code: does an agent in it hold a waypoint cube (ζ1, ζ3, ζ4)?
_WAYPOINT_MODES = np.isin(np.arange(N_MODES), (int(Mode.GLOBAL), int(Mode.SCAN_MOVE), int(Mode.SCAN_YAW)))


@dataclass(frozen=True)
class CommandPlan:
    """Who needs which command this step: local-law agents, tracker agents with their targets, fixed ones."""

    local: np.ndarray  #: (L,) agents in local coverage (ζ0)
    track: np.ndarray  #: (M,) agents in global coverage, transfer or scan-move (ζ1, ζ2, ζ3)
    target: np.ndarray  #: (M, 3) their targets p_*
    target_yaw: np.ndarray  #: (M,) Ψ_* (0 where not steering)
    steer: np.ndarray  #: (M,) bool: steer the yaw (False in ζ3: s = 0)
    fixed: np.ndarray  #: (K,) agents with a fixed command (ζ4: yaw sweep)
    fixed_command: np.ndarray  #: (K, 4)


#: CommandPlan's fields after ``local`` when no agent tracks a target or sweeps (read-only empty arrays)
_NO_TRACK = tuple(np.zeros(shape, dtype=dt) for shape, dt in
                  (((0,), np.int64), ((0, 3), np.float64), ((0,), np.float64), ((0,), bool), ((0,), np.int64),
                   ((0, 4), np.float64)))
for _a in _NO_TRACK:
    _a.setflags(write=False)


class HybridProtocol:
    """Batteries, schedule, partition and the automaton of a team (the fixed part; see the module doc)."""

    def __init__(self, scenario, domain, grid, geodesic=None) -> None:
        sc = self.scenario = scenario
        self.domain = domain
        self.grid = grid
        #: the domain's distance rho(p) (issue 23): the shell norm, or g of a geometry.geodesic.GeodesicField
        self.geodesic = geodesic
        self._rho = functools.partial(shell_norm, domain) if geodesic is None else geodesic
        n = sc.n_agents
        self.curve = battery_curve(sc)
        self.guards = Guards(eps1=sc.automaton.eps1, eps2=sc.automaton.eps2, eps3=sc.automaton.eps3)
        self.R_D = domain_radius(domain) if geodesic is None else geodesic.R_D
        self._volume = None if geodesic is None else geodesic.volume_map()  # equal-volume shells of g
        # with agent loss the schedule may be re-timed (issue 17): one T* more of sorties to draw on
        horizon = sc.t_final + (sc.battery.t_star if sc.disturbances.loss.on else 0.0)
        self.sorties = [[s for s in schedule_for(sc, horizon) if s.agent == i] for i in range(n)]
        most = max((len(q) for q in self.sorties), default=0)
        #: (N, sorties + 1) take-off times, +inf past an agent's last sortie
        self.takeoffs = np.full((n, most + 1), np.inf)
        for i, q in enumerate(self.sorties):
            self.takeoffs[i, :len(q)] = [s.takeoff for s in q]
        self._nominal = np.full_like(self.takeoffs, np.inf)  # virtual points and waits, for re-timing
        self._waiting = np.zeros_like(self.takeoffs)
        for i, q in enumerate(self.sorties):
            self._nominal[i, :len(q)] = [s.nominal for s in q]
            self._waiting[i, :len(q)] = [s.takeoff - s.nominal for s in q]
        self._base_takeoffs = self.takeoffs.copy()
        self._schedule_key: tuple = ()  # the losses self.takeoffs was re-timed for
        specs = sc.agents
        self.body = np.array([a.body_radius for a in specs], dtype=np.float64)
        self.R = np.array([a.sensing_range for a in specs], dtype=np.float64)
        self.u_max = np.array([a.u_max for a in specs], dtype=np.float64)
        self.gamma = np.asarray(sc.global_mode.gamma, dtype=np.float64)
        self._cubes: dict[float, CubeGrid] = {}
        #: |ρ(p) − ρ(q)| <= L |p − q| for the shell norm (1 for Euclidean; the largest axis scale for the ∞-norm)
        # (g is not Lipschitz in the straight distance across a wall: no ball is pruned)
        self._rho_lipschitz = float(max(1.0, *(shell_norm(domain, np.eye(3))))) if geodesic is None else math.inf
        self._blocks = None  # planning.ShellBlocks, built at the first NumPy plan
        self._boxes: dict[float, CubeBoxes] = {}
        #: the per-cube sums kernel on the coverage field (:meth:`use_field`); None: NumPy by block
        self._kernel = None
        self._ids = np.arange(n)  # agent ids (stage_guard_inputs)
        #: the plans' parts that do not read Q, by their inputs (deviation 124); a batch of one layout may share one
        self.plan_cache = PlanCache()

    def reset(self, st: AgentState) -> None:
        """The protocol's initial state: every agent on the pad at O with a fresh pack."""
        st.airborne[:] = False
        st.mode[:] = int(Mode.GROUND)
        st.position[:] = 0.0
        st.voltage[:] = self.scenario.battery.v0

    # ------------------------------------------------------------------ before the kernel
    def before_kernel(self, st: AgentState, team: TeamState, t: float) -> None:
        """Landings at cutoff, take-offs from the schedule, voltages and the partition at time t."""
        self.flight_events(st, team, t)
        self.voltages(st, t)
        self.partition(st, team, t)

    def voltages(self, st: AgentState, t: float) -> None:
        """The airborne batteries' voltages at time t (the curve is element-wise in (tau, lifespan): a batch of
        simulations may evaluate theirs at once, :func:`taichi_cov.step.teams.step_teams`)."""
        air = st.airborne.nonzero()[0]
        if len(air):
            st.voltage[air] = self.curve.voltage(t - st.t_deploy[air], st.lifespan[air])

    def flight_events(self, st: AgentState, team: TeamState, t: float) -> None:
        """Landings at cutoff and take-offs from the schedule at time t (the first part of :meth:`before_kernel`;
        a batch of simulations evaluates the voltages of all of them at once, then partitions each)."""
        self._sync_schedule(team)
        for i in (st.airborne & (t + 1e-9 >= st.t_deploy + st.lifespan)).nonzero()[0]:
            self._land(st, team, int(i), t)
        nxt = self.takeoffs[np.arange(st.n), np.minimum(st.next_sortie, self.takeoffs.shape[1] - 1)]
        for i in (~st.airborne & ~st.stranded & ~st.lost & (t + 1e-9 >= nxt)).nonzero()[0]:
            pad = self._pad(st, int(i))
            if pad is not None:
                self._take_off(st, team, int(i), t, pad)

    def _pad(self, st: AgentState, i: int) -> np.ndarray | None:
        """Where agent i hovers after take-off: the lowest point above O clear of every airborne agent.

        None when the whole column above O is occupied (the take-off then waits).
        """
        air = st.airborne.nonzero()[0]
        r = float(self.body[i])
        z = r
        while True:
            p = np.array([0.0, 0.0, z])
            if not self.domain.contains(p[None, :])[0]:
                return None
            if len(air) == 0 or np.all(np.linalg.norm(st.position[air] - p, axis=1) > self.body[air] + r + 1e-6):
                return p
            z += r

    def _take_off(self, st: AgentState, team: TeamState, i: int, t: float, pad: np.ndarray) -> None:
        s = self.sorties[i][int(st.next_sortie[i])]
        st.next_sortie[i] += 1
        sc = self.scenario
        spread = sc.disturbances.battery
        life = sortie_lifespan(spread, sc.seed, i, s.sortie, s.lifespan, sc.battery.t_star) if spread.on else s.lifespan
        st.t_deploy[i], st.lifespan[i] = t, life
        st.airborne[i] = True
        st.position[i] = pad
        st.yaw[i] = 0.0
        st.mode[i] = int(Mode.LOCAL)
        st.gamma_acc[i] = 0.0
        rec = {"agent": i, "sortie": s.sortie, "battery": s.battery_index, "virtual": s.nominal,
               "nominal_takeoff": s.takeoff, "takeoff": t, "nominal_cutoff": s.cutoff,
               "lifespan": life, "landing": None}
        if spread.on:
            rec["nominal_lifespan"] = s.lifespan
        if team.losses:
            rec["retimed_takeoff"] = float(self.takeoffs[i, int(st.next_sortie[i]) - 1])
        team.deployments.append(rec)

    # ------------------------------------------------------------------ agent loss (issue 17)
    def lose(self, st: AgentState, team: TeamState, i: int, t: float) -> dict:
        """Agent i is lost at time t (radio loss): out for good; the schedule is re-timed for the others.

        Returns the loss record (also kept in ``team.losses``): where and in which mode it was lost,
        and Theorem 4 (eq. 40) re-checked for the agents left.
        """
        from ..model.bounds import check_team_size

        was_air = bool(st.airborne[i])
        rec = {"agent": i, "time": t, "airborne": was_air, "mode": MODE_NAMES[int(st.mode[i])].lower(),
               "position": [float(x) for x in st.position[i]],
               "voltage": float(st.voltage[i]) if was_air else None,
               "next_sortie": [int(k) for k in st.next_sortie]}
        if was_air:
            for d in reversed(team.deployments):
                if d["agent"] == i and d["landing"] is None:
                    d["landing"] = t
                    d["landed_at_O"] = False
                    d["lost"] = True
                    break
        st.lost[i] = True
        st.airborne[i] = False
        st.mode[i] = int(Mode.GROUND)
        st.t_deploy[i] = st.lifespan[i] = np.nan
        left = int(np.count_nonzero(~st.lost & ~st.stranded))
        rec["agents_left"] = left
        if left:
            b = check_team_size(left, float(self.u_max[~st.lost].min()), self.scenario.battery.t_star, self.R_D)
            rec["theorem4"] = {"n": left, "n_max": b.n_max, "feasible": b.feasible}
            rec["schedule_period"] = self.scenario.battery.t_star / int(np.count_nonzero(~st.lost))
        team.losses.append(rec)
        self._sync_schedule(team)
        return rec

    def _sync_schedule(self, team: TeamState) -> None:
        """``self.takeoffs`` re-timed for ``team.losses`` (a pure function of them: checkpoints need nothing more)."""
        key = tuple((d["agent"], d["time"]) for d in team.losses)
        if key == self._schedule_key:
            return
        self._schedule_key = key
        if not key:
            self.takeoffs = self._base_takeoffs.copy()
            return
        self.takeoffs = retime_after_losses(self._nominal, self._waiting, team.losses, self.scenario.battery.t_star)

    def _land(self, st: AgentState, team: TeamState, i: int, t: float) -> None:
        dist = pm.norm3(st.position[i])  # no BLAS: the same bits everywhere (issue 34)
        volts = float(self.curve.voltage(np.asarray(t, dtype=np.float64) - st.t_deploy[i], float(st.lifespan[i])))
        rec = {"agent": i, "time": t, "distance_from_O": dist, "voltage": volts}
        home = dist <= self.guards.eps2
        if home:
            team.landings.append(rec)
            st.position[i] = 0.0
        else:
            team.strandings.append(rec)
            st.stranded[i] = True
        for d in reversed(team.deployments):
            if d["agent"] == i and d["landing"] is None:
                d["landing"] = t
                d["landed_at_O"] = home
                break
        st.t_deploy[i] = st.lifespan[i] = np.nan
        st.airborne[i] = False
        st.mode[i] = int(Mode.GROUND)
        st.voltage[i] = self.scenario.battery.v0  # Assumption 2: swapped while waiting

    def partition(self, st: AgentState, team: TeamState, t: float) -> None:
        """The subdomains from the voltages at time t (the last part of :meth:`before_kernel`)."""
        sc = self.scenario
        st.shell[:] = 0.0  # grounded: no subdomain
        team.outer_agent = -1
        b = shell_bounds(st.voltage, st.airborne, sc.battery.v_cutoff, sc.automaton.kappa, self.R_D,
                         grounded="release", volume=self._volume)
        if b.i_cr is None:
            return
        air = st.airborne
        st.shell[air, 0] = b.inner[air]
        st.shell[air, 1] = b.outer[air]
        st.shell[b.i_cr, 0] = -1.0
        if b.outer_agent is not None:
            team.outer_agent = b.outer_agent
            st.shell[b.outer_agent, 1] = 1e30  # the paper's i = 1 patrols up to ∂D
        if b.n_air == 1:
            self._lone_flier(st, team, t, b.i_cr)

    def _lone_flier(self, st: AgentState, team: TeamState, t: float, i: int) -> None:
        """A lone flier ``i`` patrols all of D while it still has time to fly home from anywhere
        (README: "Lone agent"); then it becomes i_cr and retracts by eq. 30."""
        sc = self.scenario
        remaining = (st.t_deploy[i] + st.lifespan[i]) - t
        home = 1.5 * self.R_D / float(self.u_max[i]) + sc.battery.t_star / sc.n_agents
        if remaining > home:
            st.shell[i] = [-1.0, 1e30]
            team.outer_agent = i
            team.lone_override += 1

    def partition_key(self) -> "tuple | None":
        """What teams must share for :func:`partition_teams` to partition them in one call; None: this team
        partitions alone (a geodesic ρ: its volume map)."""
        if self.geodesic is not None:
            return None
        return (self.scenario.battery.v_cutoff, self.scenario.automaton.kappa, self.R_D, self.scenario.n_agents)

    def sync_schedule(self, team: TeamState) -> np.ndarray:
        """The take-off times re-timed for ``team.losses`` (what :meth:`flight_events` reads), (N, sorties + 1)."""
        self._sync_schedule(team)
        return self.takeoffs

    # ------------------------------------------------------------------ after the kernel
    def guard_input(self, st: AgentState, team: TeamState, e_hat_aug: np.ndarray, agents: np.ndarray) -> GuardInput:
        """What the guards of ``agents`` read now, as arrays (appendix 6.1); ``e_hat_aug`` is theirs."""
        p = st.position[agents]
        mode = st.mode[agents]
        is_outer = agents == team.outer_agent
        in_sub = is_outer | (self._rho(p) <= st.shell[agents, 1])  # the one-sided domain condition
        dist = np.full(len(agents), np.inf)
        g = mode == int(Mode.GLOBAL)
        if g.any():
            dist[g] = np.sqrt(np.sum((p[g] - st.target[agents[g]]) ** 2, axis=1))
        sc = ((mode == int(Mode.SCAN_MOVE)) | (mode == int(Mode.SCAN_YAW))) & st.has_subwaypoints[agents]
        if sc.any():
            j = agents[sc]
            k = np.minimum(st.wp_index[j], st.subwaypoints.shape[1]) - 1
            dist[sc] = np.sqrt(np.sum((p[sc] - st.subwaypoints[j, k]) ** 2, axis=1))
        return GuardInput(e_hat=e_hat_aug, in_subdomain=in_sub, dist_to_target=dist,
                          yaw_error=wrap_angle(st.yaw[agents] - st.target_yaw[agents]), wp_index=st.wp_index[agents],
                          yaw_swept=st.yaw_swept[agents], is_outer_agent=is_outer)

    def stage_guard_inputs(self, st: AgentState, team: TeamState, stage: np.ndarray) -> bool:
        """Write what :meth:`guard_input` reads into the footprint kernel's epilogue inputs (``stage``, an (N,)
        STAGE_IN_DTYPE view: :attr:`CoverageField.stage_inputs`), whose guards then propose every agent's next
        mode. False (nothing written) with a geodesic ρ: the kernel's ρ is the shell norm, so the guards stay here."""
        if self.geodesic is not None:
            return False
        ids = self._ids
        stage["airborne"] = st.airborne
        stage["mode"] = st.mode
        stage["outer_agent"] = ids == team.outer_agent
        stage["target"] = st.target
        stage["subwaypoint"] = st.subwaypoints[ids, np.minimum(st.wp_index, st.subwaypoints.shape[1]) - 1]
        stage["has_subwaypoints"] = st.has_subwaypoints
        stage["target_yaw"] = st.target_yaw
        stage["wp_index"] = st.wp_index
        stage["yaw_swept"] = st.yaw_swept
        g = self.guards
        stage["thresholds"] = (g.eps1, g.eps2, g.eps3, TWO_PI - g.dpsi)
        return True

    def plan_commands(self, st: AgentState, team: TeamState, e_hat_aug: np.ndarray, read_q,
                      proposed: "np.ndarray | None" = None) -> CommandPlan:
        """Take the guards' edges for every airborne agent, then say which command each needs.

        ``e_hat_aug`` is ê_i on Q̂_i (eq. 12) for every agent, ``read_q(ijk)`` reads Q at voxels. ``proposed``
        (N,): the mode the footprint kernel's guards gave each agent from the inputs :meth:`stage_guard_inputs`
        wrote (the same as :func:`next_modes` on :meth:`guard_input`; −1 where it refused them); None: the guards
        run here. Every guard reads the state before any entry; the entries are then applied in agent order,
        so a plan sees the entries of lower ids.
        """
        yaws: list = []
        self.enter_modes(st, team, e_hat_aug, read_q, proposed, yaws)
        settle_arrival_yaws(yaws)
        return self.command_plan(st)

    def enter_modes(self, st: AgentState, team: TeamState, e_hat_aug: np.ndarray, read_q,
                    proposed: "np.ndarray | None" = None, yaws: "list | None" = None) -> None:
        """The first half of :meth:`plan_commands`: the guards' edges and the mode entries in agent order. With
        ``yaws`` (a list), the entries' eq. 51 arrival yaws are not searched here but appended to it as
        requests, for :func:`settle_arrival_yaws` to search together with other teams' (deviation 140): no
        entry reads another's arrival yaw, so they may wait until every entry of the step is made."""
        self.apply_edges(st, team, self.mode_edges(st, team, e_hat_aug, proposed), read_q, yaws)

    def mode_edges(self, st: AgentState, team: TeamState, e_hat_aug: np.ndarray,
                   proposed: "np.ndarray | None" = None) -> "tuple[np.ndarray, np.ndarray, np.ndarray]":
        """This step's mode edges from the guards (every guard reads the state before any entry): the agents
        that change mode, in id order, their old and their new modes (see :meth:`plan_commands`)."""
        air = st.airborne.nonzero()[0]
        if not len(air):
            return air, air, air
        old = st.mode[air]
        new = None if proposed is None else proposed[air]
        if new is None or new.min() < 0:
            new = next_modes(old, self.guard_input(st, team, e_hat_aug[air], air), self.guards)
        k = (new != old).nonzero()[0]
        return air[k], old[k], new[k]

    def global_entries(self, edges: tuple) -> np.ndarray:
        """The agents of :meth:`mode_edges`' edges that enter global coverage (each plans a waypoint)."""
        return edges[0][edges[2] == int(Mode.GLOBAL)]

    def apply_edges(self, st: AgentState, team: TeamState, edges: tuple, read_q, yaws: "list | None" = None,
                    sums: "dict | None" = None) -> None:
        """The entries of :meth:`mode_edges`' edges in agent order (a plan sees the entries of lower ids).
        ``yaws``: as in :meth:`enter_modes`; ``sums``: agent -> its plan's :class:`CubeSums` computed
        beforehand (:func:`prefetch_cube_sums`, deviation 142: they read the shell, the other agents' balls and
        Q, which no entry changes), else computed by each plan."""
        for i, o, n in zip(edges[0].tolist(), edges[1].tolist(), edges[2].tolist()):
            self._enter(st, team, i, Mode(o), Mode(n), read_q, yaws, sums)

    def command_plan(self, st: AgentState) -> CommandPlan:
        """The second half of :meth:`plan_commands`, after the entries and their arrival yaws: which command
        each agent needs (local law, tracker with its target, fixed sweep)."""
        mode = np.where(st.airborne, st.mode, int(Mode.GROUND))
        local = (mode == int(Mode.LOCAL)).nonzero()[0]
        if len(local) + np.count_nonzero(mode == int(Mode.GROUND)) == st.n:  # nobody tracks or sweeps (common)
            return CommandPlan(local, *_NO_TRACK)
        fixed = (mode == int(Mode.SCAN_YAW)).nonzero()[0]
        fixed_cmd = np.zeros((len(fixed), 4))
        fixed_cmd[:, 3] = self.scenario.automaton.scan_yaw_rate
        track = _TRACKING[mode].nonzero()[0]
        target = st.target[track].copy()
        target_yaw = st.target_yaw[track].copy()
        steer = np.ones(len(track), dtype=bool)
        m = mode[track]
        tr = m == int(Mode.TRANSFER)
        if tr.any():  # eq. 57, p_* = O
            target[tr] = 0.0
            target_yaw[tr] = transfer_yaws(st.position[track[tr]])
        sm = m == int(Mode.SCAN_MOVE)
        if sm.any():
            j = track[sm]
            k = np.minimum(st.wp_index[j], st.subwaypoints.shape[1]) - 1
            target[sm] = st.subwaypoints[j, k]
            target_yaw[sm] = 0.0
            steer[sm] = False
        if self.geodesic is not None and len(track):  # issue 23: along the shortest path, the route smoothed
            target = self.geodesic.next_points(st.position[track], target, 0.0)
            # issue 34: of two flights meeting head-on, the lower right of way steps aside (deviation 98)
            target = give_way(self.geodesic, st, track, target, tr, self.body, self.R,
                              self.scenario.global_mode.r_z_fraction)
        return CommandPlan(local, track, target, target_yaw, steer, fixed, fixed_cmd)

    def _enter(self, st: AgentState, team: TeamState, i: int, old: Mode, new: Mode, read_q,
               yaws: "list | None" = None, sums: "dict | None" = None) -> None:
        st.wp_index[i], st.yaw_swept[i] = scan_counters_after(old, new, int(st.wp_index[i]), float(st.yaw_swept[i]))
        st.mode[i] = int(new)
        if new == Mode.GLOBAL:
            self._plan_global(st, team, i, read_q, yaws=yaws, sums=None if sums is None else sums.get(i))
        elif new == Mode.SCAN_MOVE and old == Mode.GLOBAL:
            spec = self.scenario.agents[i]
            pts = sub_waypoints(st.target[i], spec.sensing_range, spec.half_angle)
            st.subwaypoints[i] = self.domain.clamp(pts, float(self.body[i]))
            st.has_subwaypoints[i] = True

    def watchdog(self, st: AgentState, team: TeamState, t: float, read_q, yaws: "list | None" = None) -> bool:
        """The deadlock watchdog (§3.2): when every global-mode agent has halted, the local-mode agents
        switch to global coverage and the global-mode team is re-planned by priority (prioritised planning,
        Ma et al. 2016, on waypoint cubes): the lowest battery first, each agent offered only the cubes the
        agents before it left free; an agent that was already in global mode is not sent back to its cube.
        ``yaws``: as in :meth:`enter_modes` (the re-plans' arrival yaws as requests; None: searched here)."""
        a = self.scenario.automaton
        glob = (st.mode == int(Mode.GLOBAL)).nonzero()[0]
        fire, team.watchdog_since, team.watchdog_last_t = watchdog_update(
            team.watchdog_since, team.watchdog_last_t, t, st.last_speed[glob], a.watchdog_time, a.watchdog_speed)
        if fire:
            local: list = []
            team.watchdog_replans += 1
            for i in np.flatnonzero(st.airborne & (st.mode == int(Mode.LOCAL))):
                st.wp_index[i], st.yaw_swept[i] = scan_counters_after(Mode.LOCAL, Mode.GLOBAL, int(st.wp_index[i]),
                                                                      float(st.yaw_swept[i]))
                st.mode[i] = int(Mode.GLOBAL)
                st.cube[i] = -1
            team_ids = np.flatnonzero(st.airborne & (st.mode == int(Mode.GLOBAL)))
            old = st.cube[team_ids].copy()
            was_global = np.isin(team_ids, glob)
            st.cube[team_ids] = -1  # every claim is re-made, in priority order
            for k in np.lexsort((team_ids, st.voltage[team_ids])):
                i = int(team_ids[k])
                st.cube[i] = old[k] if was_global[k] else -1
                self._plan_global(st, team, i, read_q, exclude_current=bool(was_global[k]), yaws=local)
            if yaws is None:
                settle_arrival_yaws(local)
            else:
                yaws.extend(local)
        return fire

    # ------------------------------------------------------------------ global-coverage planning
    def _cube_grid(self, side: float) -> CubeGrid:
        if side not in self._cubes:
            self._cubes[side] = CubeGrid.build(self.grid, side)
        return self._cubes[side]

    def _shell_blocks(self) -> ShellBlocks:
        if self._blocks is None:
            self._blocks = ShellBlocks(self.grid, self.domain, geodesic=self.geodesic)
        return self._blocks

    def avoidance_balls(self, st: AgentState, i: int) -> "tuple[np.ndarray, np.ndarray]":
        """Centres (K, 3) and radii (K,) of the other airborne agents' avoidance balls (eq. 24, radius
        R_i + r_i + r_j) that can reach agent i's shell: ρ is L-Lipschitz in the Euclidean distance."""
        others = st.airborne.nonzero()[0]
        others = others[others != i]
        rb = self.R[i] + self.body[i] + self.body[others]
        rho_j = self._rho(st.position[others])  # (geodesic: L = inf, every ball is kept)
        slack = self._rho_lipschitz * rb * (1 + 1e-9) + 1e-9
        inner, outer = st.shell[i]
        reach = (rho_j - slack <= outer) & (rho_j + slack > inner)
        return st.position[others[reach]].copy(), rb[reach]

    def augmented_map(self, st: AgentState, i: int, read_q) -> "tuple[np.ndarray, np.ndarray]":
        """Q̂_i on agent i's shell: the shell's domain voxels ((M, 3) int32 indices, block after block)
        and Q there, raised to C* in the avoidance balls of the other airborne agents (eq. 24, radius
        R_i + r_i + r_j). Everywhere else Q̂_i ≥ C* (eq. 29, 38). O(shell voxels): planning itself
        reads per-cube sums (:meth:`cube_sums`), this is the map they sum, for tests and plots."""
        inner, outer = st.shell[i]
        ijk, cen = self._shell_blocks().shell_voxels(inner, outer)
        q = read_q(ijk)
        c, r = self.avoidance_balls(st, i)
        if len(r):
            q = np.where(in_balls(cen, c, r), np.maximum(q, self.scenario.c_star), q)
        return ijk, q

    def use_field(self, field) -> None:
        """Compute the per-cube sums with a kernel on ``field``'s blocks (:mod:`taichi_cov.kernels.planning`)
        instead of NumPy; ``read_q`` must then read that field. Not with a geodesic ρ (issue 23): the kernel
        computes ρ from the position, so planning stays in NumPy by block on g's table."""
        if self.geodesic is not None:
            return
        from ..kernels.planning import ShellCubeSums

        self._kernel = ShellCubeSums.of(field)
        for side in sorted({math.sqrt(2.0) * float(r) for r in self.R}):  # start-up, not the first plans:
            cubes = self._cube_grid(side)  # the cube grids, their boxes and the kernel's compilation
            self._boxes[side] = CubeBoxes.of(cubes, self.domain)
            self._kernel(self._boxes[side].ranges[:1], 0.0, 0.0, np.zeros((0, 3)), np.zeros(0), self.scenario.c_star)

    def cube_sums(self, st: AgentState, i: int, read_q, kernel: bool = True) -> CubeSums:
        """Per-cube sums of eq. 48 and of the truncated waypoints over agent i's shell (see :mod:`.planning`):
        by the kernel when one is attached (and ``kernel``), else in NumPy over the shell's blocks."""
        req = self.cube_sums_request(st, i) if kernel else None
        if req is not None:
            base, (ranges, inner, outer, c, r, env), cubes, which, c_star = req
            return sums_from_kernel(cubes, which, base(ranges, inner, outer, c, r, c_star, env=env))
        inner, outer = (float(v) for v in st.shell[i])
        c, r = self.avoidance_balls(st, i)
        cubes = self._cube_grid(math.sqrt(2.0) * self.scenario.agents[i].sensing_range)
        return planning_sums(self._shell_blocks(), cubes, inner, outer, c, r, self.scenario.c_star, read_q)

    def cube_sums_request(self, st: AgentState, i: int) -> "tuple | None":
        """What :meth:`cube_sums` launches for agent i, for one launch of several plans (:func:`prefetch_cube_sums`,
        deviation 142): (the field's ShellCubeSums, (ranges, inner, outer, ball centres, ball radii, env), the
        cube grid, the cubes listed, C*); None without a kernel (NumPy by block)."""
        if self._kernel is None:
            return None
        from ..kernels.planning import ShellCubeSums

        inner, outer = (float(v) for v in st.shell[i])
        c, r = self.avoidance_balls(st, i)
        side = math.sqrt(2.0) * self.scenario.agents[i].sensing_range
        cubes = self._cube_grid(side)
        if side not in self._boxes:
            self._boxes[side] = CubeBoxes.of(cubes, self.domain)
        which = self.plan_cache.select(self._boxes[side], side, inner, outer)
        k = self._kernel  # the field's kernel, or an environment slab's (kernels.env_slabs: the kernel, its env)
        base, env = (k, 0) if isinstance(k, ShellCubeSums) else (k.kernel, k.env)
        return base, (self._boxes[side].ranges[which], inner, outer, c, r, env), cubes, which, self.scenario.c_star

    def _plan_global(self, st: AgentState, team: TeamState, i: int, read_q, exclude_current: bool = False,
                     yaws: "list | None" = None, sums: "CubeSums | None" = None) -> None:
        """Waypoint (eq. 48–50) and arrival yaw (eq. 51) for agent i entering global coverage; with ``yaws`` (a
        list) the arrival yaw's search is appended to it (:func:`settle_arrival_yaws`, deviation 140)."""
        t0 = time.perf_counter()
        try:
            self._plan_waypoint(st, team, i, read_q, exclude_current, yaws, sums)
        finally:
            team.plan_seconds += time.perf_counter() - t0

    def _plan_waypoint(self, st: AgentState, team: TeamState, i: int, read_q, exclude_current: bool,
                       yaws: "list | None" = None, sums: "CubeSums | None" = None) -> None:
        sc = self.scenario
        team.plans += 1
        spec = sc.agents[i]
        cubes = self._cube_grid(math.sqrt(2.0) * spec.sensing_range)
        if sums is None:
            sums = self.cube_sums(st, i, read_q)
        w = sums.weights(cubes, sc.c_star)  # eq. 48 on Q̂_i: +inf where D^j ∩ D_i is covered
        inner, outer = st.shell[i]
        g = sc.global_mode
        if not np.isfinite(w).any():  # nothing left to cover in this subdomain: hold position
            self._hold(st, i)
            return
        if g.waypoint_cubes == "subdomain":  # W^j: centroid of D^j ∩ D_i (README deviation 16)
            W, allowed = cubes.sums_to_centroids(sums.coord_sums, sums.counts)
        else:  # W^j: centroid of D^j ∩ D, a candidate when it lies in D_i
            W = cubes.centroids
            rho_c = self._rho(W)
            allowed = (rho_c > inner) & (rho_c <= outer)
        if exclude_current and st.cube[i] >= 0:
            allowed[st.cube[i]] = False
        # a cube another agent is flying to or scanning is not offered again while a free one is left
        # (README deviation 22): agents sent to one waypoint block each other there and none arrives
        busy = st.airborne & _WAYPOINT_MODES[st.mode] & (st.cube >= 0)
        busy[i] = False
        free = allowed.copy()
        free[st.cube[busy]] = False
        j = choose_waypoint(st.position[i], W, w, float(st.gamma_acc[i]), g.lambda0, g.lambda1, free)
        if j < 0:
            j = choose_waypoint(st.position[i], W, w, float(st.gamma_acc[i]), g.lambda0, g.lambda1, allowed)
        if j < 0:  # no candidate cube: hold position
            self._hold(st, i)
            return
        st.cube[i] = j
        st.target[i] = self.domain.clamp(W[j][None, :], float(self.body[i]))[0]
        # eq. 51 weighs h'(C* − Q̂_i), zero outside the shell: the shell's voxels within R_i of p_*
        c, r = self.avoidance_balls(st, i)
        sensor = Sensor(spec.sensing_range, spec.half_angle, spec.mu, sc.c1_units == "normalised")
        if yaws is not None:  # deviation 140: Q read and the heading searched later, with the step's other plans
            ijk, cen = arrival_voxels(self.grid, self.domain, st.target[i], spec.sensing_range, float(inner),
                                      float(outer), self.geodesic, self.plan_cache)
            yaws.append((st, team, i, _ArrivalRead(ijk, cen, c, r, read_q, sc.c_star, st.target[i].copy(), sensor,
                                                   float(st.yaw[i]))))
            return
        pts, qhat = arrival_points(self.grid, self.domain, st.target[i], spec.sensing_range, float(inner),
                                   float(outer), c, r, sc.c_star, read_q, geodesic=self.geodesic,
                                   cache=self.plan_cache)
        st.target_yaw[i] = arrival_yaw(pts, qhat, sc.c_star, st.target[i], sensor, default=float(st.yaw[i]))

    def _hold(self, st: AgentState, i: int) -> None:
        """No waypoint for agent i: its target is where it is, facing as it does."""
        st.target[i] = st.position[i]
        st.target_yaw[i] = float(st.yaw[i])
        st.cube[i] = -1

    # ------------------------------------------------------------------ after the move
    def after_move(self, st: AgentState, cmd: np.ndarray, old_position: np.ndarray, dt: float) -> None:
        """Speeds (watchdog), Γ_i (eq. 49), the swept yaw of ζ4 and the time in each mode; ``cmd`` is what
        the agents flew (the saturated commands of ``Simulation._move``), so Γ_i and the scan count those."""
        st.last_speed[:] = np.linalg.norm(st.position - old_position, axis=1) / dt
        air = st.airborne
        st.gamma_acc[air] += actuation_increments(cmd[air], self.gamma, dt)  # eq. 49
        scan = air & (st.mode == int(Mode.SCAN_YAW))
        st.yaw_swept[scan] += np.abs(cmd[scan, 3]) * dt
        st.mode_time[np.arange(st.n), st.mode] += dt

    # ------------------------------------------------------------------ summary
    def summary(self, st: AgentState, team: TeamState) -> dict:
        names = [n.lower() for n in MODE_NAMES]
        return {
            "landings": team.landings,
            "strandings": team.strandings,
            "deployments": team.deployments,
            "mode_time": [{names[k]: float(st.mode_time[i, k]) for k in range(N_MODES)} for i in range(st.n)],
            "watchdog_replans": team.watchdog_replans,
            "waypoint_plans": team.plans,
        }


# ====================================================================== stages over a batch of teams (issue 32)
def partition_teams(protocols: list, teams: list, voltage: np.ndarray, airborne: np.ndarray) -> "tuple[np.ndarray, list]":
    """:meth:`HybridProtocol.partition` of B teams of one :meth:`~HybridProtocol.partition_key` at once, bitwise
    each alone (deviation 135): ``voltage`` and ``airborne`` are their (B, N) rows of a batch. Returns their
    (B, N, 2) shells, which the caller writes into the batch, and the lone fliers ((k, i_cr) of team k), which
    :func:`lone_fliers` then handles per team; sets each ``teams[k].outer_agent``."""
    p0 = protocols[0]
    sc = p0.scenario
    b = shell_bounds_batch(voltage, airborne, sc.battery.v_cutoff, sc.automaton.kappa, p0.R_D)
    sh = np.zeros(voltage.shape + (2,))
    sh[..., 0] = np.where(airborne, b.inner, 0.0)
    sh[..., 1] = np.where(airborne, b.outer, 0.0)
    rows = np.arange(len(teams))
    fly = b.i_cr >= 0
    sh[rows[fly], b.i_cr[fly], 0] = -1.0
    has = b.outer_agent >= 0
    sh[rows[has], b.outer_agent[has], 1] = 1e30  # the paper's i = 1 patrols up to ∂D
    for team, o in zip(teams, b.outer_agent.tolist()):
        team.outer_agent = o
    lone = np.flatnonzero(b.n_air == 1)
    return sh, [(k, int(b.i_cr[k])) for k in lone.tolist()]


def lone_fliers(protocols: list, states: list, teams: list, times: list, lone: list) -> None:
    """The lone-flier override of :meth:`HybridProtocol.partition` for the teams ``lone`` ((k, its i_cr)) of a
    :func:`partition_teams` call, once their shells are written."""
    for k, i in lone:
        protocols[k]._lone_flier(states[k], teams[k], times[k], i)


def stage_guard_rows(stage: np.ndarray, sel, batch, outer: np.ndarray, protocols: list) -> None:
    """:meth:`HybridProtocol.stage_guard_inputs` of B teams at once (deviation 135): ``stage`` is the field's
    (n_envs, N) STAGE_IN_DTYPE rows, ``sel`` the teams' rows of it and of ``batch`` (row b on environment b),
    ``outer`` their (B,) outer agents (−1: none); every protocol's ρ the shell norm."""
    n = batch.n_agents
    stage["airborne"][sel] = batch.airborne[sel]
    stage["mode"][sel] = batch.mode[sel]
    stage["outer_agent"][sel] = np.arange(n)[None, :] == outer[:, None]
    stage["target"][sel] = batch.target[sel]
    sub = batch.subwaypoints[sel]
    k = np.minimum(batch.wp_index[sel], sub.shape[2]) - 1
    stage["subwaypoint"][sel] = np.take_along_axis(sub, k[..., None, None], axis=2)[:, :, 0]
    stage["has_subwaypoints"][sel] = batch.has_subwaypoints[sel]
    stage["target_yaw"][sel] = batch.target_yaw[sel]
    stage["wp_index"][sel] = batch.wp_index[sel]
    stage["yaw_swept"][sel] = batch.yaw_swept[sel]
    g0 = protocols[0].guards
    if all(p.guards is g0 or p.guards == g0 for p in protocols):
        stage["thresholds"][sel] = (g0.eps1, g0.eps2, g0.eps3, TWO_PI - g0.dpsi)
    else:
        stage["thresholds"][sel] = np.array([(p.guards.eps1, p.guards.eps2, p.guards.eps3, TWO_PI - p.guards.dpsi)
                                             for p in protocols])[:, None, :]
def settle_arrival_yaws(requests: list) -> None:
    """Search the eq. 51 arrival yaws that :meth:`HybridProtocol.enter_modes` / :meth:`~HybridProtocol.watchdog`
    appended as requests ((agent state, team state, agent, :class:`ArrivalProblem`)), of one team or of many,
    in one :func:`~taichi_cov.model.waypoints.arrival_yaws` (deviation 140), and write each agent's
    ``target_yaw`` in place; each bitwise what :func:`arrival_yaw` alone gives. The search's time is counted in
    the teams' ``plan_seconds``, shared by request."""
    if not requests:
        return
    t0 = time.perf_counter()
    got = arrival_yaws(_read_arrivals([r[3] for r in requests]))
    for (st, _, i, _), yaw in zip(requests, got):
        st.target_yaw[i] = yaw
    share = (time.perf_counter() - t0) / len(requests)
    for _, team, _, _ in requests:
        team.plan_seconds += share


def prefetch_cube_sums(requests: list) -> "list[CubeSums]":
    """The :class:`CubeSums` of several plans' :meth:`HybridProtocol.cube_sums_request` (of one team or many; not
    None) with one kernel launch per field and C* (deviation 142), each bitwise what its own
    :meth:`~HybridProtocol.cube_sums` gives."""
    out: list = [None] * len(requests)
    groups: dict = {}
    for k, req in enumerate(requests):
        groups.setdefault((id(req[0]), req[4]), []).append(k)
    for members in groups.values():
        base, c_star = requests[members[0]][0], requests[members[0]][4]
        rows = base.many([requests[k][1] for k in members], c_star)
        for k, got in zip(members, rows):
            out[k] = sums_from_kernel(requests[k][2], requests[k][3], got)
    return out


def command_plans(protocols: "list[HybridProtocol]", states: "list[AgentState]") -> "list[CommandPlan]":
    """:meth:`HybridProtocol.command_plan` of each (protocol, state), bitwise, the mode bookkeeping of all the teams
    as masked array operations over their stacked arrays (deviation 143): who is in local coverage, who tracks
    which target, who sweeps, for every team in one pass; each team's arrays then slices. Teams of different
    sizes, a geodesic ρ or a batch of one take their own :meth:`~HybridProtocol.command_plan`."""
    n = states[0].n if states else 0
    if (len(states) < 2 or any(p.geodesic is not None for p in protocols) or any(st.n != n for st in states)
            or any(st.subwaypoints.shape != states[0].subwaypoints.shape for st in states)):
        return [p.command_plan(st) for p, st in zip(protocols, states)]
    B = len(states)
    mode = np.where(np.stack([st.airborne for st in states]), np.stack([st.mode for st in states]), int(Mode.GROUND))
    is_local = mode == int(Mode.LOCAL)
    bl, il = np.nonzero(is_local)
    locals_ = np.split(il, np.cumsum(np.bincount(bl, minlength=B))[:-1])
    quiet = np.count_nonzero(is_local, axis=1) + np.count_nonzero(mode == int(Mode.GROUND), axis=1) == n
    if quiet.all():  # nobody tracks or sweeps (common)
        return [CommandPlan(loc, *_NO_TRACK) for loc in locals_]
    bf, i_f = np.nonzero(mode == int(Mode.SCAN_YAW))
    fixed = np.split(i_f, np.cumsum(np.bincount(bf, minlength=B))[:-1])
    bt, it = np.nonzero(_TRACKING[mode])
    cut = np.cumsum(np.bincount(bt, minlength=B))[:-1]
    target = np.stack([st.target for st in states])[bt, it]
    target_yaw = np.stack([st.target_yaw for st in states])[bt, it]
    steer = np.ones(len(it), dtype=bool)
    m = mode[bt, it]
    tr = m == int(Mode.TRANSFER)
    if tr.any():  # eq. 57, p_* = O
        target[tr] = 0.0
        target_yaw[tr] = transfer_yaws(np.stack([st.position for st in states])[bt[tr], it[tr]])
    sm = m == int(Mode.SCAN_MOVE)
    if sm.any():
        wp = np.stack([st.wp_index for st in states])[bt[sm], it[sm]]
        k = np.minimum(wp, states[0].subwaypoints.shape[1]) - 1
        target[sm] = np.stack([st.subwaypoints for st in states])[bt[sm], it[sm], k]
        target_yaw[sm] = 0.0
        steer[sm] = False
    parts = zip(np.split(it, cut), np.split(target, cut), np.split(target_yaw, cut), np.split(steer, cut))
    out = []
    for b, (track, tgt, tyaw, st_) in enumerate(parts):
        if quiet[b]:
            out.append(CommandPlan(locals_[b], *_NO_TRACK))
            continue
        fixed_cmd = np.zeros((len(fixed[b]), 4))
        fixed_cmd[:, 3] = protocols[b].scenario.automaton.scan_yaw_rate
        out.append(CommandPlan(locals_[b], track, tgt, tyaw, st_, fixed[b], fixed_cmd))
    return out


@dataclass(frozen=True)
class _ArrivalRead:
    """An eq. 51 search before Q is read: the voxels (indices, centres), the avoidance balls, the reader of Q."""

    ijk: np.ndarray
    centres: np.ndarray
    ball_centres: np.ndarray
    ball_radii: np.ndarray
    read_q: object
    c_star: float
    p_star: np.ndarray
    sensor: Sensor
    default: float


def _read_arrivals(reads: "list[_ArrivalRead]") -> "list[ArrivalProblem]":
    """The searches' problems (:class:`ArrivalProblem`): Q read at every search's voxels, one gather for the
    searches on environment slabs of one field (``values_at_envs``, deviation 144: each element its own read),
    the others' through their own reader; then Q̂ (the balls) as :func:`~.planning.arrival_points` makes it."""
    from ..kernels.env_slabs import EnvSlab

    q: list = [None] * len(reads)
    shared: dict = {}
    for k, a in enumerate(reads):
        slab = getattr(a.read_q, "__self__", None)
        if isinstance(slab, EnvSlab) and getattr(a.read_q, "__func__", None) is EnvSlab.values_at:
            shared.setdefault(id(slab.field), (slab.field, []))[1].append((k, slab.env))
        else:
            q[k] = a.read_q(a.ijk)
    for field, members in shared.values():
        ijk = np.concatenate([reads[k].ijk for k, _ in members])
        env = np.concatenate([np.full(len(reads[k].ijk), e, dtype=np.int32) for k, e in members])
        vals = field.values_at_envs(ijk, env)
        a = 0
        for k, _ in members:
            b = a + len(reads[k].ijk)
            q[k] = vals[a:b]
            a = b
    return [ArrivalProblem(a.centres, augmented(qk, a.centres, a.ball_centres, a.ball_radii, a.c_star), a.c_star,
                           a.p_star, a.sensor, default=a.default) for a, qk in zip(reads, q)]


def watchdogs(protocols: "list[HybridProtocol]", states: "list[AgentState]", teams: "list[TeamState]",
              times: "list[float]", readers: list, yaws: "list | None" = None) -> None:
    """:meth:`HybridProtocol.watchdog` of each team, the test "at least two global-mode agents, all slower than
    the watchdog speed" for all teams of one size N at once over their stacked modes and speeds (deviation
    143); a team that passes it (or whose clock went back, for the error) takes its own ``watchdog``, every
    other team only disarms, as its ``watchdog`` would (``watchdog_update``'s quiet branch)."""
    n = states[0].n if states else 0
    if len(states) < 2 or any(st.n != n for st in states):
        for p, st, tm, t, rq in zip(protocols, states, teams, times, readers):
            p.watchdog(st, tm, t, rq, yaws=yaws)
        return
    glob = np.stack([st.mode for st in states]) == int(Mode.GLOBAL)
    limit = np.array([p.scenario.automaton.watchdog_speed for p in protocols], dtype=np.float64)
    slow = (~glob | (np.stack([st.last_speed for st in states]) < limit[:, None])).all(axis=1)
    armed = (np.count_nonzero(glob, axis=1) >= 2) & slow
    for b in range(len(states)):
        tm, t = teams[b], times[b]
        if armed[b] or not t >= tm.watchdog_last_t:
            protocols[b].watchdog(states[b], tm, t, readers[b], yaws=yaws)
        else:
            tm.watchdog_since, tm.watchdog_last_t = None, t
