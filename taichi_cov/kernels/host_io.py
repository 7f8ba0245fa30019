"""Moving Q between the field's block payload and the host: by block, dense where it fits, planes, points.

Mixin of :class:`~.footprint.CoverageField` (the kernels are the field's, compiled once per capacity class: deviation 110).
The block form is what files hold: ``coords`` (n, 3) int32 block coordinates and the payload
(n, BLOCK³) in :mod:`.layout`'s order. Readers see Q decayed to :attr:`now`; the raw state (the
stored words and update times) is what a bitwise checkpoint needs.
"""

import numpy as np
import taichi as ti


#: blocks of the payload read at a time by :meth:`HostIO.raw_state` (1 Mi words of 8³ blocks: 4 MiB of f32)
RAW_CHUNK_BLOCKS = 2048


class HostIO:
    """Host reads and writes of a :class:`~.footprint.CoverageField`."""

    # ------------------------------------------------------------------ kernels
    @ti.kernel
    def _payload_values(self, out: ti.types.ndarray(ndim=1), now: ti.f64):
        for e in range(self._payload_words()):
            out[e] = self.coverage_at(e, now)

    @ti.kernel
    def _payload_range(self, out: ti.types.ndarray(ndim=1), start: ti.i64, now: ti.f64):
        for e in range(out.shape[0]):  # words start .. start + len(out) of environment 0's slab
            out[e] = self.coverage_at(start + e, now)

    @ti.kernel
    def _words_range(self, out: ti.types.ndarray(ndim=1), start: ti.i64):
        for e in range(out.shape[0]):  # the stored words as they are (the domain sign bit too)
            out[e] = self.q[start + e]

    @ti.kernel
    def _times_range(self, out: ti.types.ndarray(dtype=ti.f64, ndim=1), start: ti.i64):
        for e in range(out.shape[0]):
            if ti.static(self.decay):
                out[e] = self.tq[start + e]

    @ti.kernel
    def _plane(self, out: ti.types.ndarray(ndim=2), now: ti.f64, j: ti.i32):
        for i, k in ti.ndrange(out.shape[0], out.shape[1]):  # the layout's (nx, nz)
            e = self.payload_index(i, j, k)
            v = self.real(0.0)
            if e >= 0:
                v = self.coverage_at(e, now)
            out[i, k] = v  # every entry: on Vulkan an argument's unwritten entries come back undefined

    @ti.kernel
    def _gather(self, ijk: ti.types.ndarray(dtype=ti.i32, ndim=2), out: ti.types.ndarray(ndim=1), now: ti.f64):
        ti.loop_config(serialize=ti.static(self.interleave))  # CPU: waking the thread pool costs more than the loop
        for n in range(ijk.shape[0]):
            e = self.payload_index(ijk[n, 0], ijk[n, 1], ijk[n, 2])
            v = self.real(0.0)
            if e >= 0:
                v = self.coverage_at(e, now)
            out[n] = v

    @ti.kernel
    def _load_payload(self, src: ti.types.ndarray(ndim=1), now: ti.f64):
        for e in range(self._payload_words()):
            if self.is_inside(self.q[e]):
                self.q[e] = -src[e]  # src ≥ 0 (+0.0 gives −0.0)
                if ti.static(self.decay):
                    self.tq[e] = now

    @ti.kernel
    def _load_raw(self, src: ti.types.ndarray(ndim=1), updated: ti.types.ndarray(dtype=ti.f64, ndim=1)):
        for e in range(self._payload_words()):
            if self.is_inside(self.q[e]):
                self.q[e] = -src[e]
                if ti.static(self.decay):
                    self.tq[e] = updated[e]

    # ------------------------------------------------------------------ host side
    @property
    def now(self) -> float:
        """The time Q is at (the end of the last step, or what :meth:`load` set): a decaying field's
        readers see Q decayed to it."""
        return self._host.now

    def _values(self) -> np.ndarray:
        """Q(now) over the payload, (layout.n_blocks, BLOCK³) at the field's precision (0 outside the domain)."""
        out = np.empty(self.payload_size, dtype=self._real_np())
        self._payload_values(out, self._host.now)
        return out[: self.layout.payload_size].reshape(self.layout.n_blocks, -1)

    def blocks(self) -> "tuple[np.ndarray, np.ndarray]":
        """Q (decayed to :attr:`now`) by block: the block coordinates (n, 3) int32 and Q (n, BLOCK³) float64."""
        # the kernel writes float64 straight away (the same values as f32 words widened): one payload-sized host
        # array, not a copy at the field's precision and its float64 copy (README deviation 113)
        out = np.empty(self.payload_size, dtype=np.float64)
        self._payload_values(out, self._host.now)
        return self.layout.coords.copy(), out[: self.layout.payload_size].reshape(self.layout.n_blocks, -1)

    def read_blocks(self, a: int, b: int) -> np.ndarray:
        """Q (decayed to :attr:`now`) of the layout's blocks ``a`` to ``b`` (exclusive), (b - a, BLOCK³) float64:
        the same values as :meth:`blocks`' rows a to b, read chunk by chunk so that the end of a run needs no
        whole-domain float64 array (issue 33, item 3; deviation 126)."""
        n = self.layout.n_blocks
        if not 0 <= a <= b <= n:
            raise ValueError(f"blocks {a} to {b}: must satisfy 0 <= a <= b <= {n} (the layout's blocks)")
        per = self.layout.payload_size // max(n, 1)
        out = np.empty((b - a) * per, dtype=np.float64)
        if out.size:
            self._payload_range(out, a * per, self._host.now)
        return out.reshape(b - a, per)

    def to_numpy(self) -> np.ndarray:
        """Q (decayed to :attr:`now`) as a dense float64 array on the grid's shape (0 outside the domain)."""
        return self.layout.to_dense(self._values()).astype(np.float64)

    def plane(self, j: int) -> np.ndarray:
        """Q (decayed to :attr:`now`) on the plane of y index ``j``, (nx, nz) float64, gathered by a kernel."""
        if not 0 <= int(j) < self.shape[1]:
            raise ValueError(f"plane j = {j}: must be in [0, {self.shape[1] - 1}]")
        out = np.zeros((self.shape[0], self.shape[2]), dtype=self._real_np())
        self._plane(out, self._host.now, int(j))
        return out.astype(np.float64)

    def values_at(self, ijk: np.ndarray) -> np.ndarray:
        """Q (decayed to :attr:`now`) at the voxels ``ijk`` ((M, 3) int32 indices of domain voxels), float64."""
        ijk = np.ascontiguousarray(ijk, dtype=np.int32)
        out = np.empty(len(ijk), dtype=self._real_np())
        if len(out):
            self._gather(ijk, out, self._host.now)
        return out.astype(np.float64)

    def load(self, q: np.ndarray, now: float = 0.0) -> None:
        """Set Q on the domain voxels from a dense array (tests, benchmarks); Q must be ≥ 0 there. The field is
        then at time ``now``, and with decay every voxel counts as updated (sensed) at ``now``."""
        src = np.asarray(q)
        if src.shape != tuple(self.shape):
            raise ValueError(f"coverage array of shape {src.shape}, expected {tuple(self.shape)}")
        self.load_blocks(self.layout.to_blocks(src.astype(self._real_np(), copy=False)), now=now)

    def load_blocks(self, q: np.ndarray, now: float = 0.0) -> None:
        """Set Q from its block form ((n_blocks, BLOCK³), the layout's order); Q must be ≥ 0 on the domain voxels."""
        src = np.ascontiguousarray(q, dtype=self._real_np())
        if src.shape != self.layout.cells.shape:
            raise ValueError(f"coverage blocks of shape {src.shape}, expected {self.layout.cells.shape}")
        if np.any(src[self.layout.cells] < 0):
            raise ValueError("coverage levels must be >= 0 on the domain voxels")
        self._load_payload(self._payload(src + 0.0, self._real_np()), float(now))  # + 0.0 turns −0.0 into +0.0
        self._host.now = float(now)

    def words(self) -> np.ndarray:
        """The stored payload words, Q with the domain sign bit (no decay): what :meth:`load_words` restores
        bitwise, with no dense array and no checks. For environments that take turns on one field."""
        if self.decay:
            raise ValueError("words: a field with decay keeps per-voxel update times too; use raw_state")
        return self.q.to_numpy()[: self.n_envs * self.payload_size]

    def load_words(self, words: np.ndarray, now: float) -> None:
        """Put back what :meth:`words` returned (of a field of this layout), the field then at time ``now``."""
        if words.shape != (self.payload_size,):
            raise ValueError(f"payload words of shape {words.shape}, expected ({self.payload_size},)")
        full = np.zeros(self.n_envs * self.capacity.payload, dtype=words.dtype)  # +0.0 past the layout
        full[: words.size] = words
        self.q.from_numpy(full)
        self._host.now = float(now)

    def last_updated(self) -> np.ndarray:
        """With decay: per voxel, the time it was last sensed (or loaded), dense float64 (0 outside the domain)."""
        if not self.decay:
            raise ValueError("last_updated: this field has no decay (decay_rate = 0 and no decay_map)")
        return self.layout.to_dense(np.where(self.layout.cells, self._raw_blocks()[1], 0.0))

    def _raw_blocks(self) -> "tuple[np.ndarray, np.ndarray | None]":
        """The stored Q words as Q ≥ 0 (bitwise: |−Q| = Q) and, with decay, tq; both (n_blocks, BLOCK³)."""
        n = self.layout.payload_size
        q = np.abs(self.q.to_numpy()[:n]).reshape(self.layout.n_blocks, -1)
        tq = self.tq.to_numpy()[:n].reshape(q.shape) if self.decay else None
        return q, tq

    def raw_state(self) -> dict:
        """The state a bitwise resume needs, by block: the block ``coords`` and, for the domain voxels in the
        payload's order (block by block), ``q`` (the stored Q, at each voxel's last update) and with decay
        ``updated`` (that time); and ``now``."""
        # read RAW_CHUNK_BLOCKS blocks at a time into the domain-voxel arrays: no copy of the whole payload (or of
        # the capacity class past it) beside them; the same bits as |words|[cells] (issue 33, item 3; deviation 127)
        lay = self.layout
        q = np.empty(lay.n_domain, dtype=self._real_np())
        tq = np.empty(lay.n_domain, dtype=np.float64) if self.decay else None
        per, at = lay.payload_size // max(lay.n_blocks, 1), 0
        for a in range(0, lay.n_blocks, RAW_CHUNK_BLOCKS):
            b = min(a + RAW_CHUNK_BLOCKS, lay.n_blocks)
            sel = lay.cells_of(a, b).ravel()
            k = int(np.count_nonzero(sel))
            words = np.empty((b - a) * per, dtype=self._real_np())
            self._words_range(words, a * per)
            q[at: at + k] = np.abs(words[sel])
            if self.decay:
                times = np.empty((b - a) * per, dtype=np.float64)
                self._times_range(times, a * per)
                tq[at: at + k] = times[sel]
            at += k
        if at != lay.n_domain:
            raise AssertionError(f"raw_state read {at} domain voxels of {lay.n_domain}")
        out = {"coords": lay.coords.copy(), "q": q, "now": self._host.now}
        if self.decay:
            out["updated"] = tq
        return out

    def load_raw_state(self, raw: dict) -> None:
        """Restore what :meth:`raw_state` returned (on the same layout)."""
        coords = np.asarray(raw["coords"])
        if coords.shape != self.layout.coords.shape or not np.array_equal(coords, self.layout.coords):
            raise ValueError(f"coverage state of {len(coords)} blocks does not match this field's layout of "
                             f"{self.layout.n_blocks} blocks")
        cells = self.layout.cells
        q = np.asarray(raw["q"])
        if q.shape != (self.layout.n_domain,):
            raise ValueError(f"coverage state of shape {q.shape}, expected ({self.layout.n_domain},): the domain voxels")
        if np.any(q < 0):
            raise ValueError("coverage levels must be >= 0 on the domain voxels")
        blocks = np.zeros(cells.shape, dtype=self._real_np())
        blocks[cells] = q
        if self.decay:
            upd = np.asarray(raw["updated"], dtype=np.float64)
            if upd.shape != q.shape:
                raise ValueError(f"update times of shape {upd.shape}, expected {q.shape}")
            times = np.zeros(cells.shape)
            times[cells] = upd
            self._load_raw(self._payload(blocks + 0.0, self._real_np()), self._payload(times, np.float64))
        else:
            self._load_payload(self._payload(blocks + 0.0, self._real_np()), float(raw["now"]))
        self._host.now = float(raw["now"])

    @ti.kernel
    def _clear(self):
        for e in range(ti.static(self.n_envs) * self._payload_words()):  # every environment's slab
            if self.is_inside(self.q[e]):
                self.q[e] = -self.real(0.0)
                if ti.static(self.decay):
                    self.tq[e] = 0.0

    def reset(self) -> None:
        """Q = 0 on every domain voxel (of every environment), at time 0 (a field handed out again by the pool)."""
        self._clear()
        self._host.now = 0.0
