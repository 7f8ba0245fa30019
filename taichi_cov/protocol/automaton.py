"""The hybrid automaton of Appendix 6.1: modes, the twelve guards of E, and the watchdog.

Every guard is a pure function of a :class:`GuardInput` snapshot (what the simulation measured
for agent i this step) and the :class:`Guards` thresholds.  ``in_subdomain`` is the paper's
domain condition ``(i = 1 ∧ p_i ∈ D) ∨ (i ∈ {2..N-1} ∧ ‖p_i‖ <= R_{i-1}) ∨ (i = i_cr ∧ ‖p_i‖ <=
R_cr)`` (see :meth:`taichi_cov.protocol.partition.Partition.in_subdomain`); ``is_outer_agent`` marks the
paper's i = 1, which has no edge into ζ2 (Appendix 6.1's note).

:func:`next_mode` takes at most one edge per call.  Priority: subdomain transfer first (safety
wins; as printed the transfer guards need ``¬in_subdomain`` and all others ``in_subdomain``, so
this order only matters if a guard is changed), then the edges that leave a finished scan
(G(ζ3,ζ1), G(ζ3,ζ0)) before sub-waypoint capture G(ζ3,ζ4), which can hold at the same time; the
remaining pairs out of a mode are mutually exclusive (they split on ``|ê_i| < ε1``).  Ground mode (on the pad at O) lies outside the paper's automaton: it is left by
the deployment schedule, not by a guard, and an agent takes off in ζ0 (the paper's initial set).
Counters: the caller sets ``wp = 1`` on G(ζ1,ζ3), zeroes ``yaw_swept`` on G(ζ3,ζ4) and advances
``wp`` on G(ζ4,ζ3); :func:`scan_counters_after` does exactly that.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Callable, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..model.kinematics import wrap_angle  # re-exported: guards take wrapped yaw errors
from ..model.modes import EDGE_NAMES, MODE_NAMES, N_MODES, Mode  # noqa: F401 - MODE_NAMES: the protocol's vocabulary

TWO_PI = 2.0 * math.pi






@dataclass(frozen=True)
class Guards:
    """Guard thresholds ε1, ε2, ε3 (defaults: the paper's Table 1) and the yaw step dΨ."""

    eps1: float = 3.7  #: ε1, threshold on |ê_i| (eq. 47)
    eps2: float = 0.2  #: ε2, position capture distance [m]
    eps3: float = 0.3  #: ε3, yaw capture tolerance [rad]
    dpsi: float = 0.0  #: dΨ of G(ζ4,ζ3): the sweep ends at 2π - dΨ [rad]

    def __post_init__(self) -> None:
        for name in ("eps1", "eps2", "eps3"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Guards.{name} = {v!r} is out of range; allowed: finite and > 0")
        if not (0.0 <= self.dpsi < TWO_PI):
            raise ValueError(f"Guards.dpsi = {self.dpsi!r} is out of range; allowed: 0 <= dpsi < 2π")


@dataclass(frozen=True)
class GuardInput:
    """What the guards of agent i read at one instant; or, with (N,) arrays, of N agents at once.

    Every guard is written with element-wise operators, so the same function evaluates one agent
    (scalars) or the whole team in one pass (arrays of equal length).
    """

    e_hat: float  #: ê_i(t) of eq. 12
    in_subdomain: bool  #: the paper's domain condition (module docstring)
    dist_to_target: float = math.inf  #: ‖p_i - p_*,i‖: waypoint (ζ1) or current sub-waypoint (ζ3) [m]
    yaw_error: float = 0.0  #: Ψ_i - Ψ_*,i wrapped to (-π, π] [rad]
    wp_index: int = 1  #: 1-based current sub-waypoint; > n_subwaypoints once all are scanned
    n_subwaypoints: int = 13  #: sub-waypoints per scan (§3.4)
    yaw_swept: float = 0.0  #: yaw swept since the last G(ζ3,ζ4) instant [rad]
    is_outer_agent: bool = False  #: the paper's i = 1, whose domain is all of D

    def __post_init__(self) -> None:
        if not np.all(np.isfinite(self.e_hat)):
            raise ValueError(f"GuardInput.e_hat = {self.e_hat!r} is out of range; allowed: finite")
        if not np.all(np.asarray(self.dist_to_target) >= 0):
            raise ValueError(f"GuardInput.dist_to_target = {self.dist_to_target!r} is out of range; allowed: >= 0 m")
        ye = np.asarray(self.yaw_error)
        if not np.all((-math.pi < ye) & (ye <= math.pi)):
            raise ValueError(f"GuardInput.yaw_error = {self.yaw_error!r} is out of range; allowed: (-π, π] "
                             "(wrap it with wrap_angle)")
        if self.n_subwaypoints < 1:
            raise ValueError(f"GuardInput.n_subwaypoints = {self.n_subwaypoints!r} is out of range; allowed: >= 1")
        if not np.all(np.asarray(self.wp_index) >= 1):
            raise ValueError(f"GuardInput.wp_index = {self.wp_index!r} is out of range; allowed: >= 1 (1-based)")
        ys = np.asarray(self.yaw_swept)
        if not np.all((ys >= 0) & np.isfinite(ys)):
            raise ValueError(f"GuardInput.yaw_swept = {self.yaw_swept!r} is out of range; allowed: finite and >= 0 rad")


def _outside(x: GuardInput) -> bool:
    # (i ∈ {2..N-1} ∧ ‖p_i‖ > R_{i-1}) ∨ (i = i_cr ∧ ‖p_i‖ > R_cr): never for i = 1
    return np.logical_not(x.is_outer_agent) & np.logical_not(x.in_subdomain)


def _at_pose(x: GuardInput, g: Guards) -> bool:
    return (x.dist_to_target < g.eps2) & (np.abs(x.yaw_error) < g.eps3)


def _slow(x: GuardInput, g: Guards) -> bool:
    return np.abs(x.e_hat) < g.eps1  # eq. 47


def _scan_done(x: GuardInput) -> bool:
    return x.wp_index > x.n_subwaypoints  # "wp > 13"


def g_local_to_global(x: GuardInput, g: Guards) -> bool:
    """G(ζ0,ζ1): |ê_i| < ε1 inside the subdomain."""
    return _slow(x, g) & x.in_subdomain


def g_global_to_local(x: GuardInput, g: Guards) -> bool:
    """G(ζ1,ζ0): at the waypoint pose, |ê_i| >= ε1, inside the subdomain."""
    return _at_pose(x, g) & np.logical_not(_slow(x, g)) & x.in_subdomain


def g_global_to_transfer(x: GuardInput, g: Guards) -> bool:
    """G(ζ1,ζ2): outside the subdomain (never for the outer agent)."""
    return _outside(x)


def g_local_to_transfer(x: GuardInput, g: Guards) -> bool:
    """G(ζ0,ζ2): outside the subdomain (never for the outer agent)."""
    return _outside(x)


def g_transfer_to_local(x: GuardInput, g: Guards) -> bool:
    """G(ζ2,ζ0): inside the subdomain (for the outer agent: inside D)."""
    return x.in_subdomain


def g_global_to_scan_move(x: GuardInput, g: Guards) -> bool:
    """G(ζ1,ζ3): at the waypoint pose, |ê_i| < ε1, inside the subdomain."""
    return _at_pose(x, g) & _slow(x, g) & x.in_subdomain


def g_scan_move_to_global(x: GuardInput, g: Guards) -> bool:
    """G(ζ3,ζ1): all sub-waypoints scanned, |ê_i| < ε1, inside the subdomain."""
    return _scan_done(x) & _slow(x, g) & x.in_subdomain


def g_scan_move_to_transfer(x: GuardInput, g: Guards) -> bool:
    """G(ζ3,ζ2): outside the subdomain (never for the outer agent)."""
    return _outside(x)


def g_scan_move_to_local(x: GuardInput, g: Guards) -> bool:
    """G(ζ3,ζ0): all sub-waypoints scanned, |ê_i| >= ε1, inside the subdomain."""
    return _scan_done(x) & np.logical_not(_slow(x, g)) & x.in_subdomain


def g_scan_move_to_scan_yaw(x: GuardInput, g: Guards) -> bool:
    """G(ζ3,ζ4): within ε2 of the current sub-waypoint, inside the subdomain."""
    return (x.dist_to_target < g.eps2) & x.in_subdomain


def g_scan_yaw_to_scan_move(x: GuardInput, g: Guards) -> bool:
    """G(ζ4,ζ3): one revolution done, Ψ = Ψ(t_G(ζ3,ζ4)) - dΨ, i.e. swept >= 2π - dΨ; inside."""
    return (x.yaw_swept >= TWO_PI - g.dpsi) & x.in_subdomain


def g_scan_yaw_to_transfer(x: GuardInput, g: Guards) -> bool:
    """G(ζ4,ζ2): outside the subdomain (never for the outer agent)."""
    return _outside(x)


GuardFn = Callable[[GuardInput, Guards], bool]

#: The paper's edge set E with its guards, per source mode in evaluation (priority) order (the names:
#: :data:`taichi_cov.model.modes.EDGE_NAMES`)
EDGES: Mapping[Mode, tuple[tuple[Mode, GuardFn], ...]] = MappingProxyType({
    src: tuple((dst, globals()[name]) for dst, name in edges) for src, edges in EDGE_NAMES.items()})


def next_mode(mode: Mode, x: GuardInput, guards: Guards) -> Mode:
    """The mode after evaluating ``mode``'s outgoing edges in priority order (at most one edge)."""
    for target, guard in EDGES[Mode(mode)]:
        if guard(x, guards):
            return target
    return Mode(mode)


_EDGE_LIST = tuple((int(m), e) for m, e in EDGES.items())


def next_modes(mode: np.ndarray, x: GuardInput, guards: Guards) -> np.ndarray:
    """:func:`next_mode` for N agents at once: ``mode`` (N,) ints, ``x`` a GuardInput of (N,) arrays.

    Each source mode's guards are evaluated once, on the whole team, in the same priority order.
    """
    mode = np.asarray(mode)
    new = mode.copy()
    present = np.bincount(mode, minlength=N_MODES)
    for src, edges in _EDGE_LIST:
        if not edges or not present[src]:
            continue
        todo = mode == src
        for target, guard in edges:
            hit = todo & guard(x, guards)
            new[hit] = int(target)
            todo &= ~hit
    return new


def scan_counters_after(old: Mode, new: Mode, wp_index: int, yaw_swept: float) -> tuple[int, float]:
    """(wp_index, yaw_swept) after the edge old -> new (§3.4): reset on entry, advance per sub-waypoint."""
    if old == Mode.GLOBAL and new == Mode.SCAN_MOVE:
        return 1, 0.0
    if old == Mode.SCAN_MOVE and new == Mode.SCAN_YAW:
        return wp_index, 0.0  # t_G(ζ3,ζ4): the sweep starts here
    if old == Mode.SCAN_YAW and new == Mode.SCAN_MOVE:
        return wp_index + 1, 0.0
    return wp_index, yaw_swept


def watchdog_update(since: float | None, last_t: float, t: float, speeds_of_global_agents: ArrayLike,
                    hold_time: float, min_speed: float, min_agents: int = 2) -> tuple[bool, float | None, float]:
    """One watchdog tick as a pure function: (re-plan due, new ``since``, new ``last_t``); see :class:`Watchdog`."""
    if not t >= last_t:
        raise ValueError(f"Watchdog.update: t = {t!r} is out of range; allowed: >= the previous t = {last_t!r}")
    sp = np.asarray(speeds_of_global_agents, dtype=np.float64).ravel()
    if sp.size < min_agents or not np.all(sp < min_speed):
        return False, None, t
    if since is None:
        since = t
    if t - since >= hold_time:
        return True, t, t  # re-arm
    return False, since, t


class Watchdog:
    """Deadlock detector (§3.2): fires when every global-mode agent has been slower than
    ``min_speed`` for ``hold_time`` (then the simulation re-plans).

    State lives in the instance only; after firing it re-arms, so a persisting deadlock fires
    again after another ``hold_time``.  Needs at least ``min_agents`` agents in global mode
    (the paper: "the motion of multiple agents in the global coverage mode has halted").
    """

    __slots__ = ("hold_time", "min_speed", "min_agents", "_since", "_last_t")

    def __init__(self, hold_time: float, min_speed: float, min_agents: int = 2) -> None:
        if not (math.isfinite(hold_time) and hold_time > 0):
            raise ValueError(f"Watchdog.hold_time = {hold_time!r} is out of range; allowed: finite and > 0 s")
        if not (math.isfinite(min_speed) and min_speed >= 0):
            raise ValueError(f"Watchdog.min_speed = {min_speed!r} is out of range; allowed: finite and >= 0 m/s")
        if min_agents < 1:
            raise ValueError(f"Watchdog.min_agents = {min_agents!r} is out of range; allowed: >= 1")
        self.hold_time = float(hold_time)
        self.min_speed = float(min_speed)
        self.min_agents = int(min_agents)
        self._since: float | None = None
        self._last_t = -math.inf

    def reset(self) -> None:
        """Forget the current halt."""
        self._since = None

    def update(self, t: float, speeds_of_global_agents: ArrayLike | Sequence[float]) -> bool:
        """Feed time t and the speeds of the agents now in global mode; True when a re-plan is due."""
        fire, self._since, self._last_t = watchdog_update(self._since, self._last_t, t, speeds_of_global_agents,
                                                          self.hold_time, self.min_speed, self.min_agents)
        return fire
