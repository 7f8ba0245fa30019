"""The footprint step's named I/O records and the column layout of the kernel's flat tables.

:data:`AGENT_DTYPE` records go in, :data:`FOOTPRINT_DTYPE` records come out; inside the kernel the
per-agent and per-chunk tables are flat 2-D fields whose named columns are compile-time constants.
"""
from __future__ import annotations

from collections import namedtuple

import numpy as np

_F8 = np.float64
#: one agent's input to the footprint step (all float64; angles in rad, lengths in m)
AGENT_DTYPE = np.dtype([
    ("position", _F8, (3,)),  # x, y, z
    ("yaw", _F8), ("pitch", _F8),  # Ψ, Θ
    ("sensing_range", _F8), ("half_angle", _F8), ("mu", _F8),  # R, α, μ (eq. 3)
    ("body_radius", _F8),  # r_i (eq. 24)
    ("shell_inner", _F8), ("shell_outer", _F8),  # the shell ρ ∈ (inner, outer] the augmented map keeps
])
#: one agent's output of the footprint step: voxel sums at Q(t) (multiply by the voxel volume for
#: integrals), a_position/a_yaw/a_pitch in the world frame as README's deviation 2 describes, and the
#: exact change of E (unscaled), of the covered count (Q ≥ C*) and of the sensed count (Q > 0) that
#: the step's Q update made
FOOTPRINT_DTYPE = np.dtype([
    ("e_hat", _F8), ("e_hat_aug", _F8),  # ê_i (eq. 12) on Q and on the augmented map Q̂_i
    ("a0", _F8), ("a_position", _F8, (3,)), ("a_yaw", _F8), ("a_pitch", _F8),  # eq. 16–21 integrands
    ("n_footprint", _F8),  # voxels with S_i > 0
    ("delta_E", _F8), ("delta_covered", _F8), ("delta_sensed", _F8),
])
#: what the step's epilogue reads besides the agent record (:attr:`CoverageField.stage_inputs`; all float64,
#: flags 0/1, modes and counters as whole numbers): the guards' inputs of appendix 6.1 and the linear local law
STAGE_IN_DTYPE = np.dtype([
    ("airborne", _F8), ("mode", _F8),  # the guards run for airborne agents; their mode (automaton.Mode)
    ("outer_agent", _F8), ("roll", _F8),  # the paper's i = 1 (in its subdomain everywhere); Φ (eq. 1)
    ("target", _F8, (3,)), ("subwaypoint", _F8, (3,)),  # p_* of ζ1; the current sub-waypoint of ζ3/ζ4
    ("has_subwaypoints", _F8), ("target_yaw", _F8), ("wp_index", _F8), ("yaw_swept", _F8),
    ("thresholds", _F8, (4,)),  # ε1, ε2, ε3 and the sweep's end 2π − dΨ (automaton.Guards)
    ("gains", _F8, (4,)), ("a_columns", _F8, (4,)),  # control.LinearLocalLaw: command = gains ⊙ a[a_columns]
])
#: what the epilogue writes (:meth:`CoverageField.stage_outputs`): a_i0..a_i5 as volume integrals in the body
#: frame (eq. 16–21), the linear law's command, the mode the guards propose (−1: not computed) with the
#: twelve guards' values as bits (bit k: the k-th edge of automaton.EDGES in order) and the guards' inputs
#: (dist_to_target −1 where the guards' is +inf: no target)
STAGE_OUT_DTYPE = np.dtype([
    ("a", _F8, (6,)), ("command", _F8, (4,)), ("next_mode", _F8), ("guards", _F8),
    ("in_subdomain", _F8), ("dist_to_target", _F8), ("yaw_error", _F8),
])


def _columns(dtype: np.dtype, start: int = 0) -> tuple:
    """The first float64 column of each field of ``dtype`` in a row of float64 words from ``start``
    (a named tuple: a compile-time constant inside a kernel)."""
    for name in dtype.names:
        if dtype.fields[name][0].base != np.float64:
            raise TypeError(f"{name} is not float64")
    cols = namedtuple("Columns", dtype.names)
    return cols(*(start + dtype.fields[name][1] // 8 for name in dtype.names))


AGENT_WORDS = AGENT_DTYPE.itemsize // 8
FOOTPRINT_WORDS = FOOTPRINT_DTYPE.itemsize // 8
#: columns of a chunk's partial sums (``CoverageField.partial``): one FOOTPRINT_DTYPE record per chunk
_PART = _columns(FOOTPRINT_DTYPE)


def _table(**widths: int) -> tuple:
    """Named first columns of a flat table whose rows hold these fields, of these widths, in this
    order, and the row width as ``width`` (a named tuple: a compile-time constant in a kernel)."""
    starts = np.cumsum([0, *widths.values()]).tolist()
    return namedtuple("Table", (*widths, "width"))(*starts)


# The kernel's own tables are flat 2-D fields with these named columns rather than Taichi struct
# fields: every scalar member of a struct field is a place SNode of its own, and Taichi 1.7 corrupts
# its heap after a process-wide number of SNodes (struct tables cut the fields one process could
# build from 49 to 30, ; these tables allow 65: README deviation 19).
#: per-agent constants of one step, written by the prologue (``CoverageField.ag``, float64)
_AG = _table(x=3, hx=3, dyaw_xy=2, dpitch=3,  # position, x̂_B, ∂x̂_B/∂Ψ (its z is 0), ∂x̂_B/∂Θ
             cos_test=1, cos_test_sq=1,  # ct = cos α − COS_SLACK and ct·|ct| (the cone tests)
             alpha=1, mu=1, R=1, inner=1, outer=1, zero=1)  # zero: the bits of a run-time 0.0 (portable_ti's fences)
#: per-agent integers of one step (``CoverageField.agi``): footprint box, its chunks, neighbours, wave
_AGI = _table(lo=3, dim=3, first=1, n_chunks=1, n_neighbours=1, wave=1)
#: one entry of an agent's neighbour table (``CoverageField.nbt``): a ball its augmented map excludes
_NBR = _table(centre=3, radius=1)  # radius R_a + r_a + r_b (eq. 24)
#: one chunk (``CoverageField.chunks``): ``rows_per_chunk`` z-rows of plane i of one agent's box
_CH = _table(agent=1, i=1, j0=1, count=1, solo=1)  # count: its listed footprint voxels; solo: 1 where no other box meets it
#: the step's counters (``CoverageField.counts``): chunks, CPU tasks and work items of the chunk loop
_CNT = _table(chunks=1, tasks=1, items=1)
#: per-agent trigonometry the host computes on backends without 64-bit cos, sin and acos (SPIR-V: Vulkan,
#: Metal, OpenGL), after the FOOTPRINT_DTYPE columns of the I/O row: cos/sin of Ψ and Θ, cos α, and the
#: sector's reach along +e_d and −e_d in units of R (as :func:`~.footprint.footprint_boxes`)
_TRIG = _table(cos_yaw=1, sin_yaw=1, cos_pitch=1, sin_pitch=1, cos_alpha=1, box_hi=3, box_lo=3,
               cos_roll=1, sin_roll=1, zero=1)  # issue 34: every arch reads them; Φ's for the epilogue; a zero for fences
