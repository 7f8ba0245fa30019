"""The team's state as arrays, one row per agent, owned by the :class:`~taichi_cov.step.simulation.Simulation`.

The step loop and the hybrid protocol read and update these arrays; neither holds the other.
Everything a run needs to continue exactly lives here (or in the simulation's metrics), so a
checkpoint is these arrays plus a few JSON-able scalars and records.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from ..model.modes import N_MODES, N_SUBWAYPOINTS, Mode


@dataclass(eq=False)
class AgentState:
    """Structure of arrays for N agents: pose, mode, battery, subdomain and the protocol's memory."""

    position: np.ndarray  #: (N, 3) p_i [m]
    yaw: np.ndarray  #: (N,) Ψ_i [rad]
    pitch: np.ndarray  #: (N,) Θ_i [rad]
    roll: np.ndarray  #: (N,) Φ_i [rad]
    mode: np.ndarray  #: (N,) int64, a :class:`Mode`
    airborne: np.ndarray  #: (N,) bool
    voltage: np.ndarray  #: (N,) V_i [V] (NaN under the local protocol: no battery)
    shell: np.ndarray  #: (N, 2) inner, outer radius of D_i in the shell norm (inner −1: the core)
    energy: np.ndarray  #: (N,) Γ over the whole run (eq. 49 integrand, applied inputs)
    # --- the hybrid protocol's memory (unused under the local protocol)
    target: np.ndarray  #: (N, 3) waypoint p_* of global mode
    target_yaw: np.ndarray  #: (N,) arrival yaw Ψ_* (eq. 51)
    cube: np.ndarray  #: (N,) int64 waypoint cube index, −1: none
    subwaypoints: np.ndarray  #: (N, 13, 3) the current scan's sub-waypoints
    has_subwaypoints: np.ndarray  #: (N,) bool: a scan was planned
    wp_index: np.ndarray  #: (N,) int64, 1-based current sub-waypoint
    yaw_swept: np.ndarray  #: (N,) yaw swept in the current ζ4 sweep [rad]
    gamma_acc: np.ndarray  #: (N,) Γ_i of eq. 49 since take-off
    last_speed: np.ndarray  #: (N,) speed over the last step [m/s] (watchdog)
    mode_time: np.ndarray  #: (N, N_MODES) seconds spent in each mode
    stranded: np.ndarray  #: (N,) bool: cut off away from O, out for good
    t_deploy: np.ndarray  #: (N,) take-off time of the pack in flight, NaN when none
    lifespan: np.ndarray  #: (N,) T_i of the pack in flight, NaN when none
    next_sortie: np.ndarray  #: (N,) int64 index of the agent's next sortie in the schedule
    # --- disturbances (issue 17; unused when the scenario has none)
    lost: np.ndarray  #: (N,) bool: lost (radio loss), out for good, never airborne again
    gust: np.ndarray  #: (N, 3) the agent's Ornstein–Uhlenbeck gust velocity [m/s], world frame
    sensor_off_until: np.ndarray  #: (N,) S_i is off while t < this [s] (sensor dropout)

    @classmethod
    def initial(cls, specs) -> "AgentState":
        """Every agent at its scenario pose, airborne, in local mode, on its whole domain."""
        n = len(specs)
        z = np.zeros(n)
        return cls(
            position=np.array([a.position for a in specs], dtype=np.float64).reshape(n, 3),
            yaw=np.array([a.yaw for a in specs], dtype=np.float64), pitch=z.copy(), roll=z.copy(),
            mode=np.full(n, int(Mode.LOCAL), dtype=np.int64), airborne=np.ones(n, dtype=bool),
            voltage=np.full(n, np.nan), shell=np.tile([-1.0, 1e30], (n, 1)), energy=z.copy(),
            target=np.zeros((n, 3)), target_yaw=z.copy(), cube=np.full(n, -1, dtype=np.int64),
            subwaypoints=np.zeros((n, N_SUBWAYPOINTS, 3)), has_subwaypoints=np.zeros(n, dtype=bool),
            wp_index=np.ones(n, dtype=np.int64), yaw_swept=z.copy(), gamma_acc=z.copy(), last_speed=z.copy(),
            mode_time=np.zeros((n, N_MODES)), stranded=np.zeros(n, dtype=bool), t_deploy=np.full(n, np.nan),
            lifespan=np.full(n, np.nan), next_sortie=np.zeros(n, dtype=np.int64), lost=np.zeros(n, dtype=bool),
            gust=np.zeros((n, 3)), sensor_off_until=np.full(n, -np.inf))

    @property
    def n(self) -> int:
        return len(self.yaw)

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of every array, by field name (checkpoints)."""
        return {f.name: getattr(self, f.name).copy() for f in fields(self)}

    def load(self, arrays: dict) -> None:
        """Overwrite every array in place from :meth:`arrays` output (same shapes and dtypes)."""
        for f in fields(self):
            cur = getattr(self, f.name)
            new = np.asarray(arrays[f.name])
            if new.shape != cur.shape:
                raise ValueError(f"state array {f.name!r} has shape {new.shape}, expected {cur.shape}")
            cur[...] = new.astype(cur.dtype, copy=False)


@dataclass(eq=False)
class TeamState:
    """The hybrid protocol's team-level memory: scalars and event records (all JSON-able)."""

    outer_agent: int = -1  #: the paper's i = 1 (its domain is all of D), −1: none
    lone_override: int = 0  #: steps on which a lone flier patrolled all of D
    watchdog_since: float | None = None  #: when every global-mode agent became slow
    watchdog_last_t: float = -np.inf
    watchdog_replans: int = 0
    plans: int = 0  #: waypoint plans (eq. 48–51)
    plan_seconds: float = 0.0  #: wall time spent planning waypoints (reported, never read by the protocol)
    landings: list = field(default_factory=list)
    strandings: list = field(default_factory=list)
    deployments: list = field(default_factory=list)
    losses: list = field(default_factory=list)  #: agent losses (issue 17), each with the state it re-timed from

    def to_dict(self) -> dict:
        import copy

        return {f.name: copy.deepcopy(getattr(self, f.name)) for f in fields(self)}

    def load(self, data: dict) -> None:
        import copy

        for f in fields(self):
            setattr(self, f.name, copy.deepcopy(data[f.name]))


