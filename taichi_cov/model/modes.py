"""The hybrid automaton's modes and edge set as plain data (Appendix 6.1), for every room that needs them.

The guards themselves are functions of the protocol (:mod:`taichi_cov.protocol.automaton`); here are only
the names: the modes ζ0..ζ4 (and GROUND), the sub-waypoints of one scan, and which guard leads from
which mode to which, in priority order. The kernels' compiled guards and the protocol's NumPy guards are
both built from :data:`EDGE_NAMES`, so they cannot disagree on the edges.
"""
from __future__ import annotations

import enum
from types import MappingProxyType
from typing import Mapping


class Mode(enum.IntEnum):
    """ζ_i0..ζ_i4 of Appendix 6.1, plus GROUND (not in the paper)."""

    LOCAL = 0  #: ζ0, local coverage (eq. 39)
    GLOBAL = 1  #: ζ1, global coverage (eq. 50–56)
    TRANSFER = 2  #: ζ2, subdomain transfer (§3.3, eq. 57)
    SCAN_MOVE = 3  #: ζ3, waypoint scan (1): fly to sub-waypoint wp
    SCAN_YAW = 4  #: ζ4, waypoint scan (2): 360° yaw sweep at the sub-waypoint
    GROUND = 5  #: on the pad at O (landed, battery swap, waiting); outside the paper's automaton


N_MODES = len(Mode)

#: the mode names in code order, as timeseries.csv, the .mat export and the figures write them
#: (``summary.json``'s ``mode_time`` keys are these in lower case)
MODE_NAMES: tuple[str, ...] = tuple(m.name for m in Mode)

#: sub-waypoints of one waypoint scan (§3.4)
N_SUBWAYPOINTS = 13

#: The paper's edge set E: per source mode, (target mode, guard name) in evaluation (priority) order.
EDGE_NAMES: Mapping[Mode, tuple[tuple[Mode, str], ...]] = MappingProxyType({
    Mode.LOCAL: ((Mode.TRANSFER, "g_local_to_transfer"), (Mode.GLOBAL, "g_local_to_global")),
    Mode.GLOBAL: ((Mode.TRANSFER, "g_global_to_transfer"), (Mode.LOCAL, "g_global_to_local"),
                  (Mode.SCAN_MOVE, "g_global_to_scan_move")),
    Mode.TRANSFER: ((Mode.LOCAL, "g_transfer_to_local"),),
    Mode.SCAN_MOVE: ((Mode.TRANSFER, "g_scan_move_to_transfer"), (Mode.GLOBAL, "g_scan_move_to_global"),
                     (Mode.LOCAL, "g_scan_move_to_local"), (Mode.SCAN_YAW, "g_scan_move_to_scan_yaw")),
    Mode.SCAN_YAW: ((Mode.TRANSFER, "g_scan_yaw_to_transfer"), (Mode.SCAN_MOVE, "g_scan_yaw_to_scan_move")),
    Mode.GROUND: (),
})
