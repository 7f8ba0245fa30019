"""All Taichi code: the block-sparse coverage field Q and the one-launch-per-step footprint kernel.

* :mod:`.layout` — the static block layout, built on the host from the domain mask (NumPy);
* :mod:`.block_field` — its Taichi fields (block table, dense per-block payload) and the
  ``@ti.func`` accessors every kernel on them uses;
* :mod:`.records` — the footprint step's named I/O records and the kernel's table columns;
* :mod:`.footprint` — :class:`CoverageField` and the footprint kernel's stages;
* :mod:`.host_io` — Q between the payload and the host: by block, dense, planes, points;
* :mod:`.full_pass` — the sums over every domain voxel (E, counts, ages);
* :mod:`.planning` — waypoint planning's per-cube sums over a shell (eq. 48), on the field's blocks;
* :mod:`.motion` — the step's motion stage (saturation, eq. 1–2, the guards' fast paths, Γ_i, distances), and
  :class:`~.motion.MotionBatch`: the stages of B teams in one launch;
* :mod:`.env_slabs` — several environments on one field (one payload slab each, one footprint launch for all);
* :mod:`.pool` — idle fields reused across simulations of one capacity class, any layout (a compile cache).

May import: ``geometry``, :mod:`taichi_cov.model` (the modes' names, the reference's constants) and errors;
never the protocol or anything above it.
"""
from .full_pass import AGE_BINS
from .footprint import (BOX_SLACK, COS_SLACK, PARALLEL_MIN_VOXELS, CoverageField, footprint_boxes)
from geometry.blocks import BLOCK, BLOCK_VOXELS, INDEX_LIMIT, BlockLayout, check_index_limit
from .pool import (FIELD_POOL, POOL_MAX_IDLE, POOL_PER_LAYOUT, FieldPool, acquire_field, compiled_kernel_count, layout_key,
                   release_field)
from .records import AGENT_DTYPE, AGENT_WORDS, FOOTPRINT_DTYPE, FOOTPRINT_WORDS

__all__ = ["AGE_BINS", "AGENT_DTYPE", "AGENT_WORDS", "BLOCK", "BLOCK_VOXELS", "BOX_SLACK", "BlockLayout", "COS_SLACK",
           "CoverageField", "FIELD_POOL", "compiled_kernel_count", "FOOTPRINT_DTYPE", "FOOTPRINT_WORDS", "FieldPool", "INDEX_LIMIT",
           "PARALLEL_MIN_VOXELS", "POOL_MAX_IDLE", "POOL_PER_LAYOUT", "acquire_field", "check_index_limit",
           "footprint_boxes", "layout_key", "release_field"]
