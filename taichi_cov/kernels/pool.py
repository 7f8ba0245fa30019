"""Reuse of coverage fields across simulations: a compile cache, by capacity class (deviation 110).

Each :class:`~.footprint.CoverageField` compiles its own kernels, specialised on its capacity class
(the sizes its storage is allocated with) and the scenario's constants, not on its layout: the layout's
values are read at run time. So a simulation that reuses an idle field of its class skips the compile,
whatever its layout: an idle field of the same layout is only cleared, one of another layout of the
class gets the new layout loaded (:meth:`~.footprint.CoverageField.relayout`). The fields are all
dense (no pointer SNodes), so there is no limit on the layouts a process may build: an idle field is
freed when its class has ``per_layout`` idle fields already, or when the pool holds ``max_idle`` idle
fields in all (the one idle longest goes first).
"""
from __future__ import annotations

import hashlib
import weakref

import numpy as np
import taichi as ti

from geometry.grid import Grid

from geometry.blocks import BlockLayout

from .footprint import CoverageField, field_capacity

POOL_PER_LAYOUT = 2  #: idle fields kept per capacity class (the name is older than the classes)
POOL_MAX_IDLE = 16  #: idle fields kept in all (their memory is the domain's: a bound, not a refusal)


def _class_key(grid: Grid, layout: BlockLayout, c_star: float, n_agents: int, max_range: float, dtype: str,
               shell_scale, chunk: int, update, c1_normalised: bool = False, decay_rate: float = 0.0, decay_map=None,
               n_envs: int = 1) -> tuple:
    """What makes two fields share their compiled kernels: the scenario's constants the kernels are specialised
    on and the layout's capacity class (deviation 110), not the layout."""
    scale = None if shell_scale is None else tuple(float(v) for v in np.asarray(shell_scale).ravel())
    cap = field_capacity(layout, grid.spacing, max_range, chunk, n_agents, n_envs)
    rate = "decay_map" if decay_map is not None else float(decay_rate)
    return (tuple(cap), float(c_star), int(n_agents), float(max_range), dtype, scale, int(chunk), update,
            bool(c1_normalised), rate, int(n_envs))


def _layout_key(grid: Grid, c_star: float, n_agents: int, max_range: float, dtype: str, shell_scale, chunk: int,
                update, c1_normalised: bool = False, decay_rate: float = 0.0, decay_map=None, n_envs: int = 1) -> tuple:
    digest = grid.mask_digest()  # by x plane: no box-sized temporary (README deviation 113)
    scale = None if shell_scale is None else tuple(float(v) for v in np.asarray(shell_scale).ravel())
    key = (tuple(grid.origin.tolist()), tuple(grid.spacing.tolist()), grid.shape, digest, float(c_star),
           int(n_agents), float(max_range), dtype, scale, int(chunk), update, bool(c1_normalised))
    if n_envs != 1:  # a field of several environments (env_slabs)
        key += ("n_envs", int(n_envs))
    if decay_map is not None:
        return key + ("decay_map", hashlib.sha1(np.ascontiguousarray(decay_map, dtype=np.float64)).hexdigest())
    if decay_rate:
        return key + ("decay_rate", float(decay_rate))
    return key


