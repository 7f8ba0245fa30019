"""Several environments on one coverage field (issue 21): one slab of the payload each, one launch a step.

A :class:`~.footprint.CoverageField` made with ``n_envs = B`` stores B copies of the layout's payload
(env e's words at ``e · payload_size``) and steps all B teams of ``n_agents`` in one footprint launch
(:meth:`~.footprint.CoverageField.footprint_batch`): agent row r belongs to env r // n_agents, reads and
writes its env's slab, sees neighbours of its own team only, and its sums, updates and epilogue are those
of a field of one environment, bitwise. One field tree for all B: one compile, no per-process field limit.

:class:`EnvSlab` is env e's view of such a field: what a :class:`~taichi_cov.step.simulation.Simulation` and its
protocol use of a field (Q at voxels, the epilogue's rows, the planning sums, reset, Q as an array), so an
environment's simulation runs on its slab unchanged. Not with information decay (the field keeps one clock).
"""

import numpy as np
import taichi as ti

from .block_field import _LAY
from .planning import ShellCubeSums
from .records import STAGE_OUT_DTYPE


class EnvKernels:
    """Mixin of :class:`~.footprint.CoverageField`: reads and writes of one environment's slab."""

    @ti.kernel
    def _gather_envs(self, ijk: ti.types.ndarray(dtype=ti.i32, ndim=2), out: ti.types.ndarray(ndim=1),
                     outside: ti.f64):
        """out[n] = Q of env ijk[n, 3] at voxel ijk[n, :3], ``outside`` where that is no domain voxel (or off the
        box); no decay."""
        ti.loop_config(serialize=ti.static(self.interleave))
        L = ti.static(_LAY)
        shape = ti.Vector([self._lay_i(L.shape), self._lay_i(L.shape + 1), self._lay_i(L.shape + 2)])
        words = self._payload_words()
        for n in range(ijk.shape[0]):
            v = self.real(outside)
            i, j, k = ijk[n, 0], ijk[n, 1], ijk[n, 2]
            if 0 <= i < shape[0] and 0 <= j < shape[1] and 0 <= k < shape[2]:
                e = self.payload_index(i, j, k)
                if e >= 0:
                    w = self.q[ijk[n, 3] * words + e]
                    if self.is_inside(w):
                        v = -w
            out[n] = v

    @ti.kernel
    def _clear_slab(self, base: ti.i32):
        for e in range(base, base + self._payload_words()):
            if self.is_inside(self.q[e]):
                self.q[e] = -self.real(0.0)

    @ti.kernel
    def _slab_values(self, out: ti.types.ndarray(ndim=1), base: ti.i32):
        for e in range(self._payload_words()):
            v = self.q[base + e]
            w = self.real(0.0)
            if self.is_inside(v):
                w = -v
            out[e] = w

    def values_at_envs(self, ijk: np.ndarray, env: np.ndarray, outside: float = 0.0) -> np.ndarray:
        """Q at voxels ``ijk`` ((M, 3) indices, any integers) of environments ``env`` ((M,)), float64, in one launch;
        ``outside`` where a point is no domain voxel."""
        pts = np.empty((len(ijk), 4), dtype=np.int32)
        pts[:, :3] = ijk
        pts[:, 3] = env
        return self.values_at_points(pts, outside)

    def values_at_points(self, pts: np.ndarray, outside: float = 0.0) -> np.ndarray:
        """:meth:`values_at_envs` of (M, 4) int32 rows (i, j, k, env)."""
        out = np.empty(len(pts), dtype=self._real_np())
        if len(out):
            self._gather_envs(pts, out, float(outside))
        return out.astype(np.float64)

    def stage_outputs_all(self) -> np.ndarray:
        """The last launch's epilogue outputs of every agent row, a new (n_rows,) STAGE_OUT_DTYPE array."""
        h = self._host
        c = self._sout.a
        return np.ndarray((self.n_rows,), STAGE_OUT_DTYPE, h.io[:, c:c + STAGE_OUT_DTYPE.itemsize // 8].copy())


class EnvSlab:
    """Environment ``env``'s view of a field of several environments: the field interface a Simulation uses."""

    decay = False

    def __init__(self, field, env: int) -> None:
        if not 0 <= env < field.n_envs:
            raise ValueError(f"env = {env}: the field has environments 0 … {field.n_envs - 1}")
        self.field = field
        self.env = int(env)
        n = field.n_agents
        self.rows = slice(env * n, (env + 1) * n)
        self.grid = field.grid
        self.layout = field.layout
        self.epilogue = field.epilogue
        self.n_agents = n
        self.max_range = field.max_range
        self.payload_size = field.payload_size
        self.stage_inputs = field.stage_rows[self.rows]  # a view: the simulation writes its epilogue inputs here
        self._planning_sums = _SlabSums(ShellCubeSums.of(field), self.env)  # what ShellCubeSums.of(slab) returns
        self.now = 0.0
        self.closed = False
        #: what the field was made for (``kernels.pool.layout_key``; set by its maker), checked by a simulation on it
        self.layout_key = getattr(field, "layout_key", None)

    def values_at(self, ijk: np.ndarray) -> np.ndarray:
        """Q at the voxels ``ijk`` ((M, 3) indices) of this environment, float64."""
        ijk = np.asarray(ijk)
        return self.field.values_at_envs(ijk, np.full(len(ijk), self.env, dtype=np.int32))

    def footprint_step(self, *args, **kwargs):
        raise ValueError("an environment's slab is stepped with its batch (CoverageField.footprint_batch)")

    def stage_outputs(self) -> np.ndarray:
        return self.field.stage_outputs_all()[self.rows]

    def reset(self) -> None:
        """Q = 0 on this environment's domain voxels, at time 0."""
        self.field._clear_slab(self.env * self.payload_size)
        self.now = 0.0

    def _values(self) -> np.ndarray:
        out = np.empty(self.payload_size, dtype=self.field._real_np())
        self.field._slab_values(out, self.env * self.payload_size)
        return out[: self.layout.payload_size].reshape(self.layout.n_blocks, -1)

    def to_numpy(self) -> np.ndarray:
        """Q of this environment as a dense float64 array on the grid's shape."""
        return self.layout.to_dense(self._values()).astype(np.float64)

    def blocks(self) -> "tuple[np.ndarray, np.ndarray]":
        return self.layout.coords.copy(), self._values().astype(np.float64)

    def plane(self, j: int) -> np.ndarray:
        return self.to_numpy()[:, int(j), :]

    def close(self) -> None:
        self.closed = True  # the batch owns the field


class _SlabSums:
    """The planning sums kernel of a field, on one environment's slab (the protocol calls it as the field's)."""

    def __init__(self, kernel: ShellCubeSums, env: int) -> None:
        self.kernel, self.env = kernel, env

    def __call__(self, ranges, inner, outer, ball_centres, ball_radii, c_star) -> np.ndarray:
        return self.kernel(ranges, inner, outer, ball_centres, ball_radii, c_star, env=self.env)

