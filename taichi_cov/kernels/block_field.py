"""The coverage field's storage in Taichi: the block layout's fields and the accessors kernels use.

All fields are dense (no pointer SNodes: they run on every backend, and Taichi 1.7 corrupts its
heap after a few dozen pointer trees per process). For a :class:`~.layout.BlockLayout` with
``n_blocks`` domain blocks:

* ``block_table`` — i32, dense over the box at block resolution ``nblocks``: each block's
  domain-block number b, −1 for a block without a domain voxel (4 B per BLOCK³ box voxels);
* ``block_coords`` — i32 (n_blocks, 3): the block coordinates of domain block b;
* ``q`` — the payload, f32 or f64, flat ``n_blocks · BLOCK³`` (times ``n_envs``: one slab per environment
  stepped together, env e's at offset ``e · payload_size``; the accessors below address env 0's): voxel (i, j, k) of block b at
  ``b · BLOCK³ + ((i % B) · B + j % B) · B + k % B`` (:meth:`payload_index`). A domain voxel stores
  −Q with the sign bit set (Q ≥ 0, so Q = 0 is −0.0); the other voxels of a domain block store
  +0.0: "inside the domain" is the sign bit of the stored word (:meth:`is_inside`);
* with decay, ``tq`` (f64, the time of the voxel's last update) and with a decay map ``rate``
  (f64, its δ), in the payload's order.

Bytes per stored voxel: 4 (f32 Q) or 8 (f64), + 8 with decay, + 8 with a decay map; per domain
block 12 more (its coordinates), per box block 4 (the table). Stored voxels are the domain's
voxels rounded up to whole blocks (``memory_bytes`` counts all of it).

Accessors for other kernels (``@ti.func``, stable names): :meth:`payload_index` (i, j, k) → e or −1,
:meth:`voxel_of` e → (i, j, k), :meth:`is_inside` (a stored word), :meth:`decayed` and
:meth:`coverage_at` e → Q(now) (0 outside the domain). A loop over the domain is
``for e in range(self.payload_size)`` (block b = e // BLOCK³); a loop over one block's voxels is
``for l in range(BLOCK³)`` at ``e = b · BLOCK³ + l``.
"""

import numpy as np
import taichi as ti

from geometry.blocks import BLOCK, BLOCK_SHIFT, BLOCK_VOXELS, BlockLayout

from . import portable_ti as _pt

_M = BLOCK - 1  # a voxel's offset in its block: index & _M
#: blocks of the payload written per chunk when a field is filled (1 Mi words: 4-8 MiB of host words at a time)
FILL_BLOCKS = 1 << 14


class BlockStorage:
    """Mixin of :class:`~.footprint.CoverageField`: the layout's Taichi fields and their accessors."""

    def _place_storage(self, fb: "ti.FieldsBuilder", layout: BlockLayout) -> None:
        """Declare the layout's fields in the field's SNode tree ``fb`` (filled by :meth:`_fill_storage`)."""
        self.layout = layout
        self.nblocks = layout.nblocks
        # Taichi has no empty fields: a domain without a block gets one unused block (nothing is inside it)
        self.n_blocks = max(layout.n_blocks, 1)
        self.payload_size = self.n_blocks * BLOCK_VOXELS
        self.block_table = ti.field(ti.i32)
        fb.dense(ti.ijk, layout.nblocks).place(self.block_table)
        self.block_coords = ti.field(ti.i32)
        fb.dense(ti.ij, (self.n_blocks, 3)).place(self.block_coords)
        self.q = ti.field(self.real)  # n_envs slabs of payload_size words (issue 21), one without environments
        fb.dense(ti.i, self.n_envs * self.payload_size).place(self.q)
        if self.decay:  # per voxel: the time of its last update (and its own rate)
            self.tq = ti.field(ti.f64)
            fb.dense(ti.i, self.payload_size).place(self.tq)
            if self.use_rate_map:
                self.rate = ti.field(ti.f64)
                fb.dense(ti.i, self.payload_size).place(self.rate)
            self.zero_bits = ti.field(ti.u64)  # stays 0: portable_ti's fences read it at run time (issue 34)
            fb.place(self.zero_bits)

    def _payload(self, per_block: np.ndarray, dtype) -> np.ndarray:
        """A (layout.n_blocks, BLOCK³) host array as the flat payload (padded with the unused block)."""
        out = np.zeros(self.payload_size, dtype=dtype)
        out[: per_block.size] = per_block.ravel()
        return out

    def _fill_storage(self, decay_map: "np.ndarray | None") -> None:
        """Write the layout into the fields: the table, the coordinates, Q = 0 (−0.0) on the domain voxels.

        The payload is written FILL_BLOCKS blocks at a time by :meth:`_write_words` (README deviation 113): no
        host array of the payload's size is made, only the chunk's words (the same words a whole-payload
        ``from_numpy`` wrote)."""
        lay = self.layout
        self.block_table.from_numpy(lay.table)
        coords = np.zeros((self.n_blocks, 3), dtype=np.int32)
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
        if self.use_rate_map:
            for _bi, first, rates in lay.iter_blocks(np.asarray(decay_map, dtype=np.float64)):
                self._write_words(self.rate, np.ascontiguousarray(rates.reshape(-1)), first * BLOCK_VOXELS,
                                  self.payload_size, 1)

    @ti.kernel
    def _write_words(self, dst: ti.template(), src: ti.types.ndarray(ndim=1), start: ti.i32, stride: ti.i32,
                     copies: ti.i32):
        """dst[c · stride + start + n] = src[n] for each of ``copies`` slabs: one chunk of a payload field."""
        for n in range(src.shape[0]):
            for c in range(copies):
                dst[c * stride + start + n] = src[n]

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
        """Bytes of the field's storage: the payload (Q, with decay tq and the rates), the block table and coordinates."""
        per_voxel = (4 if self.real == ti.f32 else 8) + (8 if self.decay else 0) + (8 if self.use_rate_map else 0)
        return self.n_envs * self.payload_size * per_voxel + 4 * int(np.prod(self.nblocks)) + 12 * self.n_blocks