class FieldPool:
    """Idle CoverageFields by capacity class, for the Taichi program that is running now.

    The fields belong to one Taichi program: every call compares the running program with the one
    this pool's fields were made in (by identity, through a weak reference: never an address that a
    new program could reuse) and forgets all of them when it has changed, so a re-initialised runtime
    starts empty. Nothing is stored on Taichi's objects.
    """

    def __init__(self, per_layout: int = POOL_PER_LAYOUT, max_idle: int = POOL_MAX_IDLE) -> None:
        self.per_layout = int(per_layout)
        self.max_idle = int(max_idle)
        self._program: "weakref.ref | None" = None
        self._idle: "dict[tuple, list[CoverageField]]" = {}  # insertion order: the layout released longest ago first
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
                decay_rate: float = 0.0, decay_map=None, n_envs: int = 1) -> CoverageField:
        """A CoverageField for this layout with Q = 0 at time 0: an idle one of its capacity class (of this layout
        first: it is only cleared; else another layout's, given this one), or a new one."""
        layout = BlockLayout(grid.mask)  # refuses a box or a domain past the 32-bit index range
        lkey = _layout_key(grid, c_star, n_agents, max_range, dtype, shell_scale, chunk, update, c1_normalised,
                           decay_rate, decay_map, n_envs)
        key = _class_key(grid, layout, c_star, n_agents, max_range, dtype, shell_scale, chunk, update, c1_normalised,
                         decay_rate, decay_map, n_envs)
        self._sync()
        idle = self._idle.get(key)
        if idle:
            same = [f for f in idle if f._pool_layout == lkey]
            field = same[-1] if same else idle[-1]
            idle.remove(field)
            if not idle:
                del self._idle[key]
            if same:
                field.reset()
                field.grid = grid
            else:
                field.relayout(grid, layout, decay_map)
                field._pool_layout = lkey
            return field
        field = CoverageField(grid, c_star, n_agents, max_range, dtype=dtype, shell_scale=shell_scale, chunk=chunk,
                              update=update, c1_normalised=c1_normalised, decay_rate=decay_rate, decay_map=decay_map,
                              n_envs=n_envs, layout=layout)
        program = self._sync()  # building the first field may have started Taichi
        self._made += 1
        field._pool_slot = (self, program, key)
        field._pool_layout = lkey
        return field

    def release(self, field: CoverageField) -> None:
        """Give a field back for reuse (or free it when its class has ``per_layout`` idle fields already).
        A field of an earlier Taichi program, or of another pool, is left alone."""
        pool, program, key = getattr(field, "_pool_slot", (None, None, None))
        if pool is not self or field.closed or self._sync() is not program:
            return
        idle = self._idle.pop(key, [])  # re-inserted last: the most recently released class
        if field not in idle:
            if len(idle) < self.per_layout:
                idle.append(field)
            else:
                field.close()
        self._idle[key] = idle
        while self.idle() > self.max_idle:  # free the fields of the class released longest ago
            oldest = next(iter(self._idle))
            self._idle[oldest].pop(0).close()
            if not self._idle[oldest]:
                del self._idle[oldest]


#: the process's pool. Module-level on purpose, and the only such state: it caches compiled fields of
#: Taichi's runtime, which is itself one per process, so simulations made independently (tests, studies,
#: the CLI) share it; it holds nothing beyond the running Taichi program's fields and empties itself when
#: that program is replaced (README deviation 19).
FIELD_POOL = FieldPool()


def acquire_field(grid: Grid, c_star: float, n_agents: int, max_range: float, dtype: str = "f32",
                  shell_scale=None, chunk: int = 256, update=None, c1_normalised: bool = False,
                  decay_rate: float = 0.0, decay_map=None, n_envs: int = 1) -> CoverageField:
    """A CoverageField for this layout with Q = 0, from the process's pool (see :class:`FieldPool`); ``n_envs``:
    a field of several environments (:mod:`.env_slabs`)."""
    return FIELD_POOL.acquire(grid, c_star, n_agents, max_range, dtype=dtype, shell_scale=shell_scale, chunk=chunk,
                              update=update, c1_normalised=c1_normalised, decay_rate=decay_rate, decay_map=decay_map,
                              n_envs=n_envs)


def layout_key(grid: Grid, c_star: float, n_agents: int, max_range: float, dtype: str = "f32", shell_scale=None,
               chunk: int = 256, update=None, c1_normalised: bool = False, decay_rate: float = 0.0,
               decay_map=None) -> tuple:
    """What makes two fields interchangeable (:func:`acquire_field`'s arguments): the pool's key."""
    return _layout_key(grid, c_star, n_agents, max_range, dtype, shell_scale, chunk, update, c1_normalised,
                       decay_rate, decay_map)


def release_field(field: CoverageField) -> None:
    """Give a field back to the process's pool for reuse."""
    FIELD_POOL.release(field)


def compiled_kernel_count() -> int:
    """Kernels Taichi has compiled in this process for coverage fields and their planning sums (every field's
    instantiations of every kernel): what a new layout of an idle field's class does not add to (deviation 110)."""
    from .planning import ShellCubeSums

    total = 0
    for cls in (CoverageField, ShellCubeSums):
        for name in dir(cls):
            kernel = getattr(getattr(cls, name, None), "_primal", None)
            if kernel is not None and hasattr(kernel, "compiled_kernels"):
                total += len(kernel.compiled_kernels)
    return total
