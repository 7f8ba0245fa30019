"""The interfaces a controller plug-in implements, and the read-only views it is given (this module); the
registry that finds plug-ins by entry point (:mod:`.registry`) and the checker (:mod:`.checker`).

A view holds what the paper's Assumption 1 grants agent i: its own state, every agent's
state and voltage, and its own augmented coverage integrals. Controllers return body-frame
commands ``(u, v, w, s)``; the core saturates them at U_max and the yaw-rate limit.

How a plug-in is constructed (both roles; :func:`taichi_cov.control.registry.construct`): once per agent,
as ``cls(spec)`` when the scenario has no ``[settings.<name>]`` table, and as ``cls(spec, settings)``
with the table (a dict of TOML values) when it has one — a plug-in without settings may declare
``__init__(self, spec)`` only, and a settings table for it is then refused. To reject its settings a
plug-in raises :class:`SettingsError` (a ``ValueError``); anything else its constructor raises is
reported as the plug-in's own error. ``taichi_cov.check_controller(name)`` checks all of this.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from ..errors import PluginError, SettingsError  # noqa: F401 - SettingsError re-exported for plug-in authors
from ..scenario import AgentSpec


@dataclass(frozen=True)
class LocalView:
    """What a local-coverage law sees at one step (eq. 16–21 on agent i's augmented map Q̂_i)."""

    agent: int
    time: float
    position: np.ndarray  # (3,)
    yaw: float
    a: np.ndarray  # (6,) a_i0 .. a_i5, volume integrals
    e_hat: float  # ê_i on Q (eq. 12)
    e_hat_aug: float  # ê_i on Q̂_i
    positions: np.ndarray  # (N, 3) every agent
    voltages: np.ndarray  # (N,)
    spec: AgentSpec


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _zeros_team(m: int) -> np.ndarray:
    """The ``team`` of a call for one team: M zeros, read-only."""
    t = np.zeros(m, dtype=np.int64)
    t.setflags(write=False)
    return t


def _teams_of(lengths: "Sequence[int]") -> np.ndarray:
    """The ``team`` of a call for several teams: team b's index repeated for its rows, read-only."""
    t = np.repeat(np.arange(len(lengths), dtype=np.int64), np.asarray(lengths, dtype=np.int64))
    t.setflags(write=False)
    return t


@dataclass(frozen=True)
class LocalViews(Sequence[LocalView]):
    """M local-mode agents' views as arrays (what ``command_batch`` gets); ``views[k]`` is agent k's LocalView.

    A plug-in may index or iterate it like a list of views, or read the arrays at once. ``team[k]`` is the
    team of row k (0 in a call for one team). Only a plug-in that sets ``pure_batch = True`` is called with
    the rows of several teams at once (T teams of one layout, stepped together; docs/deviations.md 123):
    then ``positions`` is (T, N, 3) and ``voltages`` (T, N), row k's team's being ``positions[team[k]]``
    (``views[k]`` picks it), and ``agent[k]`` is row k's agent within its team.
    """

    agent: np.ndarray  # (M,) agent indices
    time: float
    position: np.ndarray  # (M, 3)
    yaw: np.ndarray  # (M,)
    a: np.ndarray  # (M, 6)
    e_hat: np.ndarray  # (M,)
    e_hat_aug: np.ndarray  # (M,)
    positions: np.ndarray  # (N, 3) every agent
    voltages: np.ndarray  # (N,)
    specs: tuple  # (N,) every agent's AgentSpec: agent k's is specs[agent[k]]
    team: "np.ndarray | None" = None  # (M,) each row's team (None given: all 0); positions (T, N, 3) when T > 1

    def __post_init__(self) -> None:
        if self.team is None:
            object.__setattr__(self, "team", _zeros_team(len(self.agent)))

    def __len__(self) -> int:
        return len(self.agent)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[j] for j in range(*k.indices(len(self)))]
        positions, voltages = self.positions, self.voltages
        if np.ndim(positions) == 3:  # several teams' rows: row k's team's agents
            positions, voltages = positions[int(self.team[k])], voltages[int(self.team[k])]
        return LocalView(int(self.agent[k]), self.time, self.position[k], float(self.yaw[k]), self.a[k],
                         float(self.e_hat[k]), float(self.e_hat_aug[k]), positions, voltages,
                         self.specs[int(self.agent[k])])

    def __iter__(self) -> Iterator[LocalView]:
        return (self[k] for k in range(len(self)))

    @classmethod
    def of(cls, views: "Sequence[LocalView]") -> "LocalViews":
        """The batch for a list of views (or the batch itself)."""
        if isinstance(views, cls):
            return views
        views = list(views)
        if not views:
            return cls(np.zeros(0, dtype=np.int64), 0.0, np.zeros((0, 3)), np.zeros(0), np.zeros((0, 6)), np.zeros(0),
                       np.zeros(0), np.zeros((0, 3)), np.zeros(0), ())
        v0 = views[0]
        agents = np.array([v.agent for v in views], dtype=np.int64)
        specs = [None] * max(len(v0.positions), int(agents.max()) + 1)
        for v in views:
            specs[v.agent] = v.spec
        return cls(agents, float(v0.time),
                   _frozen([v.position for v in views]).reshape(-1, 3), _frozen([v.yaw for v in views]),
                   _frozen([v.a for v in views]).reshape(-1, 6), _frozen([v.e_hat for v in views]),
                   _frozen([v.e_hat_aug for v in views]), _frozen(v0.positions), _frozen(v0.voltages),
                   tuple(specs))


