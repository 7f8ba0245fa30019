"""The coverage field Q and its one-launch-per-step footprint kernel.

:class:`CoverageField` stores Q in the static block layout of :mod:`.block_field` (block table,
dense per-block payload; "inside the domain" is the sign bit of the stored word), reads and
writes it through :mod:`.host_io` and sums over it in :mod:`.full_pass`; this module holds the
footprint kernel's stages.

Each step is one kernel launch for all agents, with a single parallel loop (on this CPU every
parallel loop costs tens of µs of thread-pool wake-up, more than the work of a small one):

0. a serial prologue: per-agent trigonometry (on SPIR-V backends, which have no 64-bit cos, sin
   and acos, the host computes it: README deviation 57), the tight footprint bounding box (as
   :func:`footprint_boxes`), each agent's neighbour table and the chunk table. A chunk is
   ``rows_per_chunk`` z-rows of one x-plane of one agent's box;
1. over chunks in parallel: along each z-row, only the k-range inside the sensing sphere and cone
   (analytic bounds, one voxel wider) is visited, in two loops (issue 35): the first evaluates the
   sphere and cone tests, c1, c2, S_i and its derivatives for every voxel of the range with masks and
   ``ti.select`` and no memory read, a loop LLVM vectorises (8 f32 lanes on AVX2), and the augmented weight
   of each group of 8 voxels (deviation 128); the second reads Q and sums only where the first loop's tests
   pass (S_i > 0). The row's Q words are touched before the first loop, so their loads overlap it.
   Each chunk reduces ê_i and the a_ik integrands into its own partial sums (no atomics, so the
   result does not depend on thread scheduling). A *solo* chunk, one that no other agent's footprint
   box meets (:meth:`CoverageField._chunk_is_solo`; most chunks when agents are spread out), adds
   S_i dt to its voxels right there, with its exact ΔE, Δcovered and Δsensed (no other chunk reads or
   writes them this step, so the result is stage 2's); any other chunk keeps a compact list of its
   footprint voxels (payload index, S_i dt) for stage 2 (issue 35: the list's 8 B a voxel written and
   read back was most of the step's memory traffic);
2. Q += S_i dt over the lists of the chunks that are not solo, chunk by chunk in agent order (serial on the CPU; on a GPU in
   "waves" of agents whose boxes are pairwise disjoint, an agent always in a later wave than
   every lower-numbered agent whose box overlaps its own, so every voxel sees its additions in
   agent order either way), with the exact change of E and of the covered count per chunk;
3. a serial pass summing the partials of each agent in chunk order;
4. the epilogue (:mod:`.epilogue`, serial): per agent a_i0..a_i5 in the body frame (eq. 16–21), the linear
   local law's command and the twelve guards of appendix 6.1 with the mode they propose (not on SPIR-V
   backends: :attr:`CoverageField.epilogue`).

Each stage is an inlined ``@ti.func`` (``_agent_prologue``, ``_chunk_table``, ``_chunk_integrals``,
``_update_chunk``, ``_reduce_agent``, ``_epilogue``), so a step is still one launch.

A field made with ``n_envs = B`` (:mod:`.env_slabs`) runs the same stages for B teams in one launch
(:meth:`CoverageField.footprint_batch`): agent row r is agent r % N of env r // N, on env r // N's slab
of the payload, with its own team's neighbours, waves and level-flight test.

I/O is by name: :meth:`CoverageField.footprint_step` takes an (N,) array of :data:`AGENT_DTYPE`
records, an (N,) bool ``active`` and an (N, N) bool neighbour matrix, and returns a new (N,) array
of :data:`FOOTPRINT_DTYPE` records; the epilogue's inputs are written into
:attr:`CoverageField.stage_inputs` before the call and its outputs read with
:meth:`CoverageField.stage_outputs` after. Inside, the per-agent and per-chunk tables have named
columns (``_AG``, ``_AGI``, ``_NBR``, ``_CH``); the host packs the inputs into one float64 buffer (a kernel argument
costs launch time) whose columns, like those of the per-chunk partial sums, are the dtypes' field
offsets.

The math is the same as :mod:`taichi_cov.model.reference`; tests compare the two. Results are
bitwise reproducible for the same inputs and the same ``rows_per_chunk``.
"""


import math

import numpy as np
import taichi as ti

from geometry.grid import Grid
from geometry import portable as pm

from . import portable_ti as _pt
from .block_field import (_LAY, MIN_CHUNKS, MIN_PAYLOAD, MIN_ROW, MIN_SCRATCH, MIN_TABLE_AXIS, BlockStorage, Capacity,
                          capacity_class)
from .env_slabs import EnvKernels
from .epilogue import StepEpilogue
from .full_pass import FullPass
from .host_io import HostIO
from geometry.blocks import BLOCK_VOXELS, INDEX_LIMIT, BlockLayout
from .records import (_AG, _AGI, _CH, _CNT, _NBR, _PART, _TRIG, AGENT_DTYPE, AGENT_WORDS, FOOTPRINT_DTYPE, FOOTPRINT_WORDS,
                      STAGE_IN_DTYPE, STAGE_OUT_DTYPE, _F8, _columns)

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


class _StepIO:
    """What :meth:`CoverageField.footprint_step` reads every call, on a plain object: every attribute
    read of a ``@ti.data_oriented`` object runs Taichi's Python ``__getattribute__`` (~0.3 µs)."""

    __slots__ = ("io", "n", "c_agent", "c_active", "c_nbr", "c_out", "c_range", "c_nfoot", "max_range",
                 "c_trig", "last_footprint", "now")

    def __init__(self, io: np.ndarray, n: int, c_agent: int, c_active: int, c_nbr: int, c_out: int, c_range: int,
                 c_nfoot: int, max_range: float, c_trig: int) -> None:
        self.c_trig = c_trig  # first column of the host's trigonometry (_TRIG), −1 where the kernel computes it
        self.io, self.n, self.c_agent, self.c_active, self.c_nbr, self.c_out = io, n, c_agent, c_active, c_nbr, c_out
        self.c_range, self.c_nfoot, self.max_range = c_range, c_nfoot, max_range
        self.last_footprint = 0.0  # footprint voxels of the previous step (picks the serial or parallel loop)
        self.now = 0.0  # the time Q is at: readers of a decaying field see Q decayed to it


