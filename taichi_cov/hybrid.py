"""The paper's energy-aware hybrid protocol wired into the step loop (orchestration only).

Each step, before the footprint kernel: take-offs and landings from the deployment schedule
(Remark 3 / Theorem 3), battery voltages (§2.2), and the energy-aware partition (eq. 27–38) that
sets every agent's subdomain. After the kernel: the guards of appendix 6.1 for every airborne
agent, waypoint planning on mode entry (eq. 48–51, Fig. 6), and the command of each mode.
The math lives in battery, deployment, partition, automaton, waypoints and geometry.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import replace

import numpy as np

from geometry.cubes import CubeGrid
from geometry.shells import domain_radius, shell_norm
from geometry.subwaypoints import sub_waypoints

from .automaton import Guards, GuardInput, Mode, Watchdog, next_mode, scan_counters_after
from .battery import Battery, LipoCurve, TraceCurve
from .control import TrackerView
from .deployment import deployment_schedule
from .errors import ScenarioError
from .kinematics import wrap_angle
from .partition import partition
from .plugins import build as build_plugin
from .reference import Sensor
from .waypoints import actuation_increments, arrival_yaw, choose_waypoint

N_MODES = 6


def battery_curve(sc):
    """The scenario's discharge curve (parametric LiPo or a CSV trace)."""
    b = sc.battery
    if b.curve == "lipo":
        return LipoCurve(v0=b.v0, v_cutoff=b.v_cutoff)
    from pathlib import Path

    path = Path(b.curve)
    if not path.is_absolute():
        path = Path(sc.base_dir) / path
    try:
        return TraceCurve.from_csv(path, v_cutoff=b.v_cutoff)
    except (OSError, ValueError) as exc:
        raise ScenarioError(sc.source, "battery.curve", b.curve, f"must be 'lipo' or a valid CSV trace: {exc}") from None


def lifespans_by_agent(sc) -> list[list[float]]:
    return [list(a.lifespans or sc.battery.lifespans) for a in sc.agents]


def schedule_for(sc, t_end: float):
    """Sorties until ``t_end``.

    "theorem3": take-off = virtual point + T_w (Remark 3), the whole schedule shifted so the first
    take-off is at t = 0 (a shift keeps Theorem 3's cutoff spacing). "virtual": take-off at the
    virtual points (as the paper's trials did, Tables 2–3); a landing may then overlap a take-off.
    """
    sorties = deployment_schedule(lifespans_by_agent(sc), sc.battery.t_star, t_end + sc.battery.t_star)
    if sc.battery.schedule == "virtual":
        sorties = [replace(s, takeoff=s.nominal, cutoff=s.nominal + s.lifespan) for s in sorties]
    else:
        shift = min(s.takeoff for s in sorties)
        sorties = [replace(s, nominal=s.nominal - shift, takeoff=s.takeoff - shift, cutoff=s.cutoff - shift)
                   for s in sorties]
    return [s for s in sorties if s.takeoff < t_end]


