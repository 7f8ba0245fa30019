"""The coverage field's storage in Taichi: the block layout's fields and the accessors kernels use.

All fields are dense (no pointer SNodes: they run on every backend, and Taichi 1.7 corrupts its
heap after a few dozen pointer trees per process). The fields are allocated by capacity class
(:class:`Capacity`, :func:`capacity_class`: deviation 110), so one field, and the kernels compiled for it, serves
every layout that fits; the layout's values the kernels need are read at run time from ``lay`` (:data:`_LAY`).
For a :class:`~.layout.BlockLayout` with ``n_blocks`` domain blocks, loaded by :meth:`BlockStorage._fill_storage`:

* ``block_table`` — i32, dense of shape ``capacity.table`` (≥ the box at block resolution ``nblocks``,
  the layout in its low corner): each block's domain-block number b, −1 for a block without a domain
  voxel and past the layout (4 B per BLOCK³ box voxels);
* ``block_coords`` — i32 (capacity.payload / BLOCK³, 3): the block coordinates of domain block b;
* ``q`` — the payload, f32 or f64, flat ``n_blocks · BLOCK³`` (times ``n_envs``: one slab per environment
  stepped together, env e's at offset ``e · payload_size``; the accessors below address env 0's): voxel (i, j, k) of block b at
  ``b · BLOCK³ + ((i % B) · B + j % B) · B + k % B`` (:meth:`payload_index`). A domain voxel stores
  −Q with the sign bit set (Q ≥ 0, so Q = 0 is −0.0); the other voxels of a domain block store
  +0.0: "inside the domain" is the sign bit of the stored word (:meth:`is_inside`);
* with decay, ``tq`` (f64, the time of the voxel's last update) and with a decay map ``rate``
  (f64, its δ), in the payload's order.
* ``lay`` — f64 (:data:`_LAY`): the layout's origin, spacing, voxel volume, shape, payload size and the
  footprint's extents, the values every kernel reads at run time instead of folding them in.

The payload arrays have ``capacity.payload`` words per environment; the words past the layout's
``payload_size`` are +0.0 (outside the domain) and no loop visits them.

Bytes per stored voxel: 4 (f32 Q) or 8 (f64), + 8 with decay, + 8 with a decay map; per domain
block 12 more (its coordinates), per box block 4 (the table). Stored voxels are the domain's
voxels rounded up to whole blocks (``memory_bytes`` counts all of it).

Accessors for other kernels (``@ti.func``, stable names): :meth:`payload_index` (i, j, k) → e or −1,
:meth:`voxel_of` e → (i, j, k), :meth:`is_inside` (a stored word), :meth:`decayed` and
:meth:`coverage_at` e → Q(now) (0 outside the domain). A loop over the domain is
``for e in range(self._payload_words())`` (block b = e // BLOCK³; never ``self.payload_size`` in a kernel: that is
the host's copy, and a kernel would fold the first layout's value in); a loop over one block's voxels is
``for l in range(BLOCK³)`` at ``e = b · BLOCK³ + l``.
"""

from collections import namedtuple

import numpy as np
import taichi as ti

from geometry.blocks import BLOCK, BLOCK_SHIFT, BLOCK_VOXELS, BlockLayout

from . import portable_ti as _pt
from .records import _table

_M = BLOCK - 1  # a voxel's offset in its block: index & _M
#: blocks of the payload written per chunk when a field is filled (1 Mi words: 4-8 MiB of host words at a time)
FILL_BLOCKS = 1 << 14

#: the layout's values the kernels read at run time (``lay``, float64: every integer here is exact in it), so
#: that one compiled kernel serves every layout of its capacity class (deviation 110)
_LAY = _table(origin=3, spacing=3, centre=3, voxel_volume=1, shape=3, payload=1, per_axis=3, rows_per_chunk=1, chunk=1)