@ti.data_oriented
class CoverageField(BlockStorage, HostIO, FullPass, StepEpilogue, EnvKernels):
    """Q(t, p̃) (eq. 6–7) on a block-sparse Taichi field, with the footprint kernel for ``n_agents``.

    ``chunk`` is the target number of box voxels per parallel work item (rounded to whole
    z-rows); ``update`` is ``"serial"`` or ``"waves"`` for step 2 (default: serial on the CPU).

    Information decay (dQ/dt = Σ S_i − δ Q): ``decay_rate`` δ [1/s], or ``decay_map`` (a per-voxel
    rate on the grid's shape; then ``decay_rate`` is ignored). Decay is lazy and exact for the
    exponential: each voxel keeps its Q and the time ``tq`` it was last updated (a second payload in the
    same order), every reader sees Q(tq)·e^{−δ (now − tq)}, and the update stage writes Q(t + dt) =
    Q(t)·e^{−δ dt} + S dt and tq = t + dt only where agents sense, so a step costs what a step without
    decay costs. Without decay none of this is compiled (``ti.static``): the kernel is the same code.
    """

    def __init__(self, grid: Grid, c_star: float, n_agents: int, max_range: float,
                 dtype: str = "f32", shell_scale: "np.ndarray | None" = None, chunk: int = 256,
                 update: "str | None" = None, c1_normalised: bool = False, decay_rate: float = 0.0,
                 decay_map: "np.ndarray | None" = None, n_envs: int = 1, layout: "BlockLayout | None" = None,
                 capacity: "Capacity | None" = None) -> None:
        if layout is None:
            layout = BlockLayout(grid.mask)  # refuses a box or a domain past the 32-bit index range
        self.decay_rate = float(decay_rate)
        if not 0.0 <= self.decay_rate < math.inf:
            raise ValueError(f"decay_rate = {decay_rate}: must be finite and >= 0 1/s")
        decay_map = _checked_decay_map(decay_map, grid)
        self.use_rate_map = decay_map is not None
        #: compile the lazy decay in (a static flag: without decay the kernels are the code of no decay)
        self.decay = self.use_rate_map or self.decay_rate > 0
        self.c1_normalised = bool(c1_normalised)
        self.grid = grid
        self.c_star = float(c_star)
        self.n_agents = int(n_agents)
        #: environments stepped together (issue 21): ``n_envs`` teams of ``n_agents``, each on its own slab of
        #: the payload (env e's voxel at ``e · payload_size + payload_index``), in one launch (:mod:`.env_slabs`)
        self.n_envs = int(n_envs)
        if self.n_envs < 1 or (self.n_envs > 1 and self.n_agents < 1):
            raise ValueError(f"n_envs = {n_envs}: must be >= 1 (and > 1 only with agents)")
        if self.n_envs > 1 and self.decay:
            raise ValueError("n_envs > 1: a field with information decay keeps one clock; use one field per environment")
        self.n_rows = self.n_envs * self.n_agents  #: agent rows of a step: every environment's team
        self.max_range = float(max_range)
        self.chunk_target = int(chunk)  #: the ``chunk`` asked for: the extents of each layout follow from it
        need = field_capacity(layout, grid.spacing, self.max_range, self.chunk_target, self.n_agents, self.n_envs)
        if capacity is None:
            capacity = need
        elif not capacity_holds(capacity, need):
            raise ValueError(f"capacity {tuple(capacity)} does not hold this layout's {tuple(need)}")
        self.real = ti.f32 if dtype == "f32" else ti.f64
        self.itype = ti.i32 if dtype == "f32" else ti.i64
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
        #: SPIR-V backends (Vulkan, Metal, OpenGL) have no 64-bit cos, sin, acos or exp: the host computes
        #: the per-agent trigonometry (the CPU and CUDA keep it in the kernel), and Q must be f32
        self.host_trig = cfg.arch not in (ti.x64, ti.arm64, ti.cuda)
        #: the kernel computes the step's epilogue (:mod:`.epilogue`): not where the host computes the trigonometry
        #: (there the caller keeps the NumPy references; :meth:`stage_outputs` then proposes no mode)
        self.epilogue = not self.host_trig
        if self.host_trig and dtype != "f32":
            raise ValueError(f"dtype = {dtype!r}: the {cfg.arch.name} backend has no 64-bit cos, acos or exp; "
                             "use dtype = 'f32' there, or arch cpu or cuda for 'f64'")
        self.threads = int(cfg.cpu_max_num_threads) if self.interleave else 1
        #: footprint voxels (of the previous step) from which the CPU loop goes parallel (GPUs: always).
        #: Serial and parallel steps give bitwise the same results (each chunk sums on its own).
        self.parallel_min_voxels = PARALLEL_MIN_VOXELS if self.interleave else 0
        if self.interleave and self.threads == 1:
            self.parallel_min_voxels = math.inf  # one thread: the pool would only add its wake-up cost
        self._set_grid(grid, layout)
        n = max(self.n_agents, 1)
        rows = max(self.n_rows, 1)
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

        self._place_storage(fb, capacity)
        self.ag = dense(ti.f64, (rows, _AG.width))
        self.agi = dense(ti.i32, (rows, _AGI.width))
        self.nbt = dense(ti.f64, (rows, n, _NBR.width))
        self.chunks = dense(ti.i32, (capacity.chunks, _CH.width))
        self.counts = dense(ti.i32, _CNT.width)
        self.partial = dense(ti.f64, (capacity.chunks, FOOTPRINT_WORDS))  # columns _PART
        self.cidx = dense(ti.i32, capacity.scratch)  # chunk t's list at t · chunk (the layout's chunk: _LAY)
        self.cs = dense(self.real, capacity.scratch)
        self._place_full_pass(dense)
        self._tree = fb.finalize()
        # host-side I/O buffer, one row per agent (of every environment): AGENT_DTYPE | active | neighbour row | FOOTPRINT_DTYPE,
        # passed to the kernel as one float64 array (one argument: each one costs launch time)
        io = np.dtype([("agent", AGENT_DTYPE), ("active", _F8), ("neighbours", _F8, (n,)),
                       ("out", FOOTPRINT_DTYPE), ("stage_in", STAGE_IN_DTYPE), ("stage_out", STAGE_OUT_DTYPE)]
                      + [("trig", _F8, (_TRIG.width,))])  # issue 34: the host's portable trigonometry, every arch
        col = {name: io.fields[name][1] // 8 for name in io.names}
        self._sin = _columns(STAGE_IN_DTYPE, col["stage_in"])  # the epilogue's columns, by name, in the kernel
        self._sout = _columns(STAGE_OUT_DTYPE, col["stage_out"])
        self._trig = type(_TRIG)(*(col["trig"] + v for v in _TRIG))
        self._c_active, self._c_nbr, self._c_out = col["active"], col["neighbours"], col["out"]
        self._cin = _columns(AGENT_DTYPE, col["agent"])  # the agent's fields, by name, in the kernel
        self._host = _StepIO(np.zeros((rows, io.itemsize // 8), dtype=np.float64), self.n_agents, col["agent"],
                             self._c_active, self._c_nbr, self._c_out, self._cin.sensing_range,
                             self._c_out + _PART.n_footprint, self.max_range,
                             col["trig"] if self.host_trig else -1)
        recs = self._host.io.view(io)[:, 0]
        #: (N,) STAGE_IN_DTYPE view onto the kernel's I/O rows: what the epilogue reads (the caller writes it);
        #: with several environments, env 0's rows (:attr:`stage_rows` has them all)
        self.stage_rows = recs["stage_in"]
        self.stage_inputs = self.stage_rows[: self.n_agents]
        self._stage_out = recs["stage_out"]
        self._stage_out["next_mode"] = -1.0  # no mode proposed until an epilogue has run
        self._fill_storage(decay_map)

    def _set_grid(self, grid: Grid, layout: BlockLayout) -> None:
        """The host's values of a layout (its grid and the footprint's extents), for :meth:`_fill_storage`."""
        self.grid = grid
        self.origin = [float(v) for v in grid.origin]
        self.spacing = [float(v) for v in grid.spacing]
        self.shape = grid.shape
        self.voxel_volume = float(grid.voxel_volume)
        # scratch: the bounding box of one footprint has at most per_axis voxels along each axis
        self.per_axis, self.rows_per_chunk, self.chunk, self.max_chunks = _extents(
            self.spacing, self.max_range, self.chunk_target, self.n_rows)
        self._set_layout(layout)

    @property
    def capacity_class(self) -> tuple:
        """The field's capacity class (:class:`~.block_field.Capacity`, flattened): fields of one class share their
        compiled kernels' shape, and a field serves every layout whose :func:`field_capacity` is its class."""
        c = self.capacity
        return (*c.table, c.payload, c.chunks, c.scratch, c.row)

    def relayout(self, grid: Grid, layout: "BlockLayout | None" = None,
                 decay_map: "np.ndarray | None" = None) -> None:
        """Load another layout into this field's storage (deviation 110): Q = 0 on its domain voxels at time 0, the
        kernels already compiled for the field run on it unchanged. ``decay_map``: as the constructor's (a field
        made with one needs one). Refused with one line when the layout does not fit the field's capacity."""
        layout = BlockLayout(grid.mask) if layout is None else layout
        decay_map = _checked_decay_map(decay_map, grid)
        if (decay_map is not None) != self.use_rate_map:
            raise ValueError("decay_map: give one exactly when the field was made with one")
        need = field_capacity(layout, grid.spacing, self.max_range, self.chunk_target, self.n_agents, self.n_envs)
        if not capacity_holds(self.capacity, need):
            raise ValueError(f"layout needs capacity {tuple(need)}, this field holds {tuple(self.capacity)}")
        self._set_grid(grid, layout)
        self._fill_storage(decay_map)
        self._host.now = 0.0
        self._host.last_footprint = 0.0
        self._stage_out["next_mode"] = -1.0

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
        if self.n_envs != 1:
            raise ValueError(f"footprint_step: this field steps {self.n_envs} environments; use footprint_batch")
        return self._footprint(agents, active, neighbours, (self._host.n, self._host.n), dt, t)

    def footprint_batch(self, agents: np.ndarray, active: np.ndarray, neighbours: np.ndarray,
                        dt: float) -> np.ndarray:
        """:meth:`footprint_step` for every environment of the field in one launch (issue 21): ``agents`` and
        ``active`` have n_envs · N rows, env e's team in rows e·N … e·N + N − 1, ``neighbours`` is
        (n_envs · N, N) (row i: the agents of i's team that augment its map). Each environment's Q is on its own
        slab and its agents' sums, updates and epilogue are those of :meth:`footprint_step` on a field of one
        environment, bitwise (no decay: no clock). Returns the (n_envs · N,) records."""
        rows = self.n_rows
        return self._footprint(agents, active, neighbours, (rows, self._host.n), dt, None, rows)

    def _footprint(self, agents, active, neighbours, nbr_shape, dt, t, rows=None) -> np.ndarray:
        h = self._host
        n = h.n if rows is None else rows
        if not (isinstance(agents, np.ndarray) and (agents.dtype is AGENT_DTYPE or agents.dtype == AGENT_DTYPE)):
            raise ValueError(f"agents: expected a NumPy array of AGENT_DTYPE, got {_describe(agents)}")
        if agents.shape != (n,):
            raise ValueError(f"agents of shape {agents.shape}, expected ({n},): one record per agent of this field")
        if not (isinstance(active, np.ndarray) and active.dtype.kind == "b" and active.shape == (n,)):
            raise ValueError(f"active: expected an ({n},) bool array, got {_describe(active)}")
        if not (isinstance(neighbours, np.ndarray) and neighbours.dtype.kind == "b" and neighbours.shape == nbr_shape):
            raise ValueError(f"neighbours: expected an {nbr_shape} bool matrix, got {_describe(neighbours)}")
        dt = float(dt)
        if not 0.0 <= dt < math.inf:
            raise ValueError(f"dt = {dt}: must be finite and >= 0")
        now = h.now if t is None else float(t)
        if not abs(now) < math.inf:
            raise ValueError(f"t = {t}: must be finite")
        if n == 0:
            h.now = now + dt
            return np.zeros(0, dtype=FOOTPRINT_DTYPE)
        io = h.io[:n]  # scratch, rewritten every call: a refused call below leaves nothing behind
        if not agents.flags.c_contiguous:
            agents = np.ascontiguousarray(agents)
        io[:, h.c_agent:h.c_active] = agents.view(np.float64).reshape(n, AGENT_WORDS)
        r_max = io[:, h.c_range].max()
        if not r_max <= h.max_range:
            raise ValueError(f"sensing_range {r_max} exceeds the field's max_range {h.max_range}")
        io[:, h.c_active] = active
        io[:, h.c_nbr:h.c_out] = neighbours
        if h.c_trig >= 0:  # SPIR-V: the host's trigonometry (elsewhere the kernel's prologue, deviation 129)
            io[:, h.c_trig:h.c_trig + _TRIG.width] = _agent_trig(agents, io[:, self._sin.roll])
        self._step(h.io, dt, now, h.last_footprint >= self.parallel_min_voxels)
        h.now = now + dt  # the same f64 sum as the update stage's tq
        h.last_footprint = float(io[:, h.c_nfoot].sum())
        return np.ndarray((n,), FOOTPRINT_DTYPE, io[:, h.c_out:h.c_out + FOOTPRINT_WORDS].copy())  # the caller's

    def stage_outputs(self) -> np.ndarray:
        """The last step's epilogue (:mod:`.epilogue`) as a new (N,) STAGE_OUT_DTYPE array: a_i0..a_i5 in the body
        frame, the linear law's command, the proposed mode and the guards. It reads :attr:`stage_inputs` as they
        were at that step; without an epilogue (:attr:`epilogue` False) ``next_mode`` is −1."""
        h = self._host
        c = self._sout.a  # the first column of the contiguous STAGE_OUT_DTYPE block
        return np.ndarray((h.n,), STAGE_OUT_DTYPE, h.io[:h.n, c:c + STAGE_OUT_DTYPE.itemsize // 8].copy())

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
    def _acos(self, c, zb):
        """arccos: libm at f64; at f32 Abramowitz & Stegun 4.4.46 (|error| ≤ 2e-8 rad; 4.6e-7 rad once
        evaluated in f32), its polynomial in Estrin's scheme: a shorter dependency chain than Horner's."""
        phi = c
        if ti.static(self.real == ti.f64):
            phi = _pt.acos(c, zb)  # geometry.portable's, not libm's (issue 34)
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
        alpha = io[a, P.half_angle]
        R = io[a, P.sensing_range]
        cy, sy, cp, spi, ca = ti.f64(0.0), ti.f64(0.0), ti.f64(0.0), ti.f64(0.0), ti.f64(0.0)
        T = ti.static(self._trig)
        if ti.static(not self.host_trig):
            self._agent_trig(io, a)
        # geometry.portable's values (the same bits on every machine, issue 34): the host's on SPIR-V, which has no
        # 64-bit cos, sin, acos at all, else portable_ti's here (deviation 129)
        cy, sy, cp, spi, ca = io[a, T.cos_yaw], io[a, T.sin_yaw], io[a, T.cos_pitch], io[a, T.sin_pitch], \
            io[a, T.cos_alpha]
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
        ct = ca - ti.f64(COS_SLACK)
        ag[a, _AG.cos_test_sq] = ct * ti.abs(ct)
        ag[a, _AG.cos_test] = ct
        ag[a, _AG.alpha] = alpha
        ag[a, _AG.zero] = io[a, T.zero]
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
            c_hi, c_lo = ti.f64(0.0), ti.f64(0.0)  # the sector's reach along ±e_d, in units of R
            c_hi, c_lo = io[a, self._trig.box_hi + d], io[a, self._trig.box_lo + d]
            hi_ext = R * c_hi + BOX_SLACK * R
            lo_ext = R * c_lo + BOX_SLACK * R
            org_d = self.lay[_LAY.origin + d]  # the layout's values, read at run time (deviation 110)
            sp_d = self.lay[_LAY.spacing + d]
            last = self.lay[_LAY.shape + d] - 1.0
            flo = ti.ceil((io[a, P.position + d] - lo_ext - org_d) / sp_d - 0.5)
            fhi = ti.floor((io[a, P.position + d] + hi_ext - org_d) / sp_d - 0.5)
            lo = ti.cast(ti.min(ti.max(flo, 0.0), last), ti.i32)
            hi = ti.cast(ti.min(ti.max(fhi, -1.0), last), ti.i32)
            dim = ti.min(ti.max(0, hi - lo + 1), self._lay_i(_LAY.per_axis + d))
            if dim == 0:
                empty = 1
            agi[a, _AGI.lo + d] = lo
            agi[a, _AGI.dim + d] = dim
        if empty == 1:
            for d in ti.static(range(3)):
                agi[a, _AGI.dim + d] = 0
        # neighbour table: position and avoidance radius R_a + r_a + r_b (eq. 24); b counts in a's team
        first = self._env_of(a) * ti.static(self.n_agents)
        m = 0
        for b in range(ti.static(self.n_agents)):
            if io[a, self._c_nbr + b] != 0:
                for d in ti.static(range(3)):
                    self.nbt[a, m, _NBR.centre + d] = io[first + b, P.position + d]
                self.nbt[a, m, _NBR.radius] = R + io[a, P.body_radius] + io[first + b, P.body_radius]
                m += 1
        agi[a, _AGI.n_neighbours] = m
        # wave: after every lower-numbered agent of its team whose box overlaps this one
        w = 0
        if empty == 0:
            for b in range(first, a):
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
    def _agent_trig(self, io: ti.template(), a):
        """Agent row a's :data:`~.records._TRIG` columns as the host's :func:`_agent_trig` computes them, with
        :mod:`.portable_ti` (bitwise :mod:`geometry.portable`): ~6 µs for ten agents in the serial prologue where
        NumPy took ~0.2 ms a step on the host (issue 35, deviation 129). Not on SPIR-V backends (no f64 trig)."""
        P = ti.static(self._cin)
        T = ti.static(self._trig)
        zb = ti.bit_cast(io[a, T.zero], ti.u64)  # the run-time zero of portable_ti's fences (the host's 0.0)
        alpha = io[a, P.half_angle]
        # run-time loops, so each function is inlined once (the step kernel's compile time): sin and cos of yaw,
        # pitch, roll and α (portable's cos is sincos's), then cos of the sector's six reach angles
        ang = ti.Vector([io[a, P.yaw], io[a, P.pitch], io[a, self._sin.roll], alpha])
        sc = ti.Vector([0.0] * 8, dt=ti.f64)
        for q in range(4):
            s_, c_ = _pt.sincos(ang[q], zb)
            sc[2 * q] = s_
            sc[2 * q + 1] = c_
        sy, cy, sp, cp = sc[0], sc[1], sc[2], sc[3]
        io[a, T.cos_yaw] = cy
        io[a, T.sin_yaw] = sy
        io[a, T.cos_pitch] = cp
        io[a, T.sin_pitch] = sp
        io[a, T.cos_roll] = sc[5]
        io[a, T.sin_roll] = sc[4]
        io[a, T.cos_alpha] = sc[7]
        xb = ti.Vector([cy * cp, sy * cp, -sp])
        for r in range(6):  # _sector_reach: axis r // 2, along +e_d (r even: ang − α) or −e_d ((π − ang) − α)
            x = ti.min(ti.max(xb[r // 2], -1.0), 1.0)
            ad = _pt.acos(x, zb)
            back = _pt._s(_pt._s(_pt._c(math.pi), ad, zb), alpha, zb)  # (π − ang) − α, unfused
            arg = ti.select(r % 2 == 0, ad - alpha, back)
            c = _pt.cos(ti.min(ti.max(0.0, arg), _pt._c(math.pi / 2)), zb)
            if r % 2 == 0:
                io[a, T.box_hi + r // 2] = c
            else:
                io[a, T.box_lo + r // 2] = c

    @ti.func
    def _env_of(self, a):
        """The environment of agent row a (0 with one environment): its team's first row is env · n_agents, its
        payload slab starts at env · payload_size."""
        env = 0
        if ti.static(self.n_envs > 1):
            env = a // ti.static(self.n_agents)
        return env

    @ti.func
    def _chunk_table(self):
        """Stage 0, all agents: number the chunks in agent order; the work items of the chunk loop."""
        JB = self._lay_i(_LAY.rows_per_chunk)
        agi = ti.static(self.agi)
        total = 0
        for a in range(ti.static(self.n_rows)):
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
    def _shell_weight(self, px, py, pz, pxy2, inner2, outer2):
        """Eq. 29, 38 without a branch: 0 outside the agent's shell, else 1 (the caller applies the neighbour balls,
        eq. 24–25, over a group of voxels: see the geometry loop of :meth:`_chunk_integrals`)."""
        real = self.real
        rho2 = real(0.0)  # ρ², compared with the shell radii's signed squares
        if ti.static(self.use_scale):
            rho = self._shell_norm(px, py, pz, real)
            rho2 = rho * rho
        else:
            rho2 = pxy2 + pz * pz  # the Euclidean ρ², from the row's pxy2 (no sqrt per voxel)
        return ti.select((rho2 <= inner2) | (rho2 > outer2), real(0.0), real(1.0))

    @ti.func
    def _chunk_integrals(self, t, dt: ti.f64, now: ti.f64):
        """Stage 1, chunk t: its partial sums of ê_i and the a_ik integrands at Q(t) (no atomics) and its
        footprint list (index, S_i dt). Along each z-row only the k-range inside the sensing sphere
        and cone is visited, in two loops: the geometry (tests, S_i and its derivatives) of every voxel of the
        range, branch-free and vectorised, into the chunk's per-row arrays (``g_*``); then, where its tests pass,
        Q, the augmented weight, the sums and the update. Each voxel's operations are those of the one scalar
        loop before (issue 35; benchmarks/footprint_ab.py checks Q and every output bitwise)."""
        real = self.real
        N = ti.static(self.n_agents)
        JB = self._lay_i(_LAY.rows_per_chunk)  # the layout's values, read at run time (deviation 110)
        org = ti.Vector([self.lay[_LAY.origin], self.lay[_LAY.origin + 1], self.lay[_LAY.origin + 2]])
        sp = ti.Vector([self.lay[_LAY.spacing], self.lay[_LAY.spacing + 1], self.lay[_LAY.spacing + 2]])
        c0 = ti.Vector([self.lay[_LAY.centre], self.lay[_LAY.centre + 1], self.lay[_LAY.centre + 2]])  # voxel 0's
        cstar = ti.f64(self.c_star)
        a = self.chunks[t, _CH.agent]
        i = self.chunks[t, _CH.i]
        j0 = self.chunks[t, _CH.j0]
        ag = ti.static(self.ag)
        zb = ti.bit_cast(ag[a, _AG.zero], ti.u64)  # a zero the optimiser cannot see (portable_ti)
        zi = ti.cast(zb, self.itype)
        touch = ti.cast(0, self.itype)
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
        base = t * self._lay_i(_LAY.chunk)
        slab = self._env_of(a) * self._payload_words()
        solo = self._chunk_is_solo(a, i, j0, j1, klo, khi)
        de = ti.f64(0.0)  # a solo chunk's exact ΔE, Δcovered, Δsensed (stage 2's, fused: see _update_voxel)
        dcov = ti.f64(0.0)
        dsen = ti.f64(0.0)
        cnt = 0
        n_solo = 0  # footprint voxels of a solo chunk (updated here, not listed)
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
        # the geometry of a row's voxels, k − k0 (see the row's first loop); once per chunk, not per row
        PZ = ti.static(self.capacity.row)  # whole groups of 8 lanes (the geometry loop's), the class's most
        g_ok = ti.Vector([0] * PZ, dt=ti.i32)
        g_S = ti.Vector([0.0] * PZ, dt=real)
        g_S3 = ti.Vector([0.0] * PZ, dt=real)
        g_s1 = ti.Vector([0.0] * PZ, dt=real)
        g_f = ti.Vector([0.0] * PZ, dt=real)
        g_cr = ti.Vector([0.0] * PZ, dt=real)
        g_w = ti.Vector([0.0] * PZ, dt=real)
        px64 = ti.cast(i, ti.f64) * sp[0] + c0[0]  # origin + (i + ½) h, as folded (see _LAY.centre)
        dx64 = px64 - ax64
        px = real(px64)
        dx = real(dx64)
        for j in range(j0, j1):
            py64 = ti.cast(j, ti.f64) * sp[1] + c0[1]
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
                pz0 = ti.cast(k0, ti.f64) * sp[2] + c0[2]
                dz0 = real(pz0 - az64)
                pz0_r = real(pz0)
                r_e = real(0.0)  # this row's sums (at most per_axis voxels, at the field's precision)
                r_eaug = real(0.0)
                r_a0 = real(0.0)
                r_g = real(0.0)
                r_gz = real(0.0)
                r_f = real(0.0)
                r_fz = real(0.0)
                # the row's geometry first, a loop without memory reads or data-dependent branches (masks and
                # ti.select; masked-out voxels compute on safe values) that LLVM can vectorise (issue 35); a voxel
                # that passes gets the values of the scalar tests' operations in their order
                nk = k1 - k0 + 1
                # touch the row's Q words, one per block it crosses (a cache line), before the geometry loop: the
                # loads then overlap its arithmetic instead of stalling the Q pass (issue 35); their bits are ANDed
                # with the run-time zero, so ``touch`` is 0 and changes nothing
                for kb in range(k0 >> 3, ti.select(k0 <= k1, (k1 >> 3) + 1, k0 >> 3)):  # none for an empty row
                    eb = self.payload_index(i, j, ti.max(kb * 8, k0))
                    if eb >= 0:
                        touch |= ti.bit_cast(self.q[eb + slab], self.itype) & zi
                for grp in range((nk + 7) // 8):  # 8 lanes unrolled, lanes past k1 masked: straight-line code
                    for l in ti.static(range(8)):  # that LLVM packs into 8-wide vectors (rows shorter than 16)
                        kk = grp * 8 + l  # k − k0
                        lane = kk < nk
                        dz = dz0 + ti.cast(kk, real) * hz_step  # centre of voxel k, from the apex
                        r2 = rxy2 + dz * dz
                        dot = dxy + dz * hz
                        cone = lane & (r2 < R2) & (r2 > 0) & (dot * ti.abs(dot) > ctq * r2)
                        r2s = ti.select(cone, r2, R2)
                        ir = ti.rsqrt(r2s)  # 1 / r
                        c = ti.min(dot * ir, real(1.0))
                        c2 = alpha - self._acos(c, zb)  # eq. 3b, 4
                        near = mu * r2s < 1  # β = μ r² < 1 (eq. 3a)
                        c1 = ti.select(near, r2s * muk, R2 - r2s)
                        k1c = ti.select(near, -2 * muk, real(2.0))  # ∂c1/∂p = k1c · d
                        if ti.static(self.c1_normalised):  # eq. 3a divided by R² (README)
                            c1 /= R2
                            k1c /= R2
                        ok = cone & (c1 > 0) & (c2 > 0)
                        itot = 1 / ti.select(ok, c1 + c2, real(1.0))
                        f1 = c2 * itot
                        f2 = c1 * itot
                        q2 = r2s - dot * dot  # r² sin² φ
                        sin_ok = q2 > real(SIN2_EPS) * r2s  # sin φ > SIN_PHI_EPS, as the reference
                        g_ok[kk] = ti.select(ok, 1, 0)
                        S = c1 * c2 * itot  # eq. 5
                        g_S[kk] = S
                        g_S3[kk] = S * 3  # ê_i's 3 (C* − Q)² S as (C* − Q)² (3 S): the rounding it had before (see r_e)
                        g_s1[kk] = f1 * f1 * k1c  # ∂S/∂c1 · k1c, with ∂c1/∂p = k1c · d
                        g_f[kk] = ti.select(sin_ok, f2 * f2 * ti.rsqrt(ti.select(sin_ok, q2, real(1.0))), real(0.0))
                        g_cr[kk] = ti.select(sin_ok, c * ir, real(0.0))
                    # the augmented weight (eq. 24–25, 29, 38) of the group's lanes, 0 or 1: the shell test, then the
                    # row's neighbour balls one by one over all eight lanes (issue 35, deviation 128: per voxel it
                    # was a data-dependent loop in the scalar pass); the voxel centres' z as the scalar loop's
                    wv = ti.Vector([0.0] * 8, dt=real)
                    pzv = ti.Vector([0.0] * 8, dt=real)
                    for l in ti.static(range(8)):
                        pz = pz0_r + ti.cast(grp * 8 + l, real) * hz_step
                        pzv[l] = pz
                        wv[l] = self._shell_weight(px, py, pz, pxy2, inner2, outer2)
                    for m in range(nrow):
                        for l in ti.static(range(8)):
                            ez = pzv[l] - row_nz[m]
                            wv[l] = ti.select(ez * ez <= row_left[m], real(0.0), wv[l])
                    for l in ti.static(range(8)):
                        g_w[grp * 8 + l] = wv[l]
                for k in range(k0, k1 + 1):
                    dz = dz0 + ti.cast(k - k0, real) * hz_step  # centre of voxel k, from the apex
                    if g_ok[k - k0] != 0:  # the sphere, cone, c1 > 0 and c2 > 0 tests of the first loop
                        e = self.payload_index(i, j, k)
                        v = self.real(0.0)  # +0.0: outside the domain
                        if e >= 0:
                            e += slab
                            v = self.q[e]
                        if self.is_inside(v):
                            qv = self.decayed(-v, e, now)  # Q(t): -v without decay
                            S = g_S[k - k0]  # eq. 5
                            # where Q ≥ C* every integrand of ê_i and the a_ik vanishes (h' = h'' = 0)
                            if ti.cast(qv, ti.f64) < cstar:
                                s1 = g_s1[k - k0]  # ∂S/∂c1 · k1c
                                f = g_f[k - k0]  # ∂S/∂c2 / (r sin φ)
                                cr = g_cr[k - k0]
                                weight = g_w[k - k0]  # the geometry loop's augmented weight
                                dtrue = cstar_r - qv
                                dfa = dtrue * weight
                                w1 = 3 * dfa * dfa  # h'
                                r_e -= dtrue * dtrue * g_S3[k - k0]  # eq. 12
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
                            sdt = real(ti.cast(S, ti.f64) * dt)
                            if solo == 1:  # no other agent's box meets this chunk: update Q now
                                d0, d1, d2 = self._update_voxel(e, v, sdt, dt, now)
                                de += d0
                                dcov += d1
                                dsen += d2
                                n_solo += 1
                            else:
                                self.cidx[base + cnt] = e
                                self.cs[base + cnt] = sdt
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
        self.chunks[t, _CH.count] = cnt + ti.cast(touch, ti.i32)  # + 0: keeps the touches
        self.chunks[t, _CH.solo] = solo
        if solo == 1:
            self.partial[t, _PART.delta_E] = de
            self.partial[t, _PART.delta_covered] = dcov
            self.partial[t, _PART.delta_sensed] = dsen
        self.partial[t, _PART.e_hat] = e_true
        self.partial[t, _PART.e_hat_aug] = e_aug
        self.partial[t, _PART.a0] = a0
        self.partial[t, _PART.a_position] = sx
        self.partial[t, _PART.a_position + 1] = sy_
        self.partial[t, _PART.a_position + 2] = sz
        self.partial[t, _PART.a_yaw] = syaw
        self.partial[t, _PART.a_pitch] = spitch
        self.partial[t, _PART.n_footprint] = ti.cast(cnt + n_solo, ti.f64)

    @ti.func
    def _chunk_is_solo(self, a, i, j0, j1, klo, khi):
        """1 when chunk (plane i, rows j0 … j1 − 1, the agent's z-range klo … khi) of agent row a meets no other
        footprint box of its team: no other agent reads or adds to its voxels this step, so stage 1 adds
        S dt to them itself (in the order stage 2 would: the chunk's voxels once each, in visiting order)."""
        agi = ti.static(self.agi)
        first = self._env_of(a) * ti.static(self.n_agents)
        solo = 1
        for b in range(first, first + ti.static(self.n_agents)):
            if b != a and agi[b, _AGI.dim] > 0:
                if (agi[b, _AGI.lo] <= i < agi[b, _AGI.lo] + agi[b, _AGI.dim]
                        and j0 < agi[b, _AGI.lo + 1] + agi[b, _AGI.dim + 1] and agi[b, _AGI.lo + 1] < j1
                        and klo < agi[b, _AGI.lo + 2] + agi[b, _AGI.dim + 2] and agi[b, _AGI.lo + 2] <= khi):
                    solo = 0
        return solo

    @ti.func
    def _update_voxel(self, p, v, sdt, dt: ti.f64, now: ti.f64):
        """Q += S dt at payload index p whose stored word is v: returns its exact (ΔE, Δcovered, Δsensed) terms.
        With decay: Q(now + dt) = Q(now)·e^{−δ dt} + S dt and tq = now + dt (a voxel already updated this step
        has tq = now + dt, so it adds S dt undecayed); ΔE, Δcovered and Δsensed are then sensing's part."""
        cstar = ti.f64(self.c_star)
        old = self.decayed(-v, p, now + dt)  # -v without decay
        new = old + sdt
        self.q[p] = -new
        if ti.static(self.decay):
            self.tq[p] = now + dt
        wo = ti.max(0.0, cstar - ti.cast(old, ti.f64))
        wn = ti.max(0.0, cstar - ti.cast(new, ti.f64))
        dcov = ti.f64(0.0)
        dsen = ti.f64(0.0)
        if old < cstar and new >= cstar:
            dcov = 1.0
        if old <= 0 and new > 0:  # first sensed (Q > 0)
            dsen = 1.0
        return wn * wn * wn - wo * wo * wo, dcov, dsen

    @ti.func
    def _update_chunk(self, t, dt: ti.f64, now: ti.f64):
        """Stage 2, chunk t (not solo: a solo chunk updated its voxels in stage 1): Q += S dt over its footprint
        list; its exact ΔE, Δcovered and Δsensed into the partials (:meth:`_update_voxel`)."""
        if self.chunks[t, _CH.solo] == 0:
            base = t * self._lay_i(_LAY.chunk)
            de = ti.f64(0.0)
            dcov = ti.f64(0.0)
            dsen = ti.f64(0.0)
            for e in range(self.chunks[t, _CH.count]):
                p = self.cidx[base + e]  # the voxel's payload index
                d0, d1, d2 = self._update_voxel(p, self.q[p], self.cs[base + e], dt, now)
                de += d0
                dcov += d1
                dsen += d2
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
        N = ti.static(self.n_rows)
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
            for w in ti.static(range(self.n_agents)):  # waves are within a team: at most its size
                for t in range(self.counts[_CNT.chunks]):
                    if self.agi[self.chunks[t, _CH.agent], _AGI.wave] == w:
                        self._update_chunk(t, dt, now)
        # 3. per-agent sums in chunk order; 4. the epilogue: body-frame integrals, linear law, guards
        ti.loop_config(serialize=True)
        for _ in range(1):
            for a in range(N):
                self._reduce_agent(io, a)
            if ti.static(self.epilogue):
                self._epilogue(io)


def _checked_decay_map(decay_map, grid: Grid) -> "np.ndarray | None":
    """``decay_map`` as float64 on the grid's shape, finite and ≥ 0 (one line naming what is wrong otherwise)."""
    if decay_map is None:
        return None
    decay_map = np.asarray(decay_map, dtype=np.float64)
    if decay_map.shape != tuple(grid.shape):
        raise ValueError(f"decay_map of shape {decay_map.shape}, expected the grid's {tuple(grid.shape)}")
    if not np.all(np.isfinite(decay_map)) or np.any(decay_map < 0):
        raise ValueError("decay_map: rates must be finite and >= 0 1/s")
    return decay_map


def _extents(spacing, max_range: float, chunk: int, n_rows: int) -> "tuple[list[int], int, int, int]":
    """The footprint's extents on a grid of ``spacing``: voxels per axis of one footprint's box (``per_axis``),
    z-rows per chunk, voxels per chunk and the most chunks of a step (of ``n_rows`` agent rows)."""
    per_axis = [int(math.ceil(2 * max_range * (1 + BOX_SLACK) / float(h))) + 3 for h in spacing]
    px, py, pz = per_axis
    if max(py, pz) >= 2 ** 15:
        raise ValueError(f"sensing range {max_range} spans {max(py, pz)} voxels: at most 32767 per axis")
    rows_per_chunk = max(1, min(py, int(chunk) // pz))
    voxels = rows_per_chunk * pz  # most voxels one chunk visits
    max_chunks = n_rows * px * (-(-py // rows_per_chunk))
    if max_chunks * voxels >= INDEX_LIMIT:
        raise ValueError(f"footprint scratch of {max_chunks * voxels:.3g} voxels exceeds Taichi's 2^31 "
                         "index limit: fewer agents, a shorter sensing range or a coarser grid")
    return per_axis, rows_per_chunk, voxels, max_chunks


def field_capacity(layout: BlockLayout, spacing, max_range: float, chunk: int, n_agents: int,
                   n_envs: int = 1) -> Capacity:
    """The capacity class (deviation 110) of a field for ``layout`` on a grid of ``spacing``: each need rounded up
    by :func:`~.block_field.capacity_class`. Refuses (one line) what passes Taichi's 2^31 index limit."""
    slab = max(layout.n_blocks, 1) * BLOCK_VOXELS
    if n_envs * slab >= INDEX_LIMIT:
        raise ValueError(f"{n_envs} environments of {slab} stored voxels exceed Taichi's 2^31 index limit: "
                         "fewer environments or a coarser grid")
    per_axis, _, voxels, max_chunks = _extents(spacing, max_range, chunk, n_envs * n_agents)
    payload = capacity_class(slab, MIN_PAYLOAD)
    if n_envs * payload >= INDEX_LIMIT:  # the class's rounding must not pass the limit the need is under
        payload = slab
    table = tuple(capacity_class(n, MIN_TABLE_AXIS) for n in layout.nblocks)
    if int(np.prod(table)) >= INDEX_LIMIT:
        table = tuple(int(n) for n in layout.nblocks)
    scratch = capacity_class(max_chunks * voxels, MIN_SCRATCH)
    if scratch >= INDEX_LIMIT:
        scratch = max_chunks * voxels
    row = capacity_class(-(-per_axis[2] // 8) * 8, MIN_ROW)
    return Capacity(table, payload, capacity_class(max_chunks, MIN_CHUNKS), scratch, row)


def capacity_holds(cap: Capacity, need: Capacity) -> bool:
    """Whether a field of capacity ``cap`` holds a layout that needs ``need`` (every entry at least as large)."""
    return (all(c >= n for c, n in zip(cap.table, need.table)) and cap.payload >= need.payload
            and cap.chunks >= need.chunks and cap.scratch >= need.scratch and cap.row >= need.row)


def _describe(x) -> str:
    """A short description of an array argument for error messages."""
    if isinstance(x, np.ndarray):
        return f"shape {x.shape}, dtype {x.dtype}"
    return type(x).__name__


def _sector_reach(xb: np.ndarray, alpha: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
    """The spherical sector's reach along +e_d and −e_d in units of R, (N, 3) each: cos(max(0, ∠(±e_d, x̂_B) − α))."""
    ang = pm.acos(np.clip(xb, -1.0, 1.0))  # angle to +e for each axis (the same bits everywhere: issue 34)
    alpha = alpha[:, None]
    return (pm.cos(np.minimum(np.maximum(0.0, ang - alpha), np.pi / 2)),
            pm.cos(np.minimum(np.maximum(0.0, (np.pi - ang) - alpha), np.pi / 2)))


def _agent_trig(agents: np.ndarray, roll=None) -> np.ndarray:
    """The :data:`~.records._TRIG` columns of each agent, (N, width) float64: every arch reads them, computed by
    :mod:`geometry.portable` (issue 34); ``roll`` (N,) the epilogue's Φ (0 when not given)."""
    yaw, pitch = agents["yaw"], agents["pitch"]
    (sy, cy), (sp, cp) = pm.sincos(yaw), pm.sincos(pitch)
    sr, cr = pm.sincos(np.zeros(len(agents)) if roll is None else np.asarray(roll, dtype=np.float64))
    xb = np.stack([cy * cp, sy * cp, -sp], axis=1)
    hi, lo = _sector_reach(xb, agents["half_angle"])
    return np.column_stack([cy, sy, cp, sp, pm.cos(agents["half_angle"]), hi, lo, cr, sr, np.zeros(len(agents))])


def footprint_boxes(grid: Grid, agents: np.ndarray, active: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
    """Tight voxel-index bounding box (lo (N,3), dims (N,3)) of each agent's spherical sector.

    ``agents`` is an (N,) AGENT_DTYPE array. Along an axis e the sector reaches
    R·cos(max(0, ∠(e, x̂_B) − α)) (and the apex, 0), widened by ``BOX_SLACK``·R. Inactive agents
    get an empty box. The kernel computes the same boxes.
    """
    yaw, pitch = agents["yaw"], agents["pitch"]
    (sy, cy), (sp, cp) = pm.sincos(yaw), pm.sincos(pitch)
    xb = np.stack([cy * cp, sy * cp, -sp], axis=1)
    hi, lo = _sector_reach(xb, agents["half_angle"])
    R = agents["sensing_range"][:, None]
    hi_ext = R * hi + BOX_SLACK * R
    lo_ext = R * lo + BOX_SLACK * R
    pos = agents["position"]
    lo = np.ceil((pos - lo_ext - grid.origin) / grid.spacing - 0.5).astype(np.int64)
    hi = np.floor((pos + hi_ext - grid.origin) / grid.spacing - 0.5).astype(np.int64)
    lo = np.clip(lo, 0, np.asarray(grid.shape) - 1)
    hi = np.clip(hi, -1, np.asarray(grid.shape) - 1)
    dims = np.maximum(0, hi - lo + 1)
    dims[~active] = 0
    return lo.astype(np.int32), dims.astype(np.int32)
