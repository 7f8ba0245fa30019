"""The interfaces a controller plug-in implements, and the read-only views it is given.

A view holds what the paper's Assumption 1 grants agent i: its own state, every agent's
state and voltage, and its own augmented coverage integrals. Controllers return body-frame
commands ``(u, v, w, s)``; the core saturates them at U_max and the yaw-rate limit.

How a plug-in is constructed (both roles; :func:`taichi_cov.plugins.construct`): once per agent,
as ``cls(spec)`` when the scenario has no ``[settings.<name>]`` table, and as ``cls(spec, settings)``
with the table (a dict of TOML values) when it has one — a plug-in without settings may declare
``__init__(self, spec)`` only, and a settings table for it is then refused. To reject its settings a
plug-in raises :class:`SettingsError` (a ``ValueError``); anything else its constructor raises is
reported as the plug-in's own error. ``taichi_cov.check_controller(name)`` checks all of this.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from .errors import PluginError, SettingsError  # noqa: F401 - SettingsError re-exported for plug-in authors
from .scenario import AgentSpec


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


@runtime_checkable
class LocalLaw(Protocol):
    """Role ``"local"``: the local-coverage law (eq. 23 / 26 / 39).

    Constructed as ``cls(spec)`` or ``cls(spec, settings)`` (see the module docstring). Optionally
    ``command_batch(views: list[LocalView]) -> (M, 4)``, the same as ``command`` for M agents at once
    (to 1e-9 relative): the step uses it for all local-mode agents whose law is this plug-in with the
    same settings.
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


@runtime_checkable
class Tracker(Protocol):
    """Role ``"tracker"``: drives the agent to a waypoint while avoiding the others (eq. 52–56).

    Constructed as ``cls(spec)`` or ``cls(spec, settings)`` (see the module docstring). Optionally
    ``command_batch(views: list[TrackerView]) -> (M, 4)``, the same as ``command`` for M agents at
    once (to 1e-9 relative): the step uses it for all agents whose tracker is this plug-in with the
    same settings.
    """

    role: str  #: "tracker"

    def __init__(self, spec: AgentSpec, settings: Mapping[str, Any] | None = None) -> None: ...

    def command(self, view: TrackerView) -> np.ndarray: ...


def checked_command(name: str, c) -> np.ndarray:
    """A plug-in's ``command`` result as 4 finite float64 numbers, or a PluginError naming the plug-in."""
    try:
        arr = np.asarray(c, dtype=np.float64) if c is not None else None
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise PluginError(f"controller {name!r} returned {c!r}: expected 4 finite numbers (u, v, w, s)")
    return arr


def checked_commands(name: str, c, m: int) -> np.ndarray:
    """A plug-in's ``command_batch`` result as an (m, 4) finite float64 array, or a PluginError."""
    try:
        arr = np.asarray(c, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (m, 4):
        raise PluginError(f"controller {name!r} returned {c!r} from command_batch: expected a "
                          f"({m}, 4) array of (u, v, w, s)")
    bad = ~np.all(np.isfinite(arr), axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise PluginError(f"controller {name!r} returned {arr[k]!r} from command_batch (row {k}): expected 4 "
                          "finite numbers (u, v, w, s)")
    return arr