class _Origin:
    """An agent spec at the origin (what :class:`BatchState` fills a row with before its team adopts it)."""

    position = (0.0, 0.0, 0.0)
    yaw = 0.0


class BatchState:
    """B teams' :class:`AgentState` arrays with a leading team axis, (B, N, …), owned here (issue 32, item 1;
    deviation 134). :meth:`row` is team b's :class:`AgentState` whose every array is a *view* of row b, so the
    per-team code (the protocol, the motion stage, checkpoints) reads and writes the batch in place, and a stage
    over all teams (:func:`taichi_cov.step.teams.step_teams`) reads the (B, N, …) arrays at once. A single
    simulation is a batch of one. Nothing may rebind a row's array (``st.x = …``): every write is in place
    (``st.x[...] = …``, :meth:`AgentState.load`); ``tests/system/test_batch_state.py`` pins it."""

    def __init__(self, n_teams: int, n_agents: int) -> None:
        if not (int(n_teams) >= 1 and int(n_agents) >= 1):
            raise ValueError(f"BatchState: n_teams = {n_teams}, n_agents = {n_agents}: expected integers >= 1")
        self.n_teams, self.n_agents = int(n_teams), int(n_agents)
        tmpl = AgentState.initial([_Origin] * self.n_agents)
        self.arrays: dict[str, np.ndarray] = {}
        for f in fields(AgentState):
            a = getattr(tmpl, f.name)
            self.arrays[f.name] = np.repeat(a[None], self.n_teams, axis=0)  # C-contiguous: row b is contiguous
        self._rows = [self._make_row(b) for b in range(self.n_teams)]
        #: values derived from the teams for the batch's stages (e.g. their stacked take-off schedules), refreshed
        #: by their users when a team's source object changes; never part of a checkpoint
        self.derived: dict = {}

    def _make_row(self, b: int) -> AgentState:
        st = AgentState(**{name: arr[b] for name, arr in self.arrays.items()})
        st.batch, st.batch_row = self, b  # plain attributes (not dataclass fields: the checkpoint is unchanged)
        return st

    def row(self, b: int) -> AgentState:
        """Team b's state: views of row b of every array (the same object on every call)."""
        return self._rows[b]

    def __getattr__(self, name: str) -> np.ndarray:
        """The (B, N, …) array of an :class:`AgentState` field by its name (``batch.position``)."""
        arrays = self.__dict__.get("arrays")
        if arrays is not None and name in arrays:
            return arrays[name]
        raise AttributeError(name)

    def is_view(self, st: AgentState, b: int) -> bool:
        """Whether every array of ``st`` is still row b of this batch (no array rebound)."""
        return all(getattr(st, name) is not None and np.shares_memory(getattr(st, name), arr[b])
                   and getattr(st, name).__array_interface__["data"][0] == arr[b].__array_interface__["data"][0]
                   and getattr(st, name).shape == arr[b].shape for name, arr in self.arrays.items())


def batch_of(st: AgentState) -> "tuple[BatchState, int] | tuple[None, int]":
    """(the batch ``st`` is a row of, its row), or (None, 0) for a state of its own (``AgentState.initial``)."""
    return getattr(st, "batch", None), getattr(st, "batch_row", 0)