def concatenate_local_views(parts: "Sequence[LocalViews]") -> LocalViews:
    """One batch of T teams' rows, in order, ``team`` their index in ``parts`` (deviation 123): the teams share
    the time, the agents' specs and the team size N; ``positions`` (T, N, 3) and ``voltages`` (T, N) stack theirs."""
    v0 = parts[0]
    cat = lambda name: _frozen(np.concatenate([getattr(v, name) for v in parts]))  # noqa: E731
    agent = np.concatenate([v.agent for v in parts]).astype(np.int64)
    return LocalViews(agent=agent, time=v0.time, position=cat("position"), yaw=cat("yaw"), a=cat("a"),
                      e_hat=cat("e_hat"), e_hat_aug=cat("e_hat_aug"),
                      positions=_frozen(np.stack([v.positions for v in parts])),
                      voltages=_frozen(np.stack([v.voltages for v in parts])), specs=v0.specs,
                      team=_teams_of([len(v) for v in parts]))


#: the integrals a_i1, a_i2, a_i3, a_i5 that the paper's law (eq. 39a–d) maps to u, v, w, s
GRADIENT_COLUMNS = (1, 2, 3, 5)


@dataclass(frozen=True)
class LinearLocalLaw:
    """A local law that is a fixed linear map of the integrals a_i: command c is
    ``gains[c] * a[a_columns[c]]`` for (u, v, w, s) (eq. 39a–d is gains (k_u, k_v, k_w, k_s) on a_i1, a_i2,
    a_i3, a_i5).

    What a local law's optional ``compiled_form()`` returns: a declaration the core can evaluate inside
    the footprint kernel, where the a_i are summed, without a host round trip. :func:`linear_local_commands`
    is its NumPy reference, and must equal the law's ``command_batch``.
    """

    gains: tuple  # (4,) floats: the factor of each command
    a_columns: tuple = GRADIENT_COLUMNS  # (4,) ints in 0..5: the a_i column each command reads

    def __post_init__(self) -> None:
        gains = tuple(float(g) for g in self.gains)
        cols = tuple(self.a_columns)
        if len(gains) != 4 or not all(np.isfinite(gains)):
            raise ValueError(f"gains = {self.gains!r}: must be 4 finite numbers (u, v, w, s)")
        if len(cols) != 4 or not all(isinstance(c, (int, np.integer)) and not isinstance(c, bool) and 0 <= c <= 5
                                     for c in cols):
            raise ValueError(f"a_columns = {self.a_columns!r}: must be 4 integers in 0..5 (a_i0 .. a_i5)")
        object.__setattr__(self, "gains", gains)
        object.__setattr__(self, "a_columns", tuple(int(c) for c in cols))


