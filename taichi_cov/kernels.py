"""All Taichi code: the sparse coverage field Q and the one-launch-per-step footprint kernel.

Layout: a pointer SNode over dense 4³ leaf blocks holding Q; only blocks that touch the domain
are activated, so memory follows the domain's volume (4 B per stored voxel at f32, plus the
pointer table). There is no separate domain mask: a domain voxel stores −Q with the sign bit
set (Q ≥ 0, so Q = 0 is stored as −0.0), while voxels outside the domain, in active or inactive
blocks, read as +0.0. "Inside the domain" is the sign bit of the stored word.

Each step is one kernel launch for all agents, with a single parallel loop (on this CPU every
parallel loop costs tens of µs of thread-pool wake-up, more than the work of a small one):

0. a serial prologue: per-agent trigonometry, the tight footprint bounding box (as
   :func:`footprint_boxes`), each agent's neighbour table and the chunk table. A chunk is
   ``rows_per_chunk`` z-rows of one x-plane of one agent's box;
1. over chunks in parallel: along each z-row, only the k-range inside the sensing sphere is
   visited; a voxel is rejected by the sphere and cone tests (no sqrt/acos) before S_i, its
   derivatives and the augmented weight are evaluated, and Q is read only where S_i > 0.
   Each chunk reduces ê_i and the a_ik integrands into its own partial sums (no atomics, so the
   result does not depend on thread scheduling) and keeps a compact list of its footprint voxels
   (index, S_i dt);
2. Q += S_i dt over those lists, chunk by chunk in agent order (serial on the CPU; on a GPU in
   "waves" of agents whose boxes are pairwise disjoint, an agent always in a later wave than
   every lower-numbered agent whose box overlaps its own, so every voxel sees its additions in
   agent order either way), with the exact change of E and of the covered count per chunk;
3. a serial pass summing the partials of each agent in chunk order.

Each stage is an inlined ``@ti.func`` (``_agent_prologue``, ``_chunk_table``, ``_chunk_integrals``,
``_update_chunk``, ``_reduce_agent``), so a step is still one launch.

I/O is by name: :meth:`CoverageField.footprint_step` takes an (N,) array of :data:`AGENT_DTYPE`
records, an (N,) bool ``active`` and an (N, N) bool neighbour matrix, and returns a new (N,) array
of :data:`FOOTPRINT_DTYPE` records. Inside, the per-agent and per-chunk tables have named columns (``_AG``,
``_AGI``, ``_NBR``, ``_CH``); the host packs the inputs into one float64 buffer (a kernel argument
costs launch time) whose columns, like those of the per-chunk partial sums, are the dtypes' field
offsets.

The math is the same as :mod:`taichi_cov.reference`; tests compare the two. Results are
bitwise reproducible for the same inputs and the same ``rows_per_chunk``.
"""


import math
import weakref
from collections import namedtuple

import numpy as np
import taichi as ti

from geometry.grid import Grid

from .errors import SimulationError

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
# build from 49 to 30, below MAX_LAYOUTS_PER_PROCESS; these tables allow 65: README deviation 19).
#: per-agent constants of one step, written by the prologue (``CoverageField.ag``, float64)
_AG = _table(x=3, hx=3, dyaw_xy=2, dpitch=3,  # position, x̂_B, ∂x̂_B/∂Ψ (its z is 0), ∂x̂_B/∂Θ
             cos_test=1, cos_test_sq=1,  # ct = cos α − COS_SLACK and ct·|ct| (the cone tests)
             alpha=1, mu=1, R=1, inner=1, outer=1)
#: per-agent integers of one step (``CoverageField.agi``): footprint box, its chunks, neighbours, wave
_AGI = _table(lo=3, dim=3, first=1, n_chunks=1, n_neighbours=1, wave=1)
#: one entry of an agent's neighbour table (``CoverageField.nbt``): a ball its augmented map excludes
_NBR = _table(centre=3, radius=1)  # radius R_a + r_a + r_b (eq. 24)
#: one chunk (``CoverageField.chunks``): ``rows_per_chunk`` z-rows of plane i of one agent's box
_CH = _table(agent=1, i=1, j0=1, count=1)  # count: its footprint voxels
#: the step's counters (``CoverageField.counts``): chunks, CPU tasks and work items of the chunk loop
_CNT = _table(chunks=1, tasks=1, items=1)

BLOCK = 4  # 8³ leaf blocks trip a Taichi 1.7 CPU struct-for bug (2 cells per block skipped)
INDEX_LIMIT = 2 ** 31  # Taichi indexes a field with 32-bit integers
#: footprint boxes are widened by this fraction of R so rounding never drops a voxel with S > 0
BOX_SLACK = 1e-9
#: iterations per task of a Taichi 1.7 CPU range-for (its adaptive block size is never below 512)
TASK_ITEMS = 512
#: tasks per CPU thread in the footprint loop, for load balance (each costs ~1 µs of empty items)
MIN_TASKS_PER_THREAD = 4
#: on the CPU the footprint loop runs on Taichi's thread pool only once a step has this many footprint
#: voxels: waking the pool costs 50–150 µs on a small VM, more than it saves below that
PARALLEL_MIN_VOXELS = 60_000
#: the cheap cone test uses cos α minus this, so it never rejects a voxel the exact test keeps
COS_SLACK = 1e-6
#: sin² φ below which the angular derivatives are zero (the reference's SIN_PHI_EPS, squared)
SIN2_EPS = 1e-18
#: bins of the age-of-information histogram of a full pass over [0, now]: its 95th percentile is the upper
#: edge of a bin, at most now / AGE_BINS above the exact value
AGE_BINS = 4096


class _HostIO:
    """What :meth:`CoverageField.footprint_step` reads every call, on a plain object: every attribute
    read of a ``@ti.data_oriented`` object runs Taichi's Python ``__getattribute__`` (~0.3 µs)."""

    __slots__ = ("io", "n", "c_agent", "c_active", "c_nbr", "c_out", "c_range", "c_nfoot", "max_range",
                 "last_footprint", "now")

    def __init__(self, io: np.ndarray, n: int, c_agent: int, c_active: int, c_nbr: int, c_out: int, c_range: int,
                 c_nfoot: int, max_range: float) -> None:
        self.io, self.n, self.c_agent, self.c_active, self.c_nbr, self.c_out = io, n, c_agent, c_active, c_nbr, c_out
        self.c_range, self.c_nfoot, self.max_range = c_range, c_nfoot, max_range
        self.last_footprint = 0.0  # footprint voxels of the previous step (picks the serial or parallel loop)
        self.now = 0.0  # the time Q is at: readers of a decaying field see Q decayed to it


