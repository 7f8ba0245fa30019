"""The block tiling of a voxel box and its 32-bit index range (pure arithmetic, no arrays).

The coverage field (:mod:`taichi_cov.kernels.layout`) stores the domain in ``BLOCK``³ blocks of the
grid's bounding box; :func:`check_index_limit` refuses, from the box's shape alone, a box whose
block table would pass Taichi's 32-bit index range, before anything box-sized is allocated.
"""
from __future__ import annotations

import math

#: edge of a block in voxels (a power of two: the kernels locate a voxel with shifts and masks)
BLOCK = 4
BLOCK_SHIFT = 2  # log2(BLOCK)
BLOCK_VOXELS = BLOCK ** 3
INDEX_LIMIT = 2 ** 31  # Taichi indexes a field with 32-bit integers


def block_counts(shape) -> tuple:
    """Blocks along x, y, z of a box of ``shape`` voxels."""
    return tuple(-(-int(n) // BLOCK) for n in shape)


def check_index_limit(shape) -> None:
    """Refuse a box whose block table would pass Taichi's 32-bit index range (2^31 entries), or
    whose voxel indices would (2^31 per axis), before anything box-sized is allocated."""
    shape = tuple(int(n) for n in shape)
    cells = math.prod(block_counts(shape))
    if cells >= INDEX_LIMIT or max(shape, default=0) >= INDEX_LIMIT:
        raise ValueError(
            f"grid of {shape} voxels ({cells:.3g} blocks of {BLOCK}³ in its bounding box) exceeds Taichi's 32-bit "
            f"field index limit of 2^31 = {INDEX_LIMIT:.3g} entries in the block table; "
            "use a coarser grid.spacing or a smaller domain")