class HybridSupervisor:
    """Batteries, schedule, partition and the automaton of every agent of one simulation."""

    def __init__(self, sim) -> None:
        self.sim = weakref.proxy(sim)  # no reference cycle: a dropped Simulation frees its field at once
        sc = sim.scenario
        n = sc.n_agents
        self.curve = battery_curve(sc)
        self.guards = Guards(eps1=sc.automaton.eps1, eps2=sc.automaton.eps2, eps3=sc.automaton.eps3)
        self.R_D = domain_radius(sim.domain)
        self.sortie_queue = [[s for s in schedule_for(sc, sc.t_final) if s.agent == i]
                             for i in range(n)]
        self.battery: list[Battery | None] = [None] * n
        self.stranded = np.zeros(n, dtype=bool)
        self.tracker_names = [a.tracker or sc.tracker for a in sc.agents]
        self.trackers = [build_plugin(name, "tracker", a, sc.plugin_settings, sc.source)
                         for name, a in zip(self.tracker_names, sc.agents)]
        self.target = np.zeros((n, 3))
        self.target_yaw = np.zeros(n)
        self.cube = np.full(n, -1)
        self.subwp: list[np.ndarray | None] = [None] * n
        self.wp_index = np.ones(n, dtype=np.int64)
        self.yaw_swept = np.zeros(n)
        self.gamma_acc = np.zeros(n)
        self.mode_time = np.zeros((n, N_MODES))
        self.landings: list[dict] = []
        self.strandings: list[dict] = []
        self.deployments: list[dict] = []
        self.watchdog = Watchdog(sc.automaton.watchdog_time, sc.automaton.watchdog_speed)
        self.watchdog_replans = 0
        self.plans = 0
        self.outer_agent: int | None = None
        self.lone_override = 0
        self._cubes: dict[float, CubeGrid] = {}
        self._centres = None
        self._by_rho = None
        self._pair_dist = None  # (N, N) distances between agents, valid within one commands() call
        self.partition = None
        self.last_speed = np.zeros(n)
        sim.airborne[:] = False
        sim.mode[:] = int(Mode.GROUND)
        sim.pos[:] = 0.0
        sim.voltage[:] = sc.battery.v0

    # ------------------------------------------------------------------ before the kernel
    def before_kernel(self) -> None:
        sim, sc = self.sim, self.sim.scenario
        t = sim.time
        for i in range(sc.n_agents):
            bat = self.battery[i]
            if bat is not None and t + 1e-9 >= bat.cutoff_time:
                self._land(i, t)
        for i in range(sc.n_agents):
            if self.battery[i] is None and not self.stranded[i] and self.sortie_queue[i]:
                s = self.sortie_queue[i][0]
                pad = self._pad(i) if t + 1e-9 >= s.takeoff else None
                if pad is not None:
                    self._take_off(i, s, t, pad)
        air = np.flatnonzero(sim.airborne)
        if len(air):  # every battery shares the curve, which is element-wise in (tau, lifespan)
            bats = [self.battery[i] for i in air]
            taus = t - np.array([b.t_deploy for b in bats])
            sim.voltage[air] = self.curve.voltage(taus, np.array([b.lifespan for b in bats]))
        self._partition(t)

    def _pad(self, i: int) -> np.ndarray | None:
        """Where agent i hovers after take-off: the lowest point above O clear of every airborne agent.

        None when the whole column above O is occupied (the take-off then waits).
        """
        sim = self.sim
        air = np.flatnonzero(sim.airborne)
        r = float(sim.body[i])
        z = r
        while True:
            p = np.array([0.0, 0.0, z])
            if not sim.domain.contains(p[None, :])[0]:
                return None
            if len(air) == 0 or np.all(np.linalg.norm(sim.pos[air] - p, axis=1) > sim.body[air] + r + 1e-6):
                return p
            z += r

    def _take_off(self, i: int, s, t: float, pad: np.ndarray) -> None:
        sim = self.sim
        self.sortie_queue[i].pop(0)
        self.battery[i] = Battery(self.curve, s.lifespan, t)
        sim.airborne[i] = True
        sim.pos[i] = pad
        sim.yaw[i] = 0.0
        sim.mode[i] = int(Mode.LOCAL)
        self.gamma_acc[i] = 0.0
        self.deployments.append({"agent": i, "sortie": s.sortie, "battery": s.battery_index, "virtual": s.nominal,
                                 "nominal_takeoff": s.takeoff, "takeoff": t, "nominal_cutoff": s.cutoff,
                                 "lifespan": s.lifespan, "landing": None})

    def _land(self, i: int, t: float) -> None:
        sim = self.sim
        dist = float(np.linalg.norm(sim.pos[i]))
        rec = {"agent": i, "time": t, "distance_from_O": dist, "voltage": float(self.battery[i].voltage(t))}
        if dist <= self.guards.eps2:
            self.landings.append(rec)
            sim.pos[i] = 0.0
        else:
            self.strandings.append(rec)
            self.stranded[i] = True
        for d in reversed(self.deployments):
            if d["agent"] == i and d["landing"] is None:
                d["landing"] = t
                d["landed_at_O"] = dist <= self.guards.eps2
                break
        self.battery[i] = None
        sim.airborne[i] = False
        sim.mode[i] = int(Mode.GROUND)
        sim.voltage[i] = self.sim.scenario.battery.v0  # Assumption 2: swapped while waiting

    def before_kernel_partition_only(self) -> None:
        """Recompute the derived partition after a restore (no take-off or landing events)."""
        self._partition(self.sim.time)

    def _partition(self, t: float) -> None:
        sim, sc = self.sim, self.sim.scenario
        air = sim.airborne.copy()
        sim.shell[:] = [0.0, 0.0]  # grounded: no subdomain
        self.outer_agent = None
        if not air.any():
            self.partition = None
            return
        p = partition(sim.voltage, air, sc.battery.v_cutoff, sc.automaton.kappa, self.R_D, grounded="release")
        self.partition = p
        for i in np.flatnonzero(air):
            inner, outer = p.radii(int(i))
            sim.shell[i] = [-1.0 if p.i_cr == i else inner, outer]
        self.outer_agent = p.outer_agent
        if self.outer_agent is not None:
            sim.shell[self.outer_agent, 1] = 1e30  # the paper's i = 1 patrols up to ∂D
        if p.n_air == 1:
            # A lone flier patrols all of D while it still has time to fly home from anywhere
            # (README: "Lone agent"); then it becomes i_cr and retracts by eq. 30.
            i = int(p.i_cr)
            remaining = self.battery[i].cutoff_time - t
            home = 1.5 * self.R_D / float(sim.u_max[i]) + sc.battery.t_star / sc.n_agents
            if remaining > home:
                sim.shell[i] = [-1.0, 1e30]
                self.outer_agent = i
                self.lone_override += 1

    def in_subdomain(self, i: int, rho: float | None = None) -> bool:
        """The appendix-6.1 domain condition (one-sided: ρ(p_i) ≤ outer radius); ``rho`` is ρ(p_i) if known."""
        if self.outer_agent == i:
            return True
        if rho is None:
            rho = float(shell_norm(self.sim.domain, self.sim.pos[i:i + 1])[0])
        return rho <= self.sim.shell[i, 1]

    # ------------------------------------------------------------------ after the kernel
    def commands(self, out: np.ndarray, local_cmd) -> np.ndarray:
        sim, sc = self.sim, self.sim.scenario
        n = sc.n_agents
        cmd = np.zeros((n, 4))
        vol = sim.vol
        self._pair_dist = None
        tracking: dict[int, TrackerView] = {}  # agents in global / transfer / scan-move mode, and their views
        rho = shell_norm(sim.domain, sim.pos)  # positions are fixed during this call
        yaw_err = wrap_angle(sim.yaw - self.target_yaw)
        for i in np.flatnonzero(sim.airborne):
            i = int(i)
            mode = Mode(int(sim.mode[i]))
            x = GuardInput(
                e_hat=float(out["e_hat_aug"][i] * vol), in_subdomain=self.in_subdomain(i, float(rho[i])),
                dist_to_target=self._dist_to_target(i, mode), yaw_error=float(yaw_err[i]),
                wp_index=int(self.wp_index[i]), yaw_swept=float(self.yaw_swept[i]),
                is_outer_agent=self.outer_agent == i)
            new = next_mode(mode, x, self.guards)
            if new != mode:
                self._enter(i, mode, new)
            mode = Mode(int(sim.mode[i]))
            if mode == Mode.LOCAL:
                cmd[i] = local_cmd(i)
            elif mode == Mode.SCAN_YAW:
                cmd[i] = [0.0, 0.0, 0.0, sc.automaton.scan_yaw_rate]
            else:
                target, yaw_t = self._target(i, mode)
                tracking[i] = self._tracker_view(i, target, yaw_t)
        self._run_trackers(tracking, cmd)
        speeds = [self.last_speed[i] for i in np.flatnonzero(sim.mode == int(Mode.GLOBAL))]
        if self.watchdog.update(sim.time, speeds):
            self.watchdog_replans += 1
            for i in np.flatnonzero(sim.mode == int(Mode.GLOBAL)):
                self._plan_global(int(i), exclude_current=True)
        self._pair_dist = None
        return cmd

    def _dist_to_target(self, i: int, mode: Mode) -> float:
        p = self.sim.pos[i]
        if mode == Mode.GLOBAL:
            return math.dist(p, self.target[i])
        if mode in (Mode.SCAN_MOVE, Mode.SCAN_YAW) and self.subwp[i] is not None:
            k = min(int(self.wp_index[i]), len(self.subwp[i])) - 1
            return math.dist(p, self.subwp[i][k])
        return math.inf

    def _enter(self, i: int, old: Mode, new: Mode) -> None:
        sim = self.sim
        self.wp_index[i], self.yaw_swept[i] = scan_counters_after(old, new, int(self.wp_index[i]),
                                                                  float(self.yaw_swept[i]))
        sim.mode[i] = int(new)
        if new == Mode.GLOBAL:
            self._plan_global(i)
        elif new == Mode.SCAN_MOVE and old == Mode.GLOBAL:
            spec = sim.scenario.agents[i]
            pts = sub_waypoints(self.target[i], spec.sensing_range, spec.half_angle)
            self.subwp[i] = sim.domain.clamp(pts, float(sim.body[i]))

    def _target(self, i: int, mode: Mode) -> tuple[np.ndarray, float | None]:
        sim = self.sim
        if mode == Mode.TRANSFER:
            from controllers.lyapunov_barrier import transfer_yaw

            return np.zeros(3), transfer_yaw(sim.pos[i])  # eq. 57, p_* = O
        if mode == Mode.SCAN_MOVE:
            k = min(int(self.wp_index[i]), len(self.subwp[i])) - 1
            return self.subwp[i][k], None
        return self.target[i], float(self.target_yaw[i])

    def _run_trackers(self, tracking: "dict[int, TrackerView]", cmd: np.ndarray) -> None:
        """Tracker commands into ``cmd``: one ``command_batch`` call per group of agents whose trackers
        are the same plug-in with the same settings (vectorised over agents), else one call each."""
        sim = self.sim
        groups: dict[tuple, list[int]] = {}
        for i in tracking:
            tr = self.trackers[i]
            if hasattr(tr, "command_batch"):
                key = (self.tracker_names[i], type(tr), repr(sorted(vars(tr).items())))
                groups.setdefault(key, []).append(i)
            else:
                cmd[i] = sim.call_controller("tracker", self.tracker_names[i], tr, tracking[i])
        for (name, _, _), idx in groups.items():
            cmd[idx] = sim.call_controller_batch("tracker", name, self.trackers[idx[0]], [tracking[i] for i in idx])

    def _tracker_view(self, i: int, target: np.ndarray, yaw_t: float | None) -> TrackerView:
        sim, sc = self.sim, self.sim.scenario
        if self._pair_dist is None:  # positions do not change within one commands() call
            self._pair_dist = np.linalg.norm(sim.pos[:, None, :] - sim.pos[None, :, :], axis=-1)
        near = np.flatnonzero(sim.airborne & (self._pair_dist[i] < sim.R[i]))  # σ_ij vanishes beyond R_i
        near = near[near != i]
        spec = sc.agents[i]
        return TrackerView(position=sim.pos[i].copy(), yaw=float(sim.yaw[i]), target=np.asarray(target, float),
                           target_yaw=yaw_t, others=sim.pos[near].copy(), r_self=float(sim.body[i]),
                           r_others=sim.body[near].copy(), sensing_range=float(sim.R[i]), u_max=float(sim.u_max[i]),
                           yaw_rate_max=float(sim.yaw_rate_max[i]), yaw_gain=sc.automaton.yaw_gain,
                           r_z_fraction=sc.global_mode.r_z_fraction, slow_radius=2.0 * spec.u_max * sc.dt)

    # ------------------------------------------------------------------ global-coverage planning
    def _cube_grid(self, side: float) -> CubeGrid:
        if side not in self._cubes:
            self._cubes[side] = CubeGrid.build(self.sim.grid, side)
        return self._cubes[side]

    def _domain_index(self) -> np.ndarray:
        """Domain voxel centres (grid.mask order); builds once the voxels sorted by their shell norm ρ
        (``order``, with ``rank`` its inverse): a shell inner < ρ ≤ outer is one slice of ``order``."""
        if self._centres is None:
            sim = self.sim
            self._centres = sim.grid.centres()[sim.grid.mask]
            rho = shell_norm(sim.domain, self._centres)
            order = np.argsort(rho, kind="stable")
            rank = np.empty_like(order)
            rank[order] = np.arange(len(order))
            ijk = np.ascontiguousarray(np.argwhere(sim.grid.mask)[order], dtype=np.int32)
            self._by_rho = (order, rank, rho[order], ijk)
        return self._centres

    def _shell_voxels(self, i: int) -> "tuple[int, int]":
        """Agent i's shell D_i as the slice [lo, hi) of the ρ-sorted domain voxels."""
        self._domain_index()
        rho_sorted = self._by_rho[2]
        inner, outer = self.sim.shell[i]
        return (int(np.searchsorted(rho_sorted, inner, side="right")),
                int(np.searchsorted(rho_sorted, outer, side="right")))

    def augmented_map(self, i: int) -> "tuple[np.ndarray, np.ndarray]":
        """Q̂_i on agent i's shell: the shell's domain voxels (grid.mask indices, by ρ) and Q there,
        raised to C* in the avoidance balls of the other airborne agents (eq. 24, radius
        R_i + r_i + r_j). Everywhere else Q̂_i ≥ C* (eq. 29, 38), so nothing else is needed."""
        sim = self.sim
        self._domain_index()
        order, rank, _, ijk = self._by_rho
        lo, hi = self._shell_voxels(i)
        voxels = order[lo:hi]
        q = sim.field.values_at(ijk[lo:hi])
        c_star = sim.scenario.c_star
        if not np.any(q < c_star):  # the shell is covered: raising Q to C* anywhere changes nothing
            return voxels, q
        keep = np.ones(hi - lo, dtype=bool)
        for j in np.flatnonzero(sim.airborne):
            if j != i:
                r = rank[sim.grid.domain_voxels_in_ball(sim.pos[j], sim.R[i] + sim.body[i] + sim.body[j])]
                keep[r[(r >= lo) & (r < hi)] - lo] = False
        return voxels, np.where(keep, q, np.maximum(q, c_star))

    def _plan_global(self, i: int, exclude_current: bool = False) -> None:
        """Waypoint (eq. 48–50) and arrival yaw (eq. 51) for agent i entering global coverage."""
        sim, sc = self.sim, self.sim.scenario
        self.plans += 1
        spec = sc.agents[i]
        cubes = self._cube_grid(math.sqrt(2.0) * spec.sensing_range)
        centres = self._domain_index()
        voxels, qhat = self.augmented_map(i)
        w = cubes.weights_on_voxels(voxels, qhat, sc.c_star)  # eq. 48 on Q̂_i: +inf where D^j ∩ D_i is covered
        inner, outer = sim.shell[i]
        g = sc.global_mode
        if not np.isfinite(w).any():  # nothing left to cover in this subdomain: hold position
            self._hold(i)
            return
        if g.waypoint_cubes == "subdomain":  # W^j: centroid of D^j ∩ D_i (README deviation 16)
            W, allowed = cubes.truncated_centroids(voxels)
        else:  # W^j: centroid of D^j ∩ D, a candidate when it lies in D_i
            W = cubes.centroids
            rho_c = shell_norm(sim.domain, W)
            allowed = (rho_c > inner) & (rho_c <= outer)
        if exclude_current and self.cube[i] >= 0:
            allowed[self.cube[i]] = False
        # a cube another agent is flying to or scanning is not offered again while a free one is left
        # (README deviation 22): agents sent to one waypoint block each other there and none arrives
        busy = (sim.airborne & np.isin(sim.mode, (int(Mode.GLOBAL), int(Mode.SCAN_MOVE), int(Mode.SCAN_YAW)))
                & (self.cube >= 0))
        busy[i] = False
        free = allowed.copy()
        free[self.cube[busy]] = False
        j = choose_waypoint(sim.pos[i], W, w, float(self.gamma_acc[i]), g.lambda0, g.lambda1, free)
        if j < 0:
            j = choose_waypoint(sim.pos[i], W, w, float(self.gamma_acc[i]), g.lambda0, g.lambda1, allowed)
        if j < 0:  # no candidate cube: hold position
            self._hold(i)
            return
        self.cube[i] = j
        self.target[i] = sim.domain.clamp(W[j][None, :], float(sim.body[i]))[0]
        # eq. 51 weighs h'(C* − Q̂_i), zero outside the shell: the shell's voxels within R_i of p_*
        lo, hi = self._shell_voxels(i)
        r = self._by_rho[1][sim.grid.domain_voxels_in_ball(self.target[i], spec.sensing_range)]
        r = np.sort(r[(r >= lo) & (r < hi)]) - lo
        sensor = Sensor(spec.sensing_range, spec.half_angle, spec.mu, sc.c1_units == "normalised")
        self.target_yaw[i] = arrival_yaw(centres[voxels[r]], qhat[r], sc.c_star, self.target[i],
                                         sensor, default=float(sim.yaw[i]))

    def _hold(self, i: int) -> None:
        """No waypoint for agent i: its target is where it is, facing as it does."""
        self.target[i] = self.sim.pos[i].copy()
        self.target_yaw[i] = float(self.sim.yaw[i])
        self.cube[i] = -1

    # ------------------------------------------------------------------ after the move
    def after_move(self, cmd: np.ndarray, old_pos: np.ndarray) -> None:
        sim, sc = self.sim, self.sim.scenario
        dt = sim.dt
        self.last_speed = np.linalg.norm(sim.pos - old_pos, axis=1) / dt
        air = sim.airborne
        self.gamma_acc[air] += actuation_increments(cmd[air], sc.global_mode.gamma, dt)  # eq. 49
        scan = air & (sim.mode == int(Mode.SCAN_YAW))
        self.yaw_swept[scan] += np.abs(cmd[scan, 3]) * dt
        self.mode_time[np.arange(sc.n_agents), sim.mode.astype(np.int64)] += dt

    # ------------------------------------------------------------------ summary
    def summary(self) -> dict:
        names = [m.name.lower() for m in Mode]
        return {
            "landings": self.landings,
            "strandings": self.strandings,
            "deployments": self.deployments,
            "mode_time": [{names[k]: float(self.mode_time[i, k]) for k in range(N_MODES)}
                          for i in range(self.sim.scenario.n_agents)],
            "watchdog_replans": self.watchdog_replans,
            "waypoint_plans": self.plans,
        }
