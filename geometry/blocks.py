"""The static block layout of a coverage field, built on the host from the domain mask (pure NumPy, below the kernels).

The grid's bounding box is cut into ``BLOCK``³ blocks. A block that holds at least one domain
voxel is a *domain block*; domain blocks are numbered 0, 1, ... in C order of their block
coordinates (bi, bj, bk). The layout is

* ``table``: int32 over the box at block resolution, ``table[bi, bj, bk]`` = the domain-block number
  of that block, −1 for a block without a domain voxel;
* ``coords``: (n_blocks, 3) int32, the block coordinates of each domain block;
* the payload of a field on this layout: ``n_blocks · BLOCK³`` values, block after block; voxel
  (i, j, k) of domain block b sits at ``b · BLOCK³ + (i % B) · B² + (j % B) · B + k % B`` (B = BLOCK),
  the order of a dense B³ array (z fastest).

Everything is computed one slab of BLOCK x-planes at a time, so no box-sized temporary beyond the
mask itself is made, nor a payload-sized one beyond 1 bit a stored voxel (README deviation 113).
Host index arithmetic is 64-bit (:func:`payload_index`, :func:`voxel_of`): a box may hold any number of
voxels (2^31 and more); :func:`check_index_limit` refuses only a box whose block table, and
:func:`check_payload_limit` a domain whose payload, would pass Taichi's 32-bit field index range
(deviation 114).
"""
from __future__ import annotations

import math

import numpy as np

#: edge of a block in voxels (a power of two: the kernels locate a voxel with shifts and masks)
BLOCK = 4
BLOCK_SHIFT = 2  # log2(BLOCK)
BLOCK_VOXELS = BLOCK ** 3
INDEX_LIMIT = 2 ** 31  # Taichi indexes a field with 32-bit integers
#: box voxels per batch of block slabs when a layout is built (4 Mi: a few MiB of temporaries, few Python steps)
SLAB_BATCH_VOXELS = 1 << 22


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


def check_payload_limit(n_blocks: int, n_envs: int = 1) -> None:
    """Refuse a payload of ``n_envs`` slabs of ``n_blocks`` blocks whose word index would pass Taichi's 32-bit
    range (a Taichi 1.7 field holds < 2^31 elements: README deviation 114), naming the sizes."""
    words = int(n_envs) * int(n_blocks) * BLOCK_VOXELS
    if words >= INDEX_LIMIT:
        per = f"{n_envs} environments of " if n_envs > 1 else ""
        raise ValueError(
            f"domain of {per}{int(n_blocks)} blocks of {BLOCK}³ ({words:.3g} stored voxels) exceeds Taichi's 32-bit "
            f"field index limit of 2^31 = {INDEX_LIMIT:.3g} entries per field; "
            "use a coarser grid.spacing or a smaller domain")