def check_index_limit(shape) -> None:
    """Refuse a grid whose padded field would exceed Taichi's 32-bit index limit (2^31 cells)."""
    nblocks = tuple(-(-int(n) // BLOCK) for n in shape)
    cells = math.prod(n * BLOCK for n in nblocks)
    if cells >= INDEX_LIMIT:
        raise ValueError(
            f"grid of {tuple(int(n) for n in shape)} voxels ({cells:.3g} cells padded to {BLOCK}³ blocks) exceeds "
            f"Taichi's 32-bit field index limit of 2^31 = {INDEX_LIMIT:.3g} cells per field; "
            "use a coarser grid.spacing or a smaller domain")


@ti.data_oriented
class CoverageField:
    """Q(t, p̃) (eq. 6–7) on a sparse Taichi field, with the footprint kernel for ``n_agents``.

    ``chunk`` is the target number of box voxels per parallel work item (rounded to whole
    z-rows); ``update`` is ``"serial"`` or ``"waves"`` for step 2 (default: serial on the CPU).

    Information decay (dQ/dt = Σ S_i − δ Q): ``decay_rate`` δ [1/s], or ``decay_map`` (a per-voxel
    rate on the grid's shape; then ``decay_rate`` is ignored). Decay is lazy and exact for the
    exponential: each voxel keeps its Q and the time ``tq`` it was last updated (a second field in the
    same leaf blocks), every reader sees Q(tq)·e^{−δ (now − tq)}, and the update stage writes Q(t + dt) =
    Q(t)·e^{−δ dt} + S dt and tq = t + dt only where agents sense, so a step costs what a step without
    decay costs. Without decay none of this is compiled (``ti.static``): the kernel is the same code.
    """

    def __init__(self, grid: Grid, c_star: float, n_agents: int, max_range: float,
                 dtype: str = "f32", shell_scale: "np.ndarray | None" = None, chunk: int = 256,
                 update: "str | None" = None, c1_normalised: bool = False, decay_rate: float = 0.0,
                 decay_map: "np.ndarray | None" = None) -> None:
        check_index_limit(grid.shape)
        self.decay_rate = float(decay_rate)
        if not 0.0 <= self.decay_rate < math.inf:
            raise ValueError(f"decay_rate = {decay_rate}: must be finite and >= 0 1/s")
        if decay_map is not None:
            decay_map = np.asarray(decay_map, dtype=np.float64)
            if decay_map.shape != tuple(grid.shape):
                raise ValueError(f"decay_map of shape {decay_map.shape}, expected the grid's {tuple(grid.shape)}")
            if not np.all(np.isfinite(decay_map)) or np.any(decay_map < 0):
                raise ValueError("decay_map: rates must be finite and >= 0 1/s")
        self.use_rate_map = decay_map is not None
        #: compile the lazy decay in (a static flag: without decay the kernels are the code of no decay)
        self.decay = self.use_rate_map or self.decay_rate > 0
        self.c1_normalised = bool(c1_normalised)
        self.grid = grid
        self.c_star = float(c_star)
        self.n_agents = int(n_agents)
        self.max_range = float(max_range)
        self.real = ti.f32 if dtype == "f32" else ti.f64
        self.itype = ti.i32 if dtype == "f32" else ti.i64
        self.origin = [float(v) for v in grid.origin]
        self.spacing = [float(v) for v in grid.spacing]
        self.shape = grid.shape
        self.use_scale = shell_scale is not None
        sc = np.ones(3) if shell_scale is None else np.asarray(shell_scale, dtype=np.float64)
        self.shell_scale = [float(v) for v in sc]
        if update is None:
            update = "serial" if ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64) else "waves"
        if update not in ("serial", "waves"):
            raise ValueError(f"update = {update!r}: must be 'serial' or 'waves'")
        self.update = update
        cfg = ti.lang.impl.current_cfg()
        #: on the CPU, spread the chunks over several 512-item tasks (see _step); on a GPU one item per chunk
        self.interleave = cfg.arch in (ti.x64, ti.arm64)
        self.threads = int(cfg.cpu_max_num_threads) if self.interleave else 1
        #: footprint voxels (of the previous step) from which the CPU loop goes parallel (GPUs: always).
        #: Serial and parallel steps give bitwise the same results (each chunk sums on its own).
        self.parallel_min_voxels = PARALLEL_MIN_VOXELS if self.interleave else 0
        if self.interleave and self.threads == 1:
            self.parallel_min_voxels = math.inf  # one thread: the pool would only add its wake-up cost
        # scratch: the bounding box of one footprint has at most per_axis voxels along each axis
        self.per_axis = [int(math.ceil(2 * self.max_range * (1 + BOX_SLACK) / h)) + 3 for h in self.spacing]
        px, py, pz = self.per_axis
        if max(py, pz) >= 2 ** 15:
            raise ValueError(f"sensing range {max_range} spans {max(py, pz)} voxels: at most 32767 per axis")
        self.rows_per_chunk = max(1, min(py, int(chunk) // pz))
        self.chunk = self.rows_per_chunk * pz  # most voxels one chunk visits
        self.max_chunks = self.n_agents * px * (-(-py // self.rows_per_chunk))
        if self.max_chunks * self.chunk >= INDEX_LIMIT:
            raise ValueError(f"footprint scratch of {self.max_chunks * self.chunk:.3g} voxels exceeds Taichi's 2^31 "
                             "index limit: fewer agents, a shorter sensing range or a coarser grid")
        nblocks = tuple(-(-n // BLOCK) for n in self.shape)
        self.nblocks = nblocks
        n = max(self.n_agents, 1)
        # every field of this object lives in one SNode tree that close() frees: Taichi 1.7 allows
        # a few hundred trees per process, and a test session builds many simulations
        fb = ti.FieldsBuilder()
        axes = {1: ti.i, 2: ti.ij, 3: ti.ijk}

        def dense(dtype, shape):
            f = ti.field(dtype)
            shape = (shape,) if isinstance(shape, int) else tuple(shape)
            if shape:
                fb.dense(axes[len(shape)], shape).place(f)
            else:
                fb.place(f)
            return f

        self.q = ti.field(self.real)
        leaves = [self.q]
        if self.decay:  # per voxel: the time of its last update (and its own rate), in Q's leaf blocks
            self.tq = ti.field(ti.f64)
            leaves.append(self.tq)
            if self.use_rate_map:
                self.rate = ti.field(ti.f64)
                leaves.append(self.rate)
        fb.pointer(ti.ijk, nblocks).dense(ti.ijk, BLOCK).place(*leaves)
        self.ag = dense(ti.f64, (n, _AG.width))
        self.agi = dense(ti.i32, (n, _AGI.width))
        self.nbt = dense(ti.f64, (n, n, _NBR.width))
        self.chunks = dense(ti.i32, (self.max_chunks, _CH.width))
        self.counts = dense(ti.i32, _CNT.width)
        self.partial = dense(ti.f64, (self.max_chunks, FOOTPRINT_WORDS))  # columns _PART
        self.cidx = dense(ti.i32, self.max_chunks * self.chunk)
        self.cs = dense(self.real, self.max_chunks * self.chunk)
        if self.decay:  # the full pass's age-of-information histogram and maximum
            self.age_hist = dense(ti.i32, AGE_BINS)
            self.age_max = dense(ti.f64, 1)
        self._tree = fb.finalize()
        # host-side I/O buffer, one row per agent: AGENT_DTYPE | active | neighbour row | FOOTPRINT_DTYPE,
        # passed to the kernel as one float64 array (one argument: each one costs launch time)
        io = np.dtype([("agent", AGENT_DTYPE), ("active", _F8), ("neighbours", _F8, (n,)),
                       ("out", FOOTPRINT_DTYPE)])
        col = {name: io.fields[name][1] // 8 for name in io.names}
        self._c_active, self._c_nbr, self._c_out = col["active"], col["neighbours"], col["out"]
        self._cin = _columns(AGENT_DTYPE, col["agent"])  # the agent's fields, by name, in the kernel
        self._host = _HostIO(np.zeros((n, io.itemsize // 8), dtype=np.float64), self.n_agents, col["agent"],
                             self._c_active, self._c_nbr, self._c_out, self._cin.sensing_range,
                             self._c_out + _PART.n_footprint, self.max_range)
        self._activate(np.ascontiguousarray(grid.mask, dtype=np.uint8))
        if self.use_rate_map:
            self._load_rates(np.ascontiguousarray(decay_map, dtype=np.float64))

    def close(self) -> None:
        """Free the Taichi memory of this field (it cannot be used afterwards)."""
        tree, self._tree = getattr(self, "_tree", None), None
        if tree is not None:
            try:
                tree.destroy()
            except Exception:  # noqa: BLE001 - the runtime may already be gone (interpreter exit, ti.reset)
                pass

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has freed this field's Taichi memory."""
        return getattr(self, "_tree", None) is None

    def __del__(self) -> None:
        self.close()

    # ------------------------------------------------------------------ set-up and I/O
    @ti.func
    def _inside(self, v):
        return ti.bit_cast(v, self.itype) < 0

    @ti.kernel
    def _activate(self, mask: ti.types.ndarray(dtype=ti.u8, ndim=3)):
        # one thread per leaf block: parallel writes into one not-yet-active pointer block lose data
        nb = ti.static(self.nblocks)
        for bi, bj, bk in ti.ndrange(nb[0], nb[1], nb[2]):
            for di, dj, dk in ti.ndrange(BLOCK, BLOCK, BLOCK):
                i = bi * BLOCK + di
                j = bj * BLOCK + dj
                k = bk * BLOCK + dk
                if i < self.shape[0] and j < self.shape[1] and k < self.shape[2]:
                    if mask[i, j, k] != 0:
                        self.q[i, j, k] = -self.real(0.0)  # −0.0: inside the domain, Q = 0

    @ti.func
    def _decayed(self, qv, i, j, k, now: ti.f64):
        """Q of voxel (i, j, k) at time ``now`` from its stored value ``qv`` (≥ 0, at its last update tq):
        qv·e^{−δ (now − tq)}, exact for exponential decay; ``qv`` itself without decay (compiled out)."""
        out = qv
        if ti.static(self.decay):
            rate = ti.f64(self.decay_rate)
            if ti.static(self.use_rate_map):
                rate = self.rate[i, j, k]
            # the elapsed time in f64 (times grow, Q's precision is relative); the exponential at Q's precision
            out = qv * ti.exp(ti.cast(-rate * (now - self.tq[i, j, k]), self.real))
        return out

    @ti.kernel
    def _to_dense(self, out: ti.types.ndarray(ndim=3), now: ti.f64):
        for i, j, k in ti.ndrange(self.shape[0], self.shape[1], self.shape[2]):  # not a struct-for (see README)
            v = self.q[i, j, k]
            if self._inside(v):
                out[i, j, k] = self._decayed(-v, i, j, k, now)

    @ti.kernel
    def _gather(self, ijk: ti.types.ndarray(dtype=ti.i32, ndim=2), out: ti.types.ndarray(ndim=1), now: ti.f64):
        ti.loop_config(serialize=ti.static(self.interleave))  # CPU: waking the thread pool costs more than the loop
        for n in range(ijk.shape[0]):
            i, j, k = ijk[n, 0], ijk[n, 1], ijk[n, 2]
            out[n] = self._decayed(-self.q[i, j, k], i, j, k, now)

    @ti.kernel
    def _from_dense(self, src: ti.types.ndarray(ndim=3), now: ti.f64):
        for i, j, k in ti.ndrange(self.shape[0], self.shape[1], self.shape[2]):  # not a struct-for (see README)
            if self._inside(self.q[i, j, k]):
                self.q[i, j, k] = -src[i, j, k]  # src ≥ 0 (+0.0 gives −0.0)
                if ti.static(self.decay):
                    self.tq[i, j, k] = now

    @ti.kernel
    def _load_rates(self, src: ti.types.ndarray(dtype=ti.f64, ndim=3)):
        for i, j, k in ti.ndrange(self.shape[0], self.shape[1], self.shape[2]):  # not a struct-for (see README)
            if ti.static(self.use_rate_map):
                if self._inside(self.q[i, j, k]):
                    self.rate[i, j, k] = src[i, j, k]

    @ti.kernel
    def _updated_dense(self, out: ti.types.ndarray(dtype=ti.f64, ndim=3)):
        for i, j, k in ti.ndrange(self.shape[0], self.shape[1], self.shape[2]):  # not a struct-for (see README)
            if ti.static(self.decay):
                if self._inside(self.q[i, j, k]):
                    out[i, j, k] = self.tq[i, j, k]

    @ti.kernel
    def _raw_dense(self, out: ti.types.ndarray(ndim=3)):
        for i, j, k in ti.ndrange(self.shape[0], self.shape[1], self.shape[2]):  # not a struct-for (see README)
            v = self.q[i, j, k]
            if self._inside(v):
                out[i, j, k] = -v

    @ti.kernel
    def _load_raw(self, src: ti.types.ndarray(ndim=3), updated: ti.types.ndarray(dtype=ti.f64, ndim=3)):
        for i, j, k in ti.ndrange(self.shape[0], self.shape[1], self.shape[2]):  # not a struct-for (see README)
            if ti.static(self.decay):
                if self._inside(self.q[i, j, k]):
                    self.q[i, j, k] = -src[i, j, k]
                    self.tq[i, j, k] = updated[i, j, k]

    @ti.kernel
    def _totals(self, out: ti.types.ndarray(dtype=ti.f64, ndim=1), now: ti.f64):
        if ti.static(self.decay):
            for b in range(AGE_BINS):
                self.age_hist[b] = 0
            self.age_max[0] = 0.0
        e = ti.f64(0.0)
        cov = ti.f64(0.0)
        n = ti.f64(0.0)
        qsum = ti.f64(0.0)
        asum = ti.f64(0.0)
        bin_scale = ti.f64(0.0)  # histogram bins per second of age (all ages are 0 while now = 0)
        if now > 0:
            bin_scale = ti.f64(float(AGE_BINS)) / now
        for i, j, k in ti.ndrange(self.shape[0], self.shape[1], self.shape[2]):  # not a struct-for (see README)
            v = self.q[i, j, k]
            if self._inside(v):
                qv = ti.cast(self._decayed(-v, i, j, k, now), ti.f64)
                w = ti.max(0.0, ti.f64(self.c_star) - qv)
                e += w * w * w
                n += 1.0
                if qv >= ti.f64(self.c_star):
                    cov += 1.0
                qsum += qv
                if ti.static(self.decay):  # age of information: time since the voxel was last sensed
                    age = ti.max(0.0, now - self.tq[i, j, k])
                    asum += age
                    ti.atomic_max(self.age_max[0], age)
                    b = ti.max(0, ti.min(AGE_BINS - 1, ti.cast(age * bin_scale, ti.i32)))
                    ti.atomic_add(self.age_hist[b], 1)
        out[0] = e
        out[1] = cov
        out[2] = n
        out[3] = qsum
        out[4] = asum

    @property
    def now(self) -> float:
        """The time Q is at (the end of the last step, or what :meth:`load` set): a decaying field's
        readers see Q decayed to it."""
        return self._host.now

    def _real_np(self):
        return np.float64 if self.real == ti.f64 else np.float32

    def to_numpy(self) -> np.ndarray:
        """Q (decayed to :attr:`now`) as a dense float64 array on the grid's shape (0 outside the domain)."""
        out = np.zeros(self.shape, dtype=self._real_np())
        self._to_dense(out, self._host.now)
        return out.astype(np.float64)

    def values_at(self, ijk: np.ndarray) -> np.ndarray:
        """Q (decayed to :attr:`now`) at the voxels ``ijk`` ((M, 3) int32 indices of domain voxels), float64."""
        ijk = np.ascontiguousarray(ijk, dtype=np.int32)
        out = np.empty(len(ijk), dtype=self._real_np())
        if len(out):
            self._gather(ijk, out, self._host.now)
        return out.astype(np.float64)

    def load(self, q: np.ndarray, now: float = 0.0) -> None:
        """Set Q on the domain voxels from a dense array (checkpoints, tests); Q must be ≥ 0 there. The field
        is then at time ``now``, and with decay every voxel counts as updated (sensed) at ``now``."""
        src = np.ascontiguousarray(q, dtype=self._real_np())
        if src.shape != tuple(self.shape):
            raise ValueError(f"coverage array of shape {src.shape}, expected {tuple(self.shape)}")
        if np.any(src[self.grid.mask] < 0):
            raise ValueError("coverage levels must be >= 0 on the domain voxels")
        self._from_dense(src + 0.0, float(now))  # + 0.0 turns −0.0 into +0.0
        self._host.now = float(now)

    def last_updated(self) -> np.ndarray:
        """With decay: per voxel, the time it was last sensed (or loaded), dense float64 (0 outside the domain)."""
        if not self.decay:
            raise ValueError("last_updated: this field has no decay (decay_rate = 0 and no decay_map)")
        out = np.zeros(self.shape, dtype=np.float64)
        self._updated_dense(out)
        return out

    def raw_state(self) -> dict:
        """With decay: the stored words exactly (Q at each voxel's last update, and that time) and :attr:`now`,
        for a bitwise checkpoint (:meth:`load_raw_state`)."""
        q = np.zeros(self.shape, dtype=self._real_np())
        self._raw_dense(q)
        return {"q": q, "updated": self.last_updated(), "now": self._host.now}

    def load_raw_state(self, raw: dict) -> None:
        """Restore what :meth:`raw_state` returned (the same layout)."""
        q = np.ascontiguousarray(raw["q"], dtype=self._real_np())
        upd = np.ascontiguousarray(raw["updated"], dtype=np.float64)
        if q.shape != tuple(self.shape) or upd.shape != tuple(self.shape):
            raise ValueError(f"raw coverage state of shapes {q.shape}, {upd.shape}, expected {tuple(self.shape)}")
        if np.any(q[self.grid.mask] < 0):
            raise ValueError("coverage levels must be >= 0 on the domain voxels")
        self._load_raw(q + 0.0, upd)
        self._host.now = float(raw["now"])

    def totals(self) -> "tuple[float, int, int]":
        """A full pass at :attr:`now`: (Σ h(C* − Q) over the domain voxels, covered count, domain count)."""
        r = self.full_pass()
        return r["h_sum"], r["covered"], r["n"]

    def full_pass(self) -> dict:
        """One pass over the domain at :attr:`now`: Σ h(C* − Q) (``h_sum``), the ``covered`` and domain (``n``)
        counts, Σ Q (``q_sum``); with decay also the age of information now − tq: ``age_mean``, ``age_max``
        and ``age_p95`` (from a histogram: at most now / AGE_BINS above the exact percentile)."""
        out = np.zeros(5, dtype=np.float64)
        now = self._host.now
        self._totals(out, now)
        n = int(out[2])
        res = {"h_sum": float(out[0]), "covered": int(out[1]), "n": n, "q_sum": float(out[3])}
        if self.decay:
            hist = self.age_hist.to_numpy().astype(np.int64)
            b = int(np.searchsorted(np.cumsum(hist), 0.95 * n - 1e-9))  # the first bin reaching 95 %
            res.update(age_mean=float(out[4]) / max(n, 1), age_max=float(self.age_max.to_numpy()[0]),
                       age_p95=min(float(self.age_max.to_numpy()[0]), (b + 1) * now / AGE_BINS))
        return res

    def memory_bytes(self) -> int:
        """Bytes held by the active leaf blocks (Q only), excluding the pointer table."""
        itemsize = 4 if self.real == ti.f32 else 8
        return int(np.count_nonzero(self._active_blocks())) * BLOCK ** 3 * itemsize

    def pointer_table_bytes(self) -> int:
        """Estimate of Taichi's pointer level: a lock and a pointer (8 B each) per block of the bounding box."""
        return 16 * math.prod(self.nblocks)

    def _active_blocks(self) -> np.ndarray:
        m = self.grid.mask
        nb = self.nblocks
        pad = np.zeros([n * BLOCK for n in nb], dtype=bool)
        pad[: m.shape[0], : m.shape[1], : m.shape[2]] = m
        return pad.reshape(nb[0], BLOCK, nb[1], BLOCK, nb[2], BLOCK).any(axis=(1, 3, 5))

    # ------------------------------------------------------------------ the footprint step
    def footprint_step(self, agents: np.ndarray, active: np.ndarray, neighbours: np.ndarray,
                       dt: float, t: "float | None" = None) -> np.ndarray:
        """Advance Q from t (default :attr:`now`) by dt and return each agent's integrals at Q(t): a new (N,)
        FOOTPRINT_DTYPE array; the field is then at t + dt.

        ``agents`` is an (N,) AGENT_DTYPE array, ``active`` an (N,) bool array (agents that sense this
        step) and ``neighbours`` an (N, N) bool matrix whose row i marks the agents whose avoidance balls
        augment agent i's map. The sums are unscaled (multiply by the voxel volume for integrals).
        With decay, ``delta_E``/``delta_covered`` are the sensing part of the change only (decay changes Q
        everywhere): full-domain figures come from :meth:`totals`.
        """
        h = self._host
        n = h.n
        if not (isinstance(agents, np.ndarray) and (agents.dtype is AGENT_DTYPE or agents.dtype == AGENT_DTYPE)):
            raise ValueError(f"agents: expected a NumPy array of AGENT_DTYPE, got {_describe(agents)}")
        if agents.shape != (n,):
            raise ValueError(f"agents of shape {agents.shape}, expected ({n},): one record per agent of this field")
        if not (isinstance(active, np.ndarray) and active.dtype.kind == "b" and active.shape == (n,)):
            raise ValueError(f"active: expected an ({n},) bool array, got {_describe(active)}")
        if not (isinstance(neighbours, np.ndarray) and neighbours.dtype.kind == "b" and neighbours.shape == (n, n)):
            raise ValueError(f"neighbours: expected an ({n}, {n}) bool matrix, got {_describe(neighbours)}")
        dt = float(dt)
        if not 0.0 <= dt < math.inf:
            raise ValueError(f"dt = {dt}: must be finite and >= 0")
        now = h.now if t is None else float(t)
        if not abs(now) < math.inf:
            raise ValueError(f"t = {t}: must be finite")
        if n == 0:
            h.now = now + dt
            return np.zeros(0, dtype=FOOTPRINT_DTYPE)
        io = h.io  # scratch, rewritten every call: a refused call below leaves nothing behind
        if not agents.flags.c_contiguous:
            agents = np.ascontiguousarray(agents)
        io[:, h.c_agent:h.c_active] = agents.view(np.float64).reshape(n, AGENT_WORDS)
        r_max = io[:, h.c_range].max()
        if not r_max <= h.max_range:
            raise ValueError(f"sensing_range {r_max} exceeds the field's max_range {h.max_range}")
        io[:, h.c_active] = active
        io[:, h.c_nbr:h.c_out] = neighbours
        self._step(io, dt, now, h.last_footprint >= self.parallel_min_voxels)
        h.now = now + dt  # the same f64 sum as the update stage's tq
        h.last_footprint = float(io[:, h.c_nfoot].sum())
        return np.ndarray((n,), FOOTPRINT_DTYPE, io[:, h.c_out:].copy())  # a new array the caller owns

    @ti.func
    def _cone_clip(self, t_lo, t_hi, dx, dy, h, ct):
        """Narrow [t_lo, t_hi] (dz offsets along a z-row at (dx, dy) from the apex) to a superset of
        the cone d·x̂ > ct |d|, for ct > 0 (f64). The cone lies in d·x̂ > 0, and where |x̂_z| < ct the row
        meets it between the roots of (d·x̂)² = ct² |d|²; near-degenerate cases keep the wider bound."""
        if ct > 0:
            L0 = dx * h[0] + dy * h[1]
            hz = h[2]
            if hz > 1e-12:
                t_lo = ti.max(t_lo, -L0 / hz)
            elif hz < -1e-12:
                t_hi = ti.min(t_hi, -L0 / hz)
            elif L0 <= 0:
                t_hi = t_lo - 1.0
            A = hz * hz - ct * ct
            if A < -1e-3:
                B = 2 * L0 * hz
                C = L0 * L0 - ct * ct * (dx * dx + dy * dy)
                D = B * B - 4 * A * C
                if D < -1e-12 * (B * B + 4 * ti.abs(A * C)):
                    t_hi = t_lo - 1.0
                else:
                    sq = ti.sqrt(ti.max(D, 0.0))
                    r1 = (-B + sq) / (2 * A)
                    r2 = (-B - sq) / (2 * A)
                    t_lo = ti.max(t_lo, ti.min(r1, r2))
                    t_hi = ti.min(t_hi, ti.max(r1, r2))
        return t_lo, t_hi

    @ti.func
    def _acos(self, c):
        """arccos: libm at f64; at f32 Abramowitz & Stegun 4.4.46 (|error| ≤ 2e-8 rad; 4.6e-7 rad once
        evaluated in f32), its polynomial in Estrin's scheme: a shorter dependency chain than Horner's."""
        phi = c
        if ti.static(self.real == ti.f64):
            phi = ti.acos(c)
        else:
            x = ti.abs(c)
            x2 = x * x
            x4 = x2 * x2
            p01 = ti.f32(1.5707963050) + ti.f32(-0.2145988016) * x
            p23 = ti.f32(0.0889789874) + ti.f32(-0.0501743046) * x
            p45 = ti.f32(0.0308918810) + ti.f32(-0.0170881256) * x
            p67 = ti.f32(0.0066700901) + ti.f32(-0.0012624911) * x
            p = (p01 + x2 * p23) + x4 * (p45 + x2 * p67)
            r = ti.sqrt(ti.max(ti.f32(0.0), 1 - x)) * p
            phi = r if c >= 0 else ti.f32(math.pi) - r
        return phi

    # ------------------------------------------------------------------ the kernel's stages
    # Each stage is an inlined @ti.func: _step below is still one launch with the same operations in
    # the same order as before the split (results are bitwise those of the one-body kernel).
    @ti.func
    def _agent_prologue(self, io: ti.template(), a):
        """Stage 0, agent a: its constants (ag), tight footprint box (agi), neighbour table and wave."""
        P = ti.static(self._cin)
        org = ti.static(self.origin)
        sp = ti.static(self.spacing)
        shape = ti.static(self.shape)
        pa = ti.static(self.per_axis)
        yaw = io[a, P.yaw]
        pitch = io[a, P.pitch]
        alpha = io[a, P.half_angle]
        R = io[a, P.sensing_range]
        cy, sy, cp, spi = ti.cos(yaw), ti.sin(yaw), ti.cos(pitch), ti.sin(pitch)
        h = ti.Vector([cy * cp, sy * cp, -spi])
        ag = ti.static(self.ag)
        for d in ti.static(range(3)):
            ag[a, _AG.x + d] = io[a, P.position + d]
            ag[a, _AG.hx + d] = h[d]
        ag[a, _AG.dyaw_xy] = -sy * cp
        ag[a, _AG.dyaw_xy + 1] = cy * cp
        ag[a, _AG.dpitch] = -cy * spi
        ag[a, _AG.dpitch + 1] = -sy * spi
        ag[a, _AG.dpitch + 2] = -cp
        ct = ti.cos(alpha) - ti.f64(COS_SLACK)
        ag[a, _AG.cos_test_sq] = ct * ti.abs(ct)
        ag[a, _AG.cos_test] = ct
        ag[a, _AG.alpha] = alpha
        ag[a, _AG.mu] = io[a, P.mu]
        ag[a, _AG.R] = R
        ag[a, _AG.inner] = io[a, P.shell_inner]
        ag[a, _AG.outer] = io[a, P.shell_outer]
        # tight box of the spherical sector (as footprint_boxes); empty for an inactive agent
        agi = ti.static(self.agi)
        empty = 0
        if io[a, self._c_active] == 0:
            empty = 1
        for d in ti.static(range(3)):
            ang = ti.acos(ti.min(1.0, ti.max(-1.0, h[d])))
            hi_ext = R * ti.cos(ti.min(ti.max(0.0, ang - alpha), ti.f64(math.pi / 2))) + BOX_SLACK * R
            lo_ext = R * ti.cos(ti.min(ti.max(0.0, (ti.f64(math.pi) - ang) - alpha), ti.f64(math.pi / 2))) + BOX_SLACK * R
            flo = ti.ceil((io[a, P.position + d] - lo_ext - ti.f64(org[d])) / ti.f64(sp[d]) - 0.5)
            fhi = ti.floor((io[a, P.position + d] + hi_ext - ti.f64(org[d])) / ti.f64(sp[d]) - 0.5)
            lo = ti.cast(ti.min(ti.max(flo, 0.0), ti.f64(shape[d] - 1.0)), ti.i32)
            hi = ti.cast(ti.min(ti.max(fhi, -1.0), ti.f64(shape[d] - 1.0)), ti.i32)
            dim = ti.min(ti.max(0, hi - lo + 1), pa[d])
            if dim == 0:
                empty = 1
            agi[a, _AGI.lo + d] = lo
            agi[a, _AGI.dim + d] = dim
        if empty == 1:
            for d in ti.static(range(3)):
                agi[a, _AGI.dim + d] = 0
        # neighbour table: position and avoidance radius R_a + r_a + r_b (eq. 24)
        m = 0
        for b in range(ti.static(self.n_agents)):
            if io[a, self._c_nbr + b] != 0:
                for d in ti.static(range(3)):
                    self.nbt[a, m, _NBR.centre + d] = io[b, P.position + d]
                self.nbt[a, m, _NBR.radius] = R + io[a, P.body_radius] + io[b, P.body_radius]
                m += 1
        agi[a, _AGI.n_neighbours] = m
        # wave: after every lower-numbered agent whose box overlaps this one
        w = 0
        if empty == 0:
            for b in range(a):
                if agi[b, _AGI.dim] > 0:
                    ov = 1
                    for d in ti.static(range(3)):
                        if (agi[b, _AGI.lo + d] >= agi[a, _AGI.lo + d] + agi[a, _AGI.dim + d]
                                or agi[a, _AGI.lo + d] >= agi[b, _AGI.lo + d] + agi[b, _AGI.dim + d]):
                            ov = 0
                    if ov == 1:
                        w = ti.max(w, agi[b, _AGI.wave] + 1)
        agi[a, _AGI.wave] = w

    @ti.func
    def _chunk_table(self):
        """Stage 0, all agents: number the chunks in agent order; the work items of the chunk loop."""
        JB = ti.static(self.rows_per_chunk)
        agi = ti.static(self.agi)
        total = 0
        for a in range(ti.static(self.n_agents)):
            nrb = (agi[a, _AGI.dim + 1] + JB - 1) // JB
            nch = agi[a, _AGI.dim] * nrb
            agi[a, _AGI.first] = total
            agi[a, _AGI.n_chunks] = nch
            for c in range(nch):
                self.chunks[total + c, _CH.agent] = a
                self.chunks[total + c, _CH.i] = agi[a, _AGI.lo] + c // nrb
                self.chunks[total + c, _CH.j0] = agi[a, _AGI.lo + 1] + (c % nrb) * JB
            total += nch
        self.counts[_CNT.chunks] = total
        if ti.static(self.interleave):
            tasks = ti.max(MIN_TASKS_PER_THREAD * self.threads, (total + TASK_ITEMS - 1) // TASK_ITEMS)
            self.counts[_CNT.tasks] = tasks
            self.counts[_CNT.items] = tasks * TASK_ITEMS
        else:
            self.counts[_CNT.tasks] = 1
            self.counts[_CNT.items] = total

    @ti.func
    def _chunk_of(self, item):
        """The chunk of work item ``item``: on the CPU item (task p, slot l) is chunk l·n_tasks + p."""
        t = item
        if ti.static(self.interleave):
            t = (item % TASK_ITEMS) * self.counts[_CNT.tasks] + item // TASK_ITEMS
        return t

    @ti.func
    def _row_neighbours(self, a, count, px, py, row_nz: ti.template(), row_left: ti.template()):
        """The first ``count`` of agent a's neighbour balls that meet the z-row at (px, py) into row_nz
        (their z) and row_left (rb² − e_xy²); returns how many. Exact: ex²+ey² ≤ rb² is implied by
        ex²+ey²+ez² ≤ rb², so the voxel test loops over these only."""
        real = self.real
        nrow = 0
        for m in range(count):
            rb = real(self.nbt[a, m, _NBR.radius])
            ex = px - real(self.nbt[a, m, _NBR.centre])
            ey = py - real(self.nbt[a, m, _NBR.centre + 1])
            if ex * ex + ey * ey <= rb * rb:
                row_nz[nrow] = real(self.nbt[a, m, _NBR.centre + 2])  # the ball test per voxel is
                row_left[nrow] = rb * rb - (ex * ex + ey * ey)  # (p_z − z_b)² ≤ rb² − e_xy²
                nrow += 1
        return nrow

    @ti.func
    def _augmented_weight(self, px, py, pz, pxy2, inner2, outer2, nrow, row_nz: ti.template(),
                          row_left: ti.template()):
        """Eq. 24–25, 29, 38: 0 outside the agent's shell or inside a neighbour's ball, else 1."""
        real = self.real
        rho2 = real(0.0)  # ρ², compared with the shell radii's signed squares
        if ti.static(self.use_scale):
            ss = ti.static(self.shell_scale)
            rho = ti.max(ti.abs(px) * real(ss[0]), ti.abs(py) * real(ss[1]), ti.abs(pz) * real(ss[2]))
            rho2 = rho * rho
        else:
            rho2 = pxy2 + pz * pz
        weight = real(1.0)
        if rho2 <= inner2 or rho2 > outer2:
            weight = real(0.0)
        else:
            for l in range(nrow):
                ez = pz - row_nz[l]
                if ez * ez <= row_left[l]:
                    weight = real(0.0)
        return weight

    @ti.func
    def _chunk_integrals(self, t, dt: ti.f64, now: ti.f64):
        """Stage 1, chunk t: its partial sums of ê_i and the a_ik integrands at Q(t) (no atomics) and its
        footprint list (index, S_i dt). Along each z-row only the k-range inside the sensing sphere
        and cone is visited; a voxel is rejected by the sphere and cone tests (no sqrt/acos) before
        S_i, its derivatives and the augmented weight are evaluated; Q is read only where S_i > 0."""
        real = self.real
        N = ti.static(self.n_agents)
        JB = ti.static(self.rows_per_chunk)
        org = ti.static(self.origin)
        sp = ti.static(self.spacing)
        cstar = ti.f64(self.c_star)
        a = self.chunks[t, _CH.agent]
        i = self.chunks[t, _CH.i]
        j0 = self.chunks[t, _CH.j0]
        ag = ti.static(self.ag)
        agi = ti.static(self.agi)
        ax64 = ag[a, _AG.x]
        ay64 = ag[a, _AG.x + 1]
        az64 = ag[a, _AG.x + 2]
        hx = real(ag[a, _AG.hx])
        hy = real(ag[a, _AG.hx + 1])
        hz = real(ag[a, _AG.hx + 2])
        yx64 = ag[a, _AG.dyaw_xy]
        yy64 = ag[a, _AG.dyaw_xy + 1]
        tx64 = ag[a, _AG.dpitch]
        ty64 = ag[a, _AG.dpitch + 1]
        tz64 = ag[a, _AG.dpitch + 2]
        ctq = real(ag[a, _AG.cos_test_sq])
        ct64 = ag[a, _AG.cos_test]
        h64 = ti.Vector([ag[a, _AG.hx], ag[a, _AG.hx + 1], ag[a, _AG.hx + 2]])
        alpha = real(ag[a, _AG.alpha])
        mu = real(ag[a, _AG.mu])
        R64 = ag[a, _AG.R]
        R = real(R64)
        R2 = R * R
        muk = mu * R2 - 1
        inner64 = ag[a, _AG.inner]
        outer64 = ag[a, _AG.outer]
        inner2 = real(inner64 * ti.abs(inner64))  # ρ ≤ inner ⇔ ρ² ≤ inner·|inner| (ρ ≥ 0)
        outer2 = real(outer64 * ti.abs(outer64))
        nn = agi[a, _AGI.n_neighbours]
        hz_step = real(sp[2])
        cstar_r = real(cstar)
        klo = agi[a, _AGI.lo + 2]
        khi = klo + agi[a, _AGI.dim + 2] - 1
        j1 = ti.min(j0 + JB, agi[a, _AGI.lo + 1] + agi[a, _AGI.dim + 1])
        base = t * ti.static(self.chunk)
        cnt = 0
        e_true = ti.f64(0.0)
        e_aug = ti.f64(0.0)
        a0 = ti.f64(0.0)
        sx = ti.f64(0.0)
        sy_ = ti.f64(0.0)
        sz = ti.f64(0.0)
        syaw = ti.f64(0.0)
        spitch = ti.f64(0.0)
        row_nz = ti.Vector([0.0] * N, dt=real)  # per row: neighbour balls' z and rb² − e_xy²
        row_left = ti.Vector([0.0] * N, dt=real)
        px64 = ti.f64(org[0]) + (ti.cast(i, ti.f64) + 0.5) * ti.f64(sp[0])
        dx64 = px64 - ax64
        px = real(px64)
        dx = real(dx64)
        for j in range(j0, j1):
            py64 = ti.f64(org[1]) + (ti.cast(j, ti.f64) + 0.5) * ti.f64(sp[1])
            dy64 = py64 - ay64
            rem = R64 * R64 - dx64 * dx64 - dy64 * dy64
            if rem > 0:
                py = real(py64)
                dy = real(dy64)
                half = ti.sqrt(rem)
                t_lo, t_hi = self._cone_clip(-half, half, dx64, dy64, h64, ct64)
                fk0 = ti.ceil((az64 + t_lo - ti.f64(org[2])) / ti.f64(sp[2]) - 0.5) - 1.0
                fk1 = ti.floor((az64 + t_hi - ti.f64(org[2])) / ti.f64(sp[2]) - 0.5) + 1.0
                k0 = ti.cast(ti.max(fk0, ti.cast(klo, ti.f64)), ti.i32)
                k1 = ti.cast(ti.min(fk1, ti.cast(khi, ti.f64)), ti.i32)
                rxy2 = dx * dx + dy * dy
                dxy = dx * hx + dy * hy
                nrow = self._row_neighbours(a, nn if k0 <= k1 else 0, px, py, row_nz, row_left)
                pxy2 = px * px + py * py
                pz0 = ti.f64(org[2]) + (ti.cast(k0, ti.f64) + 0.5) * ti.f64(sp[2])
                dz0 = real(pz0 - az64)
                pz0_r = real(pz0)
                r_e = real(0.0)  # this row's sums (at most per_axis voxels, at the field's precision)
                r_eaug = real(0.0)
                r_a0 = real(0.0)
                r_g = real(0.0)
                r_gz = real(0.0)
                r_f = real(0.0)
                r_fz = real(0.0)
                for k in range(k0, k1 + 1):
                    dz = dz0 + ti.cast(k - k0, real) * hz_step  # centre of voxel k, from the apex
                    r2 = rxy2 + dz * dz
                    dot = dxy + dz * hz
                    if r2 < R2 and r2 > 0 and dot * ti.abs(dot) > ctq * r2:
                        ir = ti.rsqrt(r2)  # 1 / r
                        c = ti.min(dot * ir, real(1.0))
                        c2 = alpha - self._acos(c)  # eq. 3b, 4
                        c1 = R2 - r2
                        k1c = real(2.0)  # ∂c1/∂p = k1c · d
                        if mu * r2 < 1:  # β = μ r² < 1 (eq. 3a)
                            c1 = r2 * muk
                            k1c = -2 * muk
                        if ti.static(self.c1_normalised):  # eq. 3a divided by R² (README)
                            c1 /= R2
                            k1c /= R2
                        if c1 > 0 and c2 > 0:
                            v = self.q[i, j, k]
                            if self._inside(v):
                                qv = self._decayed(-v, i, j, k, now)  # Q(t): -v without decay
                                itot = 1 / (c1 + c2)
                                S = c1 * c2 * itot  # eq. 5
                                # where Q ≥ C* every integrand of ê_i and the a_ik vanishes (h' = h'' = 0)
                                if ti.cast(qv, ti.f64) < cstar:
                                    f1 = c2 * itot
                                    f2 = c1 * itot
                                    s1 = f1 * f1 * k1c  # ∂S/∂c1 · k1c, with ∂c1/∂p = k1c · d
                                    f = real(0.0)  # ∂S/∂c2 / (r sin φ)
                                    cr = real(0.0)
                                    q2 = r2 - dot * dot  # r² sin² φ
                                    if q2 > real(SIN2_EPS) * r2:  # sin φ > SIN_PHI_EPS, as the reference
                                        f = f2 * f2 * ti.rsqrt(q2)
                                        cr = c * ir
                                    pz = pz0_r + ti.cast(k - k0, real) * hz_step
                                    weight = self._augmented_weight(px, py, pz, pxy2, inner2, outer2, nrow,
                                                                    row_nz, row_left)
                                    dtrue = cstar_r - qv
                                    dfa = dtrue * weight
                                    w1 = 3 * dfa * dfa  # h'
                                    r_e -= 3 * dtrue * dtrue * S  # eq. 12
                                    r_eaug -= w1 * S
                                    r_a0 += 6 * dfa * S * S  # eq. 16, h''
                                    # ∂S/∂p = (s1 + f c/r) d − f x̂, ∂S/∂Ψ = f d·∂x̂/∂Ψ, ∂S/∂Θ = f d·∂x̂/∂Θ:
                                    # along a row d_x, d_y are fixed, so four sums carry all five a_ik
                                    gw = w1 * (s1 + f * cr)
                                    fw = w1 * f
                                    r_g += gw
                                    r_gz += gw * dz
                                    r_f += fw
                                    r_fz += fw * dz
                                self.cidx[base + cnt] = ((j - j0) << 16) | (k - klo)
                                self.cs[base + cnt] = real(ti.cast(S, ti.f64) * dt)
                                cnt += 1
                # the row's sums into the chunk's (f64): eq. 16–21 integrands, see above
                e_true += ti.cast(r_e, ti.f64)
                e_aug += ti.cast(r_eaug, ti.f64)
                a0 += ti.cast(r_a0, ti.f64)
                g64 = ti.cast(r_g, ti.f64)
                f64_ = ti.cast(r_f, ti.f64)
                sx += dx64 * g64 - h64[0] * f64_
                sy_ += dy64 * g64 - h64[1] * f64_
                sz += ti.cast(r_gz, ti.f64) - h64[2] * f64_
                syaw += (dx64 * yx64 + dy64 * yy64) * f64_
                spitch += (dx64 * tx64 + dy64 * ty64) * f64_ + tz64 * ti.cast(r_fz, ti.f64)
        self.chunks[t, _CH.count] = cnt
        self.partial[t, _PART.e_hat] = e_true
        self.partial[t, _PART.e_hat_aug] = e_aug
        self.partial[t, _PART.a0] = a0
        self.partial[t, _PART.a_position] = sx
        self.partial[t, _PART.a_position + 1] = sy_
        self.partial[t, _PART.a_position + 2] = sz
        self.partial[t, _PART.a_yaw] = syaw
        self.partial[t, _PART.a_pitch] = spitch
        self.partial[t, _PART.n_footprint] = ti.cast(cnt, ti.f64)

    @ti.func
    def _update_chunk(self, t, dt: ti.f64, now: ti.f64):
        """Stage 2, chunk t: Q += S dt over its footprint list; its exact ΔE, Δcovered and Δsensed into the
        partials. With decay: Q(now + dt) = Q(now)·e^{−δ dt} + S dt and tq = now + dt (a voxel already updated
        this step has tq = now + dt, so it adds S dt undecayed); ΔE, Δcovered and Δsensed are then sensing's part."""
        cstar = ti.f64(self.c_star)
        i = self.chunks[t, _CH.i]
        j0 = self.chunks[t, _CH.j0]
        k0 = self.agi[self.chunks[t, _CH.agent], _AGI.lo + 2]
        base = t * ti.static(self.chunk)
        de = ti.f64(0.0)
        dcov = ti.f64(0.0)
        dsen = ti.f64(0.0)
        for e in range(self.chunks[t, _CH.count]):
            code = self.cidx[base + e]
            j = j0 + (code >> 16)
            k = k0 + (code & 0xFFFF)
            old = self._decayed(-self.q[i, j, k], i, j, k, now + dt)  # -q[i, j, k] without decay
            new = old + self.cs[base + e]
            self.q[i, j, k] = -new
            if ti.static(self.decay):
                self.tq[i, j, k] = now + dt
            wo = ti.max(0.0, cstar - ti.cast(old, ti.f64))
            wn = ti.max(0.0, cstar - ti.cast(new, ti.f64))
            de += wn * wn * wn - wo * wo * wo
            if old < cstar and new >= cstar:
                dcov += 1.0
            if old <= 0 and new > 0:  # first sensed (Q > 0)
                dsen += 1.0
        self.partial[t, _PART.delta_E] = de
        self.partial[t, _PART.delta_covered] = dcov
        self.partial[t, _PART.delta_sensed] = dsen

    @ti.func
    def _reduce_agent(self, io: ti.template(), a):
        """Stage 3, agent a: its FOOTPRINT_DTYPE record is the sum of its chunks' partials, in chunk order."""
        CO = ti.static(self._c_out)
        for col in ti.static(range(FOOTPRINT_WORDS)):
            io[a, CO + col] = 0.0
        for c in range(self.agi[a, _AGI.n_chunks]):
            t = self.agi[a, _AGI.first] + c
            for col in ti.static(range(FOOTPRINT_WORDS)):
                io[a, CO + col] += self.partial[t, col]

    @ti.kernel
    def _step(self, io: ti.types.ndarray(dtype=ti.f64, ndim=2), dt: ti.f64, now: ti.f64, parallel: ti.template()):
        N = ti.static(self.n_agents)
        # 0. serial prologue: per-agent constants, boxes, neighbour tables and waves; the chunk table
        ti.loop_config(serialize=True)
        for a in range(N):
            self._agent_prologue(io, a)
        ti.loop_config(serialize=True)
        for _ in range(1):
            self._chunk_table()
        # 1. integrals at Q(t), one partial sum and one footprint list per chunk
        # Taichi 1.7 on the CPU runs a range-for in tasks of at least 512 iterations (loop_config's
        # block_dim is not honoured), so a loop over a few hundred chunks would run on one thread. We
        # loop over ``n_tasks`` blocks of 512 items instead (see _chunk_of): a bijection onto the
        # chunks whatever block size Taichi picks, so results never depend on it.
        ti.loop_config(serialize=not parallel, block_dim=TASK_ITEMS)
        for item in range(self.counts[_CNT.items]):
            t = self._chunk_of(item)
            if t < self.counts[_CNT.chunks]:
                self._chunk_integrals(t, dt, now)
        # 2. Q += S_i dt, every voxel's additions in agent order; exact ΔE and Δcovered per chunk
        if ti.static(self.update == "serial"):
            ti.loop_config(serialize=True)
            for t in range(self.counts[_CNT.chunks]):  # chunks are numbered in agent order
                self._update_chunk(t, dt, now)
        else:
            for w in ti.static(range(N)):
                for t in range(self.counts[_CNT.chunks]):
                    if self.agi[self.chunks[t, _CH.agent], _AGI.wave] == w:
                        self._update_chunk(t, dt, now)
        # 3. per-agent sums in chunk order
        ti.loop_config(serialize=True)
        for a in range(N):
            self._reduce_agent(io, a)


def _describe(x) -> str:
    """A short description of an array argument for error messages."""
    if isinstance(x, np.ndarray):
        return f"shape {x.shape}, dtype {x.dtype}"
    return type(x).__name__


def footprint_boxes(grid: Grid, agents: np.ndarray, active: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
    """Tight voxel-index bounding box (lo (N,3), dims (N,3)) of each agent's spherical sector.

    ``agents`` is an (N,) AGENT_DTYPE array. Along an axis e the sector reaches
    R·cos(max(0, ∠(e, x̂_B) − α)) (and the apex, 0), widened by ``BOX_SLACK``·R. Inactive agents
    get an empty box. The kernel computes the same boxes.
    """
    yaw, pitch = agents["yaw"], agents["pitch"]
    xb = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)], axis=1)
    ang = np.arccos(np.clip(xb, -1.0, 1.0))  # angle to +e for each axis
    alpha = agents["half_angle"][:, None]
    R = agents["sensing_range"][:, None]
    hi_ext = R * np.cos(np.minimum(np.maximum(0.0, ang - alpha), np.pi / 2)) + BOX_SLACK * R
    lo_ext = R * np.cos(np.minimum(np.maximum(0.0, (np.pi - ang) - alpha), np.pi / 2)) + BOX_SLACK * R
    pos = agents["position"]
    lo = np.ceil((pos - lo_ext - grid.origin) / grid.spacing - 0.5).astype(np.int64)
    hi = np.floor((pos + hi_ext - grid.origin) / grid.spacing - 0.5).astype(np.int64)
    lo = np.clip(lo, 0, np.asarray(grid.shape) - 1)
    hi = np.clip(hi, -1, np.asarray(grid.shape) - 1)
    dims = np.maximum(0, hi - lo + 1)
    dims[~active] = 0
    return lo.astype(np.int32), dims.astype(np.int32)


# ----------------------------------------------------------------------------- reuse across simulations

POOL_PER_LAYOUT = 2  # idle fields kept per layout
MAX_LAYOUTS_PER_PROCESS = 40  # Taichi 1.7 crashes after ~45-100 pointer-SNode fields in one process


def _layout_key(grid: Grid, c_star: float, n_agents: int, max_range: float, dtype: str, shell_scale, chunk: int,
                update, c1_normalised: bool = False, decay_rate: float = 0.0, decay_map=None) -> tuple:
    import hashlib

    digest = hashlib.sha1(np.packbits(grid.mask).tobytes()).hexdigest()
    scale = None if shell_scale is None else tuple(float(v) for v in np.asarray(shell_scale).ravel())
    key = (tuple(grid.origin.tolist()), tuple(grid.spacing.tolist()), grid.shape, digest, float(c_star),
           int(n_agents), float(max_range), dtype, scale, int(chunk), update, bool(c1_normalised))
    if decay_map is not None:
        return key + ("decay_map", hashlib.sha1(np.ascontiguousarray(decay_map, dtype=np.float64)).hexdigest())
    if decay_rate:
        return key + ("decay_rate", float(decay_rate))
    return key


class FieldPool:
    """Idle CoverageFields by layout, for the Taichi program that is running now.

    Each CoverageField compiles its own kernels, and Taichi 1.7 corrupts its heap after a few
    dozen sparse fields (and a few hundred compiled field kernels) in one process; reusing an idle
    field of the same layout avoids that and the compile, and ``max_layouts`` turns the crash
    into a clear error. The fields belong to one Taichi program: every call compares the running
    program with the one this pool's fields were made in (by identity, through a weak reference:
    never an address that a new program could reuse) and forgets all of them when it has changed,
    so a re-initialised runtime starts empty. Nothing is stored on Taichi's objects.
    """

    def __init__(self, per_layout: int = POOL_PER_LAYOUT, max_layouts: int = MAX_LAYOUTS_PER_PROCESS) -> None:
        self.per_layout = int(per_layout)
        self.max_layouts = int(max_layouts)
        self._program: "weakref.ref | None" = None
        self._idle: "dict[tuple, list[CoverageField]]" = {}
        self._made = 0

    def _sync(self) -> "weakref.ref | None":
        """The running program (a weak reference); forget every field when it is not the pool's."""
        prog = ti.lang.impl.get_runtime().prog
        if prog is None or self._program is None or self._program() is not prog:
            self._program = None if prog is None else weakref.ref(prog)
            self._idle = {}
            self._made = 0
        return self._program

    @property
    def fields_made(self) -> int:
        """Fields this pool has built in the running Taichi program."""
        self._sync()
        return self._made

    def idle(self) -> int:
        """Idle fields held for the running Taichi program."""
        self._sync()
        return sum(len(v) for v in self._idle.values())

    def acquire(self, grid: Grid, c_star: float, n_agents: int, max_range: float, dtype: str = "f32",
                shell_scale=None, chunk: int = 256, update=None, c1_normalised: bool = False,
                decay_rate: float = 0.0, decay_map=None) -> CoverageField:
        """A CoverageField for this layout with Q = 0 at time 0: an idle one, or a new one (at most ``max_layouts``)."""
        key = _layout_key(grid, c_star, n_agents, max_range, dtype, shell_scale, chunk, update, c1_normalised,
                          decay_rate, decay_map)
        self._sync()
        idle = self._idle.get(key)
        if idle:
            field = idle.pop()
            field.load(np.zeros(grid.shape))
            field.grid = grid
            return field
        if self._made >= self.max_layouts:
            raise SimulationError(
                f"this process has built {self._made} coverage fields of distinct layouts; Taichi 1.7 corrupts its "
                f"memory beyond about {MAX_LAYOUTS_PER_PROCESS + 5} sparse fields per process. Run further layouts in "
                "a new process (taichi-cov scale and compare do); simulations of one layout reuse their field")
        field = CoverageField(grid, c_star, n_agents, max_range, dtype=dtype, shell_scale=shell_scale, chunk=chunk,
                              update=update, c1_normalised=c1_normalised, decay_rate=decay_rate, decay_map=decay_map)
        program = self._sync()  # building the first field may have started Taichi
        self._made += 1
        field._pool_slot = (self, program, key)
        return field

    def release(self, field: CoverageField) -> None:
        """Give a field back for reuse (or free it when its layout has ``per_layout`` idle fields already).
        A field of an earlier Taichi program, or of another pool, is left alone."""
        pool, program, key = getattr(field, "_pool_slot", (None, None, None))
        if pool is not self or field.closed or self._sync() is not program:
            return
        idle = self._idle.setdefault(key, [])
        if field not in idle:
            if len(idle) < self.per_layout:
                idle.append(field)
            else:
                field.close()


#: the process's pool. Module-level on purpose, and the only such state: the limits it guards are
#: those of Taichi's runtime, which is itself one per process, so simulations made independently
#: (tests, studies, the CLI) must share it; it holds nothing beyond the running Taichi program's
#: fields and empties itself when that program is replaced (README deviation 19).
FIELD_POOL = FieldPool()


def acquire_field(grid: Grid, c_star: float, n_agents: int, max_range: float, dtype: str = "f32",
                  shell_scale=None, chunk: int = 256, update=None, c1_normalised: bool = False,
                  decay_rate: float = 0.0, decay_map=None) -> CoverageField:
    """A CoverageField for this layout with Q = 0, from the process's pool (see :class:`FieldPool`)."""
    return FIELD_POOL.acquire(grid, c_star, n_agents, max_range, dtype=dtype, shell_scale=shell_scale, chunk=chunk,
                              update=update, c1_normalised=c1_normalised, decay_rate=decay_rate, decay_map=decay_map)


def release_field(field: CoverageField) -> None:
    """Give a field back to the process's pool for reuse."""
    FIELD_POOL.release(field)