def linear_local_commands(a: np.ndarray, gains, a_columns=GRADIENT_COLUMNS) -> np.ndarray:
    """(M, 4) commands ``gains * a[:, a_columns]`` of a :class:`LinearLocalLaw` for M agents' integrals
    ``a`` (M, 6); ``gains`` (4,) for all or (M, 4) per agent (eq. 39a–d for the paper's law)."""
    return np.asarray(gains, dtype=np.float64) * np.asarray(a, dtype=np.float64)[:, list(a_columns)]


@runtime_checkable
class LocalLaw(Protocol):
    """Role ``"local"``: the local-coverage law (eq. 23 / 26 / 39).

    Constructed as ``cls(spec)`` or ``cls(spec, settings)`` (see the module docstring). Optionally
    ``command_batch(views: LocalViews) -> (M, 4)``, the same as ``command`` for M agents at once (to
    1e-9 relative): the step uses it for all local-mode agents whose law is this plug-in with the same
    settings. ``LocalViews`` behaves as a list of views and also holds them as arrays.
    Optionally ``compiled_form() -> LinearLocalLaw``, where the law is a fixed linear map of the a_i
    (the same numbers as ``command_batch``): the core may then evaluate it without calling the plug-in.
    """

    role: str  #: "local"

    def __init__(self, spec: AgentSpec, settings: Mapping[str, Any] | None = None) -> None: ...

    def command(self, view: LocalView) -> np.ndarray: ...


@dataclass(frozen=True)
class TrackerView:
    """What a waypoint tracker sees at one step: agent i, its target and its M airborne neighbours."""

    position: np.ndarray  # (3,) p_i
    yaw: float  # Ψ_i
    target: np.ndarray  # (3,) p_*
    target_yaw: float | None  # Ψ_*, or None: do not steer yaw (s = 0)
    others: np.ndarray  # (M, 3) neighbour positions p_j
    r_self: float  # r_i
    r_others: np.ndarray  # (M,) r_j
    sensing_range: float  # R_i (bump support)
    u_max: float  # U_max
    yaw_rate_max: float
    yaw_gain: float
    r_z_fraction: float  # R_z = r_sum + r_z_fraction (R_i − r_sum), per pair, in (0, 1)
    slow_radius: float  # arrival softening radius (0: pure eq. 55)
    roll: float = 0.0  # Φ_i
    pitch: float = 0.0  # Θ_i