def payload_index(table: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    """int64 payload index of each box voxel ``ijk`` ((M, 3), any integer width) under the block ``table``, −1 where
    its block holds no domain voxel: the host twin of the kernels' accessor, in 64-bit arithmetic (deviation 114)."""
    ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    b = np.asarray(table)[ijk[:, 0] >> BLOCK_SHIFT, ijk[:, 1] >> BLOCK_SHIFT, ijk[:, 2] >> BLOCK_SHIFT].astype(np.int64)
    m = BLOCK - 1
    local = ((ijk[:, 0] & m) * BLOCK + (ijk[:, 1] & m)) * BLOCK + (ijk[:, 2] & m)
    return np.where(b >= 0, b * BLOCK_VOXELS + local, -1)


def voxel_of(coords: np.ndarray, e: np.ndarray) -> np.ndarray:
    """int64 (M, 3) box voxel of each payload index ``e`` given the blocks' ``coords``: the inverse of
    :func:`payload_index`, in 64-bit arithmetic."""
    e = np.asarray(e, dtype=np.int64).reshape(-1)
    b, r = np.divmod(e, BLOCK_VOXELS)
    local = np.stack([r // (BLOCK * BLOCK), (r // BLOCK) % BLOCK, r % BLOCK], axis=1)
    return np.asarray(coords)[b].astype(np.int64) * BLOCK + local


def _slab(a: np.ndarray, bi: int, nb: tuple, fill=0) -> np.ndarray:
    """Block slab ``bi`` of the box-sized array ``a``, padded to whole blocks, as (nb_y, nb_z, B, B, B)."""
    B = BLOCK
    part = a[bi * B:(bi + 1) * B]
    pad = np.full((B, nb[1] * B, nb[2] * B), fill, dtype=a.dtype)
    pad[: part.shape[0], : part.shape[1], : part.shape[2]] = part
    return pad.reshape(B, nb[1], B, nb[2], B).transpose(1, 3, 0, 2, 4)


class BlockLayout:
    """The block table and the domain blocks of a mask (see the module docstring).

    Built one slab of BLOCK x-planes at a time (README deviation 113): the occupancy, the table and the
    domain-voxel bits of each block (:attr:`cell_bits`, 1 bit a stored voxel) never need a temporary of
    the box's or the payload's size; :attr:`cells` unpacks the bits for callers that want the bool form.
    Block numbers are C order of (bi, bj, bk), so the blocks of one slab are one run of numbers
    (:meth:`slab_runs`): a payload can be written slab by slab, chunk by chunk.
    """

    def __init__(self, mask: np.ndarray) -> None:
        mask = np.asarray(mask, dtype=bool)
        if mask.ndim != 3:
            raise ValueError(f"mask must be 3-D, got shape {mask.shape}")
        self.shape = tuple(int(n) for n in mask.shape)
        check_index_limit(self.shape)
        nb = block_counts(self.shape)
        self.nblocks = nb
        occupied = np.zeros(nb, dtype=bool)
        B = BLOCK
        # one pass, a batch of block slabs (~4 Mi voxels) at a time: each block's occupancy and, for the occupied
        # ones (in C order of (bi, bj, bk): their numbers' order), its domain-voxel bits packed
        per = max(1, SLAB_BATCH_VOXELS // (B ** 3 * nb[1] * nb[2]))
        bits, n = [], 0
        for b0 in range(0, nb[0], per):
            b1 = min(nb[0], b0 + per)
            part = mask[b0 * B:b1 * B]
            pad = np.zeros(((b1 - b0) * B, nb[1] * B, nb[2] * B), dtype=bool)
            pad[: part.shape[0], : part.shape[1], : part.shape[2]] = part
            blocks = pad.reshape(b1 - b0, B, nb[1], B, nb[2], B).transpose(0, 2, 4, 1, 3, 5).reshape(
                b1 - b0, nb[1], nb[2], BLOCK_VOXELS)
            occ = blocks.any(axis=-1)
            occupied[b0:b1] = occ
            cells = blocks[occ]
            bits.append(np.packbits(cells, axis=1))
            n += int(np.count_nonzero(cells))
            del pad, blocks, cells
        self.n_blocks = int(np.count_nonzero(occupied))
        check_payload_limit(self.n_blocks)
        self.coords = np.stack(np.nonzero(occupied), axis=1).astype(np.int32)  # C order of (bi, bj, bk)
        del occupied
        self.table = np.full(nb, -1, dtype=np.int32)
        self.table[tuple(self.coords.T)] = np.arange(self.n_blocks, dtype=np.int32)
        #: (n_blocks, BLOCK³ / 8) uint8: which payload voxels are domain voxels, packed (np.packbits, axis 1)
        self.cell_bits = (np.concatenate(bits) if bits else np.zeros((0, BLOCK_VOXELS // 8), np.uint8))
        self.n_domain = n

    @property
    def cells(self) -> np.ndarray:
        """(n_blocks, BLOCK³) bool: which payload voxels are domain voxels (unpacked from :attr:`cell_bits`)."""
        return self.cells_of(0, self.n_blocks)

    def cells_of(self, first: int, stop: int) -> np.ndarray:
        """:attr:`cells` of blocks ``first``..``stop - 1`` only (a chunk's worth)."""
        return np.unpackbits(self.cell_bits[first:stop], axis=1, count=BLOCK_VOXELS).view(bool)

    def slab_runs(self):
        """(bi, first block, number of blocks) of each block slab that holds a domain block, in block order."""
        for bi in self._slabs():
            row = self.table[bi]
            sel = row >= 0
            yield int(bi), int(row[sel].min()), int(np.count_nonzero(sel))

    def iter_blocks(self, dense: np.ndarray, fill=0):
        """A box-sized array as the payload, one slab at a time: (bi, first block, (m, BLOCK³) values) per block
        slab that holds a domain block, in block order (``fill`` where a block leaves the box)."""
        dense = np.asarray(dense)
        if dense.shape != self.shape:
            raise ValueError(f"array of shape {dense.shape}, expected the grid's {self.shape}")
        for bi, first, m in self.slab_runs():
            sel = self.table[bi] >= 0
            yield bi, first, _slab(dense, bi, self.nblocks, fill)[sel].reshape(m, BLOCK_VOXELS)

    @property
    def payload_size(self) -> int:
        """Voxels stored: BLOCK³ per domain block."""
        return self.n_blocks * BLOCK_VOXELS

    def to_blocks(self, dense: np.ndarray, fill=0) -> np.ndarray:
        """A box-sized array as the payload: (n_blocks, BLOCK³), its dtype, ``fill`` where a block leaves the box."""
        dense = np.asarray(dense)
        out = np.empty((self.n_blocks, BLOCK_VOXELS), dtype=dense.dtype)
        for _bi, first, blocks in self.iter_blocks(dense, fill):
            out[first:first + len(blocks)] = blocks
        return out

    def to_dense(self, payload: np.ndarray, fill=0) -> np.ndarray:
        """A payload ((n_blocks, BLOCK³) or flat) as a box-sized array, ``fill`` outside the domain blocks."""
        payload = np.asarray(payload).reshape(self.n_blocks, BLOCK_VOXELS)
        B, nb = BLOCK, self.nblocks
        out = np.full(self.shape, fill, dtype=payload.dtype)
        for bi in self._slabs():
            sel = self.table[bi] >= 0
            slab = np.full((nb[1], nb[2], B, B, B), fill, dtype=payload.dtype)
            slab[sel] = payload[self.table[bi][sel]].reshape(-1, B, B, B)
            part = out[bi * B:(bi + 1) * B]
            part[...] = slab.transpose(2, 0, 3, 1, 4).reshape(B, nb[1] * B, nb[2] * B)[
                : part.shape[0], : part.shape[1], : part.shape[2]]
        return out

    def voxels(self) -> np.ndarray:
        """(payload_size, 3) int32: the voxel index (i, j, k) of every payload entry (may lie past the box)."""
        B = BLOCK
        local = np.stack(np.meshgrid(np.arange(B), np.arange(B), np.arange(B), indexing="ij"), -1).reshape(-1, 3)
        return (self.coords[:, None, :] * B + local[None]).reshape(-1, 3).astype(np.int32)

    def _slabs(self):
        """The block slabs (x block indices) that hold a domain block."""
        return np.flatnonzero(self.table.reshape(self.nblocks[0], -1).max(axis=1) >= 0) if self.n_blocks else []

    def table_bytes(self) -> int:
        """Bytes of the block table (int32 per box block) and of the block coordinates (3 int32 per domain block)."""
        return 4 * self.table.size + 12 * self.n_blocks
