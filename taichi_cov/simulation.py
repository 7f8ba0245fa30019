"""Orchestration: the step loop that sequences the footprint kernel, controllers and kinematics.

No physics lives here: sensing and coverage are in :mod:`taichi_cov.kernels`, the control laws
in ``controllers/``, the equations of motion in :mod:`taichi_cov.kinematics`.
"""
from __future__ import annotations

import copy
import math
import pickle
import time as _time
from pathlib import Path
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import kernels as K
from .arch import init_taichi
from .automaton import Mode
from .control import LocalView
from .domain import build_domain, build_grid
from .errors import PluginError, ScenarioError, SimulationError
from .kinematics import euler_rates, rotation_batch, saturate, wrap_angle, world_velocity
from .plugins import build as build_plugin
from .results import RunResult, TimeSeries
from .scenario import Scenario

THRESHOLDS = (0.5, 0.8, 0.9, 0.95)
CHECKPOINT_VERSION = 1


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
        self.pos = np.array([a.position for a in specs], dtype=np.float64)
        self.yaw = np.array([a.yaw for a in specs], dtype=np.float64)
        self.pitch = np.zeros(n)
        self.roll = np.zeros(n)
        self.mode = np.full(n, int(Mode.LOCAL), dtype=np.int64)
        self.voltage = np.full(n, np.nan)
        self.airborne = np.ones(n, dtype=bool)
        self.body = np.array([a.body_radius for a in specs])
        self.R = np.array([a.sensing_range for a in specs])
        self.u_max = np.array([a.u_max for a in specs])
        self.yaw_rate_max = np.array([a.yaw_rate_max for a in specs])
        self.shell = np.tile([-1.0, 1e30], (n, 1))
        self._params = np.zeros(n, dtype=K.AGENT_DTYPE)
        self._params["sensing_range"] = self.R
        self._params["half_angle"] = [a.half_angle for a in specs]
        self._params["mu"] = [a.mu for a in specs]
        self._params["body_radius"] = self.body
        self.field = K.acquire_field(self.grid, sc.c_star, n, max_range=float(self.R.max()), dtype=sc.dtype,
                                     chunk=chunk or (256 if self.arch == "cpu" else 32),
                                     c1_normalised=sc.c1_units == "normalised")
        self.vol = self.grid.voxel_volume
        self.n_domain = self.grid.n_domain
        self.E0 = self.n_domain * sc.c_star ** 3 * self.vol  # eq. 8 at Q = 0
        self.E = self.E0
        self.covered = 0
        self.local_laws = [build_plugin(a.controller or sc.local_controller, "local", a, sc.plugin_settings, sc.source)
                           for a in specs]
        self.controller_time = {"local": [0.0, 0], "tracker": [0.0, 0]}  # seconds, calls
        self._law_names = [a.controller or sc.local_controller for a in specs]
        self.integrals = np.zeros(n, dtype=K.FOOTPRINT_DTYPE)
        self.min_pair_distance = math.inf
        self.collisions = 0
        self._in_collision = np.zeros((n, n), dtype=bool)
        self.safety_interventions = 0
        self.footprint_voxels = 0
        self.energy = np.zeros(n)  # Γ accumulated over the whole run (eq. 49), per agent
        self.supervisor = None
        if sc.protocol == "hybrid":
            from .hybrid import HybridSupervisor

            self.supervisor = HybridSupervisor(self)
        self._time_to = {k: {f"{x:g}": None for x in THRESHOLDS} for k in ("covered_fraction", "error_reduction")}
        self.series = TimeSeries(n)
        self.snapshots: list[tuple[float, np.ndarray]] = []  # (t, Q on the y = 0 plane)
        self._slice_j = int(np.clip(np.floor((0.0 - self.grid.origin[1]) / self.grid.spacing[1]), 0,
                                    self.grid.shape[1] - 1))
        self._next_snapshot = 0.0
        self._next_log = 0.0
        self._fraction_hist: list[tuple[float, float, float]] = []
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
        sc = self.scenario
        return tuple(AgentView(i, self.pos[i].copy(), float(self.yaw[i]), float(self.R[i]), sc.agents[i].half_angle,
                               sc.agents[i].mu, float(self.body[i]), Mode(int(self.mode[i])), float(self.voltage[i]),
                               bool(self.airborne[i])) for i in range(sc.n_agents))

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
        sc = self.scenario
        self._check_state(self.steps + 1)  # a corrupted state is reported as such, before any plug-in sees it
        p = self._params
        p["position"] = self.pos
        p["yaw"] = self.yaw
        p["pitch"] = self.pitch
        p["shell_inner"] = self.shell[:, 0]
        p["shell_outer"] = self.shell[:, 1]
        if self.supervisor is not None:
            self.supervisor.before_kernel()
            p["position"] = self.pos
            p["yaw"] = self.yaw
            p["shell_inner"] = self.shell[:, 0]
            p["shell_outer"] = self.shell[:, 1]
        active = self.airborne.copy()
        nbrs = self._neighbours()
        t_k = _time.perf_counter()
        out = self.field.footprint_step(p, active, nbrs, self.dt)
        self.kernel_seconds += _time.perf_counter() - t_k
        self.integrals = out
        self.footprint_voxels += int(out["n_footprint"].sum())
        self.E += float(out["delta_E"].sum()) * self.vol
        self.covered += int(round(out["delta_covered"].sum()))
        cmd = self._commands(out)
        old = self.pos.copy()
        self._move(cmd)
        if self.supervisor is not None:
            self.supervisor.after_move(cmd, old)
        self.time = (self.steps + 1) * self.dt
        self.steps += 1
        for key, val in (("covered_fraction", self.covered_fraction), ("error_reduction", self.error_reduction)):
            for thr, when in self._time_to[key].items():
                if when is None and val >= float(thr):
                    self._time_to[key][thr] = self.time
        self._check_state()
        self._track_distances()
        if self.time + 1e-9 >= self._next_log:
            self._log()
        if sc.snapshot_every and self.time + 1e-9 >= self._next_snapshot:
            self._snapshot()

    def _neighbours(self) -> np.ndarray:
        """(N, N) bool: row i marks the airborne agents j ≠ i whose avoidance ball (radius R_i + r_i + r_j,
        eq. 24) can reach i's footprint."""
        d = np.linalg.norm(self.pos[:, None, :] - self.pos[None, :, :], axis=-1)
        reach = 2 * self.R[:, None] + self.body[:, None] + self.body[None, :]
        adj = (d <= reach) & self.airborne[None, :]
        np.fill_diagonal(adj, False)
        return adj

    def local_integrals(self, out: np.ndarray) -> np.ndarray:
        """a_i0..a_i5 (eq. 16–21) as volume integrals, from the kernel's raw sums; shape (N, 6)."""
        A = out["a_position"]
        cp = np.cos(self.pitch)
        cf, sf = np.cos(self.roll), np.sin(self.roll)
        a = np.zeros((len(out), 6))
        a[:, 0] = out["a0"]
        a[:, 1:4] = np.einsum("nji,nj->ni", rotation_batch(self.roll, self.pitch, self.yaw), A)  # R_1ᵀ A
        a[:, 4] = out["a_yaw"] * sf / cp + out["a_pitch"] * cf  # eq. 20
        a[:, 5] = out["a_yaw"] * cf / cp - out["a_pitch"] * sf  # eq. 21
        return a * self.vol

    def _commands(self, out: np.ndarray) -> np.ndarray:
        a = self.local_integrals(out)

        def local(i: int) -> np.ndarray:
            view = LocalView(i, self.time, self.pos[i].copy(), float(self.yaw[i]), a[i].copy(),
                             float(out["e_hat"][i] * self.vol), float(out["e_hat_aug"][i] * self.vol),
                             self.pos.copy(), self.voltage.copy(), self.scenario.agents[i])
            return self.call_controller("local", self._law_names[i], self.local_laws[i], view)

        if self.supervisor is not None:
            return self.supervisor.commands(out, local)
        cmd = np.zeros((len(out), 4))
        for i in np.flatnonzero(self.airborne):
            cmd[i] = local(int(i))
        return cmd

    def call_controller(self, role: str, name: str, controller, view) -> np.ndarray:
        """One timed, checked call of a plug-in's ``command``."""
        t0 = _time.perf_counter()
        c = controller.command(view)
        acc = self.controller_time[role]
        acc[0] += _time.perf_counter() - t0
        acc[1] += 1
        return self._checked(name, c)

    def call_controller_batch(self, role: str, name: str, controller, views: list) -> np.ndarray:
        """One timed, checked call of a plug-in's ``command_batch`` for several agents: (M, 4)."""
        t0 = _time.perf_counter()
        c = controller.command_batch(views)
        acc = self.controller_time[role]
        acc[0] += _time.perf_counter() - t0
        acc[1] += len(views)
        try:
            arr = np.asarray(c, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != (len(views), 4):
            raise PluginError(f"controller {name!r} returned {c!r} from command_batch: expected a "
                              f"({len(views)}, 4) array of (u, v, w, s)")
        return np.array([self._checked(name, row) for row in arr])

    @staticmethod
    def _checked(name: str, c) -> np.ndarray:
        try:
            arr = np.asarray(c, dtype=np.float64) if c is not None else None
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != (4,) or not np.all(np.isfinite(arr)):
            raise PluginError(f"controller {name!r} returned {c!r}: expected 4 finite numbers (u, v, w, s)")
        return arr

    def _move(self, cmd: np.ndarray) -> None:
        cmd = saturate(cmd, self.u_max, self.yaw_rate_max)
        self.energy += np.abs(cmd) @ np.asarray(self.scenario.global_mode.gamma) * self.dt  # eq. 49 integrand
        vel = world_velocity(cmd, self.roll, self.pitch, self.yaw)
        vel[~self.airborne] = 0.0
        new = self._safe_positions(self.pos + vel * self.dt)
        rates = euler_rates(cmd[:, 3], self.roll, self.pitch)
        self.roll = self.roll + rates[:, 0] * self.dt
        self.pitch = self.pitch + rates[:, 1] * self.dt
        self.yaw = wrap_angle(self.yaw + np.where(self.airborne, rates[:, 2], 0.0) * self.dt)
        self.pos = new

    def _safe_positions(self, new: np.ndarray) -> np.ndarray:
        """Keep agents in the domain and apart: a discrete-time guard on top of the paper's laws.

        Positions are projected into the domain; a pair that would end closer than r_i + r_j
        keeps its previous (safe) positions for this step. Counted as safety interventions.
        """
        new = np.where(self.airborne[:, None], self.domain.clamp(new, 0.0), self.pos)
        air = np.flatnonzero(self.airborne)
        if len(air) < 2:
            return new
        d = np.linalg.norm(new[air, None, :] - new[None, air, :], axis=-1)
        np.fill_diagonal(d, np.inf)
        if np.all(d > self.body[air, None] + self.body[None, air]):
            return new  # the usual case: nobody too close, no per-pair Python loop
        for attempt in range(len(air) + 2):
            bad = False
            for ii, i in enumerate(air):
                for j in air[ii + 1:]:
                    if np.linalg.norm(new[i] - new[j]) > self.body[i] + self.body[j]:
                        continue
                    bad = True
                    if attempt == 0:
                        # remove each agent's approach component toward the other; sliding past is allowed
                        n = self.pos[i] - self.pos[j]
                        n /= max(np.linalg.norm(n), 1e-12)
                        for k, sgn in ((i, -1.0), (j, 1.0)):
                            step = new[k] - self.pos[k]
                            approach = float(step @ (sgn * n))
                            if approach > 0:
                                new[k] = self.pos[k] + step - approach * sgn * n
                    else:
                        new[i], new[j] = self.pos[i], self.pos[j]
            if not bad:
                break
            self.safety_interventions += 1
        return new

    def _check_state(self, step: int | None = None) -> None:
        for name, arr in (("position", self.pos), ("yaw", self.yaw)):
            bad = ~np.all(np.isfinite(arr.reshape(len(self.pos), -1)), axis=1)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise SimulationError(f"non-finite {name} for agent {i} in mode {Mode(int(self.mode[i])).name} "
                                      f"at step {self.steps if step is None else step} (t = {self.time:.3f} s)")

    def _track_distances(self) -> None:
        air = np.flatnonzero(self.airborne)
        if len(air) < 2:
            self._in_collision[:] = False
            return
        d = np.linalg.norm(self.pos[air, None, :] - self.pos[None, air, :], axis=-1)
        iu = np.triu_indices(len(air), 1)
        self.min_pair_distance = min(self.min_pair_distance, float(d[iu].min()))
        safe = self.body[air, None] + self.body[None, air]
        now = d < safe
        np.fill_diagonal(now, False)
        sub = self._in_collision[np.ix_(air, air)]
        self.collisions += int(np.triu(now & ~sub, 1).sum())
        self._in_collision[:] = False
        self._in_collision[np.ix_(air, air)] = now

    def _snapshot(self) -> None:
        """Keep the y = 0 cross-section of Q (for Fig. 20 and the animation)."""
        self.snapshots.append((self.time, self.field.to_numpy()[:, self._slice_j, :].astype(np.float32)))
        self._next_snapshot = self.time + self.scenario.snapshot_every - 1e-9

    def _log(self) -> None:
        self.series.append(self.time, self.E, self.covered_fraction, self.error_reduction,
                           self.pos, self.yaw, self.mode, self.voltage)
        self._next_log = self.time + self.scenario.log_every - 1e-9

    # ------------------------------------------------------------------ checkpoints
    _STATE = ("time", "steps", "E", "covered", "pos", "yaw", "pitch", "roll", "mode", "voltage", "airborne", "shell",
              "min_pair_distance", "collisions", "_in_collision", "safety_interventions", "footprint_voxels",
              "series", "_next_log", "_time_to", "wall_seconds", "kernel_seconds", "local_laws", "controller_time",
              "snapshots", "_next_snapshot", "energy")
    _SUPERVISOR_SKIP = ("sim", "curve", "_cubes", "_centres", "partition", "_by_rho", "_pair_dist")

    def state(self) -> dict:
        """Everything needed to continue this run exactly: field, agents, automaton, batteries, RNG."""
        st = {name: copy.deepcopy(getattr(self, name)) for name in self._STATE}
        st["Q"] = self.field.to_numpy()
        st["rng"] = self.rng.bit_generator.state
        if self.supervisor is not None:
            st["supervisor"] = {k: copy.deepcopy(v) for k, v in vars(self.supervisor).items()
                                if k not in self._SUPERVISOR_SKIP}
        return st

    def set_state(self, st: dict) -> None:
        """Restore a state produced by :meth:`state` on a simulation of the same scenario."""
        for name in self._STATE:
            setattr(self, name, copy.deepcopy(st[name]))
        self.field.load(st["Q"])
        self.rng.bit_generator.state = st["rng"]
        if self.supervisor is not None:
            for k, v in st["supervisor"].items():
                setattr(self.supervisor, k, copy.deepcopy(v))
            self.supervisor.before_kernel_partition_only()

    def checkpoint(self, path: str | Path) -> Path:
        """Write the state atomically (temp file, fsync, rename)."""
        from .results import atomic_write_bytes

        path = Path(path)
        payload = {"version": CHECKPOINT_VERSION, "scenario_name": self.scenario.name, "state": self.state()}
        atomic_write_bytes(path, pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL))
        return path

    def restore(self, path: str | Path) -> None:
        """Continue from a checkpoint written by :meth:`checkpoint`."""
        with open(path, "rb") as fh:
            payload = pickle.load(fh)
        if payload.get("version") != CHECKPOINT_VERSION:
            raise SimulationError(f"{path}: checkpoint version {payload.get('version')!r} is not "
                                  f"{CHECKPOINT_VERSION} (written by another taichi-cov version)")
        self.set_state(payload["state"])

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
        } | self._hybrid_summary()

    def _wall_breakdown(self) -> dict:
        """Where the stepping time went: the footprint kernel, the plug-ins, and the rest (Python)."""
        ctl = sum(total for total, _ in self.controller_time.values())
        wall = self.wall_seconds
        rest = max(0.0, wall - self.kernel_seconds - ctl)
        return {"kernel_seconds": self.kernel_seconds, "controller_seconds": ctl, "other_seconds": rest,
                "python_share": (wall - self.kernel_seconds) / wall if wall > 0 else None,
                "ms_per_step": 1e3 * wall / self.steps if self.steps else None}

    def _controller_summary(self) -> dict:
        sc = self.scenario
        out = {"local": sorted(set(self._law_names))}
        for role, (total, calls) in self.controller_time.items():
            out[f"{role}_mean_ms"] = 1e3 * total / calls if calls else None
            out[f"{role}_calls"] = calls
        if self.supervisor is not None:
            out["tracker"] = sorted({a.tracker or sc.tracker for a in sc.agents})
            out["mpc_fallbacks"] = int(sum(getattr(t, "fallbacks", 0) for t in self.supervisor.trackers))
        return out

    def _hybrid_summary(self) -> dict:
        if self.supervisor is None:
            return {}
        out = self.supervisor.summary()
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