@dataclass(frozen=True)
class TrackerViews(Sequence[TrackerView]):
    """M tracking agents' views as arrays (what ``command_batch`` gets); ``views[k]`` is agent k's TrackerView.

    Neighbours are stored flat: agent k's are rows ``offsets[k]:offsets[k + 1]`` of ``others`` and
    ``r_others`` (``owner`` gives each row's k). ``steer[k]`` is False where ``target_yaw`` is None.
    ``team[k]`` is row k's team (0 in a call for one team; a ``pure_batch`` tracker gets the rows of
    several teams in one call, each row's neighbours its own team's: docs/deviations.md 123).
    """

    position: np.ndarray  # (M, 3)
    yaw: np.ndarray  # (M,)
    target: np.ndarray  # (M, 3)
    target_yaw: np.ndarray  # (M,), 0 where not steering
    steer: np.ndarray  # (M,) bool
    others: np.ndarray  # (P, 3)
    r_others: np.ndarray  # (P,)
    owner: np.ndarray  # (P,) int
    offsets: np.ndarray  # (M + 1,) int
    r_self: np.ndarray  # (M,)
    sensing_range: np.ndarray
    u_max: np.ndarray
    yaw_rate_max: np.ndarray
    yaw_gain: np.ndarray
    r_z_fraction: np.ndarray
    slow_radius: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    team: "np.ndarray | None" = None  # (M,) each row's team (None given: all 0)

    def __post_init__(self) -> None:
        if self.team is None:
            object.__setattr__(self, "team", _zeros_team(len(self.yaw)))

    def __len__(self) -> int:
        return len(self.yaw)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[j] for j in range(*k.indices(len(self)))]
        a, b = int(self.offsets[k]), int(self.offsets[k + 1])
        return TrackerView(position=self.position[k], yaw=float(self.yaw[k]), target=self.target[k],
                           target_yaw=float(self.target_yaw[k]) if self.steer[k] else None,
                           others=self.others[a:b], r_self=float(self.r_self[k]), r_others=self.r_others[a:b],
                           sensing_range=float(self.sensing_range[k]), u_max=float(self.u_max[k]),
                           yaw_rate_max=float(self.yaw_rate_max[k]), yaw_gain=float(self.yaw_gain[k]),
                           r_z_fraction=float(self.r_z_fraction[k]), slow_radius=float(self.slow_radius[k]),
                           roll=float(self.roll[k]), pitch=float(self.pitch[k]))

    def __iter__(self) -> Iterator[TrackerView]:
        return (self[k] for k in range(len(self)))

    @classmethod
    def of(cls, views: "Sequence[TrackerView]") -> "TrackerViews":
        """The batch for a list of views (or the batch itself)."""
        if isinstance(views, cls):
            return views
        views = list(views)
        others = [np.asarray(v.others, dtype=np.float64).reshape(-1, 3) for v in views]
        counts = np.array([len(o) for o in others], dtype=np.int64)
        r_o = [np.broadcast_to(np.asarray(v.r_others, dtype=np.float64), (k,)) for v, k in zip(views, counts)]
        col = lambda name: _frozen([getattr(v, name) for v in views])  # noqa: E731
        steer = np.array([v.target_yaw is not None for v in views], dtype=bool)
        return cls(position=_frozen([np.asarray(v.position, dtype=np.float64).reshape(3) for v in views]).reshape(-1, 3),
                   yaw=col("yaw"),
                   target=_frozen([np.asarray(v.target, dtype=np.float64).reshape(3) for v in views]).reshape(-1, 3),
                   target_yaw=_frozen([v.target_yaw if v.target_yaw is not None else 0.0 for v in views]),
                   steer=steer, others=_frozen(np.concatenate(others) if others else np.zeros((0, 3))),
                   r_others=_frozen(np.concatenate(r_o) if r_o else np.zeros(0)),
                   owner=np.repeat(np.arange(len(views)), counts),
                   offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                   r_self=col("r_self"), sensing_range=col("sensing_range"), u_max=col("u_max"),
                   yaw_rate_max=col("yaw_rate_max"), yaw_gain=col("yaw_gain"), r_z_fraction=col("r_z_fraction"),
                   slow_radius=col("slow_radius"), roll=col("roll"), pitch=col("pitch"))


def concatenate_tracker_views(parts: "Sequence[TrackerViews]", teams: bool = False) -> TrackerViews:
    """One batch of several batches' agents, in order (each agent's neighbours stay its own, in their order);
    ``teams``: each part is a team, ``team`` its index in ``parts`` (deviation 123), else the parts' own."""
    m = np.cumsum([0] + [len(v) for v in parts])
    p = np.cumsum([0] + [len(v.owner) for v in parts])
    cat = lambda name: _frozen(np.concatenate([getattr(v, name) for v in parts]))  # noqa: E731
    fields = {name: cat(name) for name in ("position", "yaw", "target", "target_yaw", "steer", "others", "r_others",
                                            "r_self", "sensing_range", "u_max", "yaw_rate_max", "yaw_gain",
                                            "r_z_fraction", "slow_radius", "roll", "pitch")}
    owner = np.concatenate([v.owner + m[k] for k, v in enumerate(parts)])
    offsets = np.concatenate([[0]] + [v.offsets[1:] + p[k] for k, v in enumerate(parts)]).astype(np.int64)
    team = _teams_of([len(v) for v in parts]) if teams else np.concatenate([v.team for v in parts])
    return TrackerViews(owner=owner, offsets=offsets, team=team, **fields)