#: below this many entries a capacity doubles; above it, it steps by a quarter of its leading power of two
#: (≤ 25 % over the need; deviation 110)
CLASS_FINE_ABOVE = 2 ** 24
#: the smallest classes: payload words per environment, box blocks per axis, chunks, footprint scratch voxels
MIN_PAYLOAD = 2 ** 18
MIN_TABLE_AXIS = 32
MIN_CHUNKS = 2 ** 12
MIN_SCRATCH = 2 ** 18
MIN_ROW = 32  # the per-row geometry arrays of the footprint loop (voxels along z, whole groups of 8)


def capacity_class(n: int, minimum: int) -> int:
    """The capacity of the class of a need of ``n`` entries (deviation 110): ``minimum`` doubled until it holds
    ``n`` while that stays ≤ :data:`CLASS_FINE_ABOVE`; past it, ``n`` rounded up to a multiple of a quarter of
    its leading power of two (steps of ×1.25 … ×1.14)."""
    n = max(int(n), 1)
    if n <= max(minimum, CLASS_FINE_ABOVE):
        c = int(minimum)
        while c < n:
            c *= 2
        if c <= max(minimum, CLASS_FINE_ABOVE):
            return c
    step = 2 ** max(0, n.bit_length() - 1 - 2)
    return -(-n // step) * step


#: the capacities a field is allocated with (every entry a :func:`capacity_class`): box blocks along each axis
#: (the block table), payload words per environment (the domain blocks' coordinates: payload / BLOCK³), the
#: footprint's chunks, its scratch voxels (cidx, cs) and its per-row geometry arrays (voxels along z)
Capacity = namedtuple("Capacity", "table payload chunks scratch row")


class BlockStorage:
    """Mixin of :class:`~.footprint.CoverageField`: the layout's Taichi fields and their accessors.

    The fields are allocated by capacity class (:class:`Capacity`, deviation 110), not by layout: any layout
    that fits is loaded into them (:meth:`_fill_storage`) and the layout's values the kernels need (origin,
    spacing, shape, payload size, the footprint's extents) sit in the small field ``lay`` (:data:`_LAY`), so a
    field of one class serves many layouts with the kernels it compiled once."""

    def _place_storage(self, fb: "ti.FieldsBuilder", cap: Capacity) -> None:
        """Declare the fields of capacity ``cap`` in the field's SNode tree ``fb`` (filled by :meth:`_fill_storage`)."""
        self.capacity = cap
        self.block_table = ti.field(ti.i32)  # −1 past the layout's blocks: no domain voxel there
        fb.dense(ti.ijk, cap.table).place(self.block_table)
        self.block_coords = ti.field(ti.i32)
        fb.dense(ti.ij, (cap.payload // BLOCK_VOXELS, 3)).place(self.block_coords)
        self.q = ti.field(self.real)  # n_envs slabs of payload_size words (issue 21), one without environments
        fb.dense(ti.i, self.n_envs * cap.payload).place(self.q)
        if self.decay:  # per voxel: the time of its last update (and its own rate)
            self.tq = ti.field(ti.f64)
            fb.dense(ti.i, cap.payload).place(self.tq)
            if self.use_rate_map:
                self.rate = ti.field(ti.f64)
                fb.dense(ti.i, cap.payload).place(self.rate)
            self.zero_bits = ti.field(ti.u64)  # stays 0: portable_ti's fences read it at run time (issue 34)
            fb.place(self.zero_bits)
        self.lay = ti.field(ti.f64)  # the layout's values (_LAY), written by _fill_storage
        fb.dense(ti.i, _LAY.width).place(self.lay)

    def _set_layout(self, layout: BlockLayout) -> None:
        """The host's view of the layout now in the fields (its sizes; the kernels read ``lay``)."""
        self.layout = layout
        self.nblocks = layout.nblocks
        # a domain without a block gets one unused block (nothing is inside it)
        self.n_blocks = max(layout.n_blocks, 1)
        self.payload_size = self.n_blocks * BLOCK_VOXELS

    def _payload(self, per_block: np.ndarray, dtype) -> np.ndarray:
        """A (layout.n_blocks, BLOCK³) host array as the flat payload (padded with the unused block)."""
        out = np.zeros(self.payload_size, dtype=dtype)
        out[: per_block.size] = per_block.ravel()
        return out

    def _fill_storage(self, decay_map: "np.ndarray | None") -> None:
        """Write the layout into the fields: the table, the coordinates, Q = 0 (−0.0) on the domain voxels, and
        its values in ``lay``. Past the layout (up to the capacity) the table is −1 and the payload +0.0.

        The payload is written FILL_BLOCKS blocks at a time by :meth:`_write_words` (README deviation 113): no
        host array of the payload's size is made, only the chunk's words (the same words a whole-payload
        ``from_numpy`` wrote); the capacity past the layout's slabs is cleared in place (:meth:`_clear_words`)."""
        lay = self.layout
        cap = self.capacity
        table = np.full(cap.table, -1, dtype=np.int32)
        table[tuple(slice(0, n) for n in lay.table.shape)] = lay.table
        self.block_table.from_numpy(table)
        coords = np.zeros((cap.payload // BLOCK_VOXELS, 3), dtype=np.int32)
        coords[: lay.n_blocks] = lay.coords
        self.block_coords.from_numpy(coords)
        real = self._real_np()
        for a in range(0, self.n_blocks, FILL_BLOCKS):  # every block (the unused one too), in every environment's slab
            b = min(self.n_blocks, a + FILL_BLOCKS)
            cells = np.zeros((b - a, BLOCK_VOXELS), dtype=bool)
            m = max(0, min(b, lay.n_blocks) - a)
            cells[:m] = lay.cells_of(a, a + m)
            words = np.where(cells, real(-0.0), real(0.0)).reshape(-1)
            self._write_words(self.q, words, a * BLOCK_VOXELS, self.payload_size, self.n_envs)
        # past the layout's slabs, up to the capacity: +0.0 (outside), whatever an earlier layout left there
        self._clear_words(self.q, self.n_envs * self.payload_size, self.n_envs * cap.payload)
        if self.use_rate_map:
            for _bi, first, rates in lay.iter_blocks(np.asarray(decay_map, dtype=np.float64)):
                self._write_words(self.rate, np.ascontiguousarray(rates.reshape(-1)), first * BLOCK_VOXELS,
                                  self.payload_size, 1)
            self._clear_words(self.rate, lay.n_blocks * BLOCK_VOXELS, cap.payload)
        self.lay.from_numpy(self._lay_values())

    @ti.kernel
    def _write_words(self, dst: ti.template(), src: ti.types.ndarray(ndim=1), start: ti.i32, stride: ti.i32,
                     copies: ti.i32):
        """dst[c · stride + start + n] = src[n] for each of ``copies`` slabs: one chunk of a payload field."""
        for n in range(src.shape[0]):
            for c in range(copies):
                dst[c * stride + start + n] = src[n]

    @ti.kernel
    def _clear_words(self, dst: ti.template(), start: ti.i32, end: ti.i32):
        """dst[start:end] = 0 (+0.0: outside the domain)."""
        for n in range(start, end):
            dst[n] = 0

    def _lay_values(self) -> np.ndarray:
        """The :data:`_LAY` row of the layout now in the fields (the footprint's columns from :attr:`per_axis` etc.)."""
        v = np.zeros(_LAY.width, dtype=np.float64)
        v[_LAY.origin:_LAY.origin + 3] = self.origin
        v[_LAY.spacing:_LAY.spacing + 3] = self.spacing
        # the centre of voxel 0: voxel i's centre is i·h + (origin + h/2), the form LLVM's fast math gave
        # origin + (i + ½)·h when origin and h were constants (the same bits for every spacing: deviation 110)
        v[_LAY.centre:_LAY.centre + 3] = [o + 0.5 * h for o, h in zip(self.origin, self.spacing)]
        v[_LAY.voxel_volume] = self.voxel_volume
        v[_LAY.shape:_LAY.shape + 3] = self.shape
        v[_LAY.payload] = self.payload_size
        v[_LAY.per_axis:_LAY.per_axis + 3] = self.per_axis
        v[_LAY.rows_per_chunk] = self.rows_per_chunk
        v[_LAY.chunk] = self.chunk
        return v

    # ------------------------------------------------------------------ the layout's values, in kernels
    @ti.func
    def _lay_i(self, col):
        """An integer of ``lay`` (column ``col``, a compile-time constant) as i32."""
        return ti.cast(self.lay[col], ti.i32)

    @ti.func
    def _payload_words(self):
        """The layout's payload size (stored words per environment; the slab stride)."""
        return ti.cast(self.lay[_LAY.payload], ti.i32)

    def _real_np(self):
        return np.float64 if self.real == ti.f64 else np.float32

    # ------------------------------------------------------------------ accessors (inlined in kernels)
    @ti.func
    def payload_index(self, i, j, k):
        """The flat payload index of box voxel (i, j, k) (0 ≤ i, j, k < shape), −1 when its block holds no domain voxel."""
        b = self.block_table[i >> BLOCK_SHIFT, j >> BLOCK_SHIFT, k >> BLOCK_SHIFT]
        e = -1
        if b >= 0:
            e = b * BLOCK_VOXELS + (((i & _M) * BLOCK + (j & _M)) * BLOCK + (k & _M))
        return e

    @ti.func
    def voxel_of(self, e):
        """The box voxel (i, j, k) of payload index e (may lie past the box in a block at its edge)."""
        b = e // BLOCK_VOXELS
        r = e % BLOCK_VOXELS
        return ti.Vector([self.block_coords[b, 0] * BLOCK + r // (BLOCK * BLOCK),
                          self.block_coords[b, 1] * BLOCK + (r // BLOCK) % BLOCK,
                          self.block_coords[b, 2] * BLOCK + r % BLOCK])

    @ti.func
    def is_inside(self, v):
        """Whether a stored word ``v`` of ``q`` belongs to a domain voxel (its sign bit)."""
        return ti.bit_cast(v, self.itype) < 0

    @ti.func
    def decayed(self, qv, e, now: ti.f64):
        """Q of payload voxel e at time ``now`` from its stored value ``qv`` (≥ 0, at its last update tq):
        qv·e^{−δ (now − tq)}, exact for exponential decay; ``qv`` itself without decay (compiled out)."""
        out = qv
        if ti.static(self.decay):
            rate = ti.f64(self.decay_rate)
            if ti.static(self.use_rate_map):
                rate = self.rate[e]
            # the elapsed time in f64 (times grow, Q's precision is relative); the exponential at Q's precision
            if ti.static(self.real == ti.f64):  # geometry.portable's exp, as the host's (issue 34)
                out = qv * _pt.exp(-rate * (now - self.tq[e]), self.zero_bits[None])
            else:
                out = qv * ti.exp(ti.cast(-rate * (now - self.tq[e]), self.real))
        return out

    @ti.func
    def coverage_at(self, e, now: ti.f64):
        """Q(now) at payload index e (the field's precision), 0 where e is not a domain voxel."""
        v = self.q[e]
        out = self.real(0.0)
        if self.is_inside(v):
            out = self.decayed(-v, e, now)
        return out

    # ------------------------------------------------------------------ sizes
    def memory_bytes(self) -> int:
        """Bytes of the layout's storage: the payload (Q, with decay tq and the rates), the block table and coordinates
        (the layout's need; its capacity class holds up to 2× that, 1.25× for big fields: :meth:`allocated_bytes`)."""
        per_voxel = (4 if self.real == ti.f32 else 8) + (8 if self.decay else 0) + (8 if self.use_rate_map else 0)
        return self.n_envs * self.payload_size * per_voxel + 4 * int(np.prod(self.nblocks)) + 12 * self.n_blocks

    def allocated_bytes(self) -> int:
        """Bytes the field's storage is allocated with: :meth:`memory_bytes` of its capacity class (deviation 110)."""
        cap = self.capacity
        per_voxel = (4 if self.real == ti.f32 else 8) + (8 if self.decay else 0) + (8 if self.use_rate_map else 0)
        return (self.n_envs * cap.payload * per_voxel + 4 * int(np.prod(cap.table))
                + 12 * (cap.payload // BLOCK_VOXELS))