@runtime_checkable
class Tracker(Protocol):
    """Role ``"tracker"``: drives the agent to a waypoint while avoiding the others (eq. 52–56).

    Constructed as ``cls(spec)`` or ``cls(spec, settings)`` (see the module docstring). Optionally
    ``command_batch(views: TrackerViews) -> (M, 4)``, the same as ``command`` for M agents at once (to
    1e-9 relative): the step uses it for all agents whose tracker is this plug-in with the same
    settings. ``TrackerViews`` behaves as a list of views and also holds them as arrays
    (``TrackerViews.of(list)`` converts a list).
    """

    role: str  #: "tracker"

    def __init__(self, spec: AgentSpec, settings: Mapping[str, Any] | None = None) -> None: ...

    def command(self, view: TrackerView) -> np.ndarray: ...


def _short(c, limit: int = 120) -> str:
    """A plug-in's return value for a message: its repr, cut to ``limit`` characters (huge arrays, generators)."""
    import reprlib

    r = reprlib.Repr()
    r.maxstring, r.maxother, r.maxlist, r.maxtuple = limit, limit, 6, 6
    big = isinstance(c, np.ndarray) and c.size > 8
    try:
        text = np.array2string(c, threshold=8, edgeitems=2) if big else r.repr(c) if not isinstance(
            c, np.ndarray) else repr(c)
    except Exception:  # noqa: BLE001 - a value whose repr fails is still named by its type
        text = f"<{type(c).__name__}>"
    text = " ".join(text.split())
    if big:
        text = f"an array of shape {c.shape} and dtype {c.dtype}: {text}"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _as_floats(c) -> np.ndarray | None:
    """``c`` as a float64 array (no copy of a float64 ndarray), or None when it is not real numbers."""
    if c is None or isinstance(c, (str, bytes)) or not hasattr(c, "__len__") and not isinstance(c, np.ndarray):
        return None  # strings, generators, iterators, scalars: not 4 numbers
    try:
        raw = c if isinstance(c, np.ndarray) else np.asarray(c)
        if raw.dtype.kind not in "biufO" or raw.dtype.fields is not None:
            return None  # complex, structured, strings: never silently cast (an imaginary part dropped; issue 24)
        return raw.astype(np.float64, copy=False)
    except (TypeError, ValueError, OverflowError, RecursionError):
        return None


def checked_command(name: str, c, whose: str = "", when: str = "") -> np.ndarray:
    """A plug-in's ``command`` result as 4 finite float64 numbers, or a PluginError naming the plug-in (and,
    from a run, ``whose``: its role and agent, ``when``: the time and step)."""
    arr = _as_floats(c)
    if arr is None or arr.shape != (4,) or not np.all(np.isfinite(arr)):
        who = f" ({whose})" if whose else ""
        raise PluginError(f"controller {name!r}{who} returned {_short(c)}: expected 4 finite numbers (u, v, w, s)"
                          + (f" {when}" if when else ""))
    return arr


def checked_commands(name: str, c, m: int, whose: str = "", when: str = "", agents=None) -> np.ndarray:
    """A plug-in's ``command_batch`` result as an (m, 4) finite float64 array, or a PluginError (``agents``:
    the agent of each row, to name the one with a bad row)."""
    who = f" ({whose})" if whose else ""
    at = f" {when}" if when else ""
    arr = _as_floats(c)
    if arr is None or arr.shape != (m, 4):
        got = "" if arr is None else f" (shape {arr.shape})"
        raise PluginError(f"controller {name!r}{who} returned {_short(c)}{got} from command_batch: expected a "
                          f"({m}, 4) array of (u, v, w, s){at}")
    bad = ~np.all(np.isfinite(arr), axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        row = f"row {k}" if agents is None else f"row {k}, agent {int(agents[k])}"
        raise PluginError(f"controller {name!r}{who} returned {arr[k]!r} from command_batch ({row}): expected 4 "
                          f"finite numbers (u, v, w, s){at}")
    return arr
