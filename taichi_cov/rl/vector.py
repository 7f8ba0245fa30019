"""B environments stepped together (a Gymnasium 1.x ``VectorEnv``): arrays with leading axes (B, N, …).

Each environment is its own :class:`~taichi_cov.step.simulation.Simulation`, on its slab of one coverage
field with an environment axis (:mod:`taichi_cov.kernels.env_slabs`): a step is every simulation's
Python up to the kernel, one footprint launch for all B, then every simulation's Python after it
(:func:`taichi_cov.step.teams.step_teams`); the actions are checked and scaled, and the rewards,
flags and observations gathered, for all B at once. A scenario with information decay keeps one
field per environment (its field has one clock), at most ``max_fields`` of them (README deviation 73).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..domain import BASE_BYTES, RUN_BYTES, available_memory, estimate_memory, format_bytes
from ..scenario import Scenario
from .core import (ActionError, EnvCore, EnvOptions, action_values, check_actions, check_seed, closed_error,
                   is_integer, is_real, observe_batch)
from .parallel import observation_space

#: with information decay, one field per environment: at most this many (each field compiles its own kernels)
MAX_FIELDS = 16

#: what each environment of a batch adds (README deviation 89): a Simulation's Python objects and arrays,
#: PER_ENV_BYTES whatever the grid, PER_ENV_BYTES_PER_BOX_VOXEL per voxel of the grid's bounding box (its own
#: grid's arrays) and PER_ENV_BYTES_PER_DOMAIN_VOXEL per domain voxel (its slab of the field's payload). Fitted
#: to psutil's RSS after a reset and three steps of B = 10 and B = 90 environments (separate processes, Linux
#: x86-64, Taichi 1.7 CPU), per environment: demo 0.41 MiB, hemisphere-10 2.48 MiB, experiment 1.38 MiB, the
#: tests' small hemisphere 0.19 MiB (B = 90 and 300); the fit, 120 KiB + 8.2 B a box voxel + 2.8 B a domain
#: voxel, rounded up here (the estimate is 4-5 % above each measurement). At B = 512 a demo team takes more:
#: 0.662 MiB per team between B = 8 and B = 512 (``benchmarks/rl.py --memory 8,512``, issue 32; 0.405 MiB between
#: 8 and 64), so the fixed part is 400 KiB, not 120 KiB: the demo's estimate is then 0.70 MiB a team, 6 % above
PER_ENV_BYTES = 400 * 2 ** 10
PER_ENV_BYTES_PER_BOX_VOXEL = 8.5
PER_ENV_BYTES_PER_DOMAIN_VOXEL = 3.0


def estimate_batch_memory(base: Scenario, num_envs: int, shared: bool = True) -> tuple[float, float]:
    """(total, per environment): the estimated peak bytes of ``num_envs`` environments of ``base``, before
    anything is allocated. One run's estimate (:func:`taichi_cov.domain.estimate_memory`: the process, the kernels,
    one grid) and ``num_envs`` times an environment's share; with information decay (``shared`` False) each
    environment also has a field and a grid of its own, a run's grid part."""
    one = estimate_memory(base)
    per_env = (PER_ENV_BYTES + PER_ENV_BYTES_PER_BOX_VOXEL * one.voxels
               + PER_ENV_BYTES_PER_DOMAIN_VOXEL * one.domain_voxels)
    if not shared:
        per_env += one.bytes - BASE_BYTES - RUN_BYTES
    return one.bytes + num_envs * per_env, per_env


def check_batch_memory(base: Scenario, num_envs: int, max_memory: float | None, shared: bool = True) -> float:
    """Refuse (ValueError naming num_envs, the estimate and the limit) a batch whose estimate exceeds ``max_memory``
    or the available memory, before its field or any simulation exists (README deviation 89)."""
    total, per_env = estimate_batch_memory(base, num_envs, shared)
    avail = available_memory()
    limit = avail if max_memory is None else min(float(max_memory), avail)
    if not total <= limit:
        why = (f"the max_memory limit {format_bytes(limit)}" if max_memory is not None and limit < avail
               else f"the available memory {format_bytes(limit)}")
        raise ValueError(f"num_envs = {num_envs}: {num_envs} environments of {base.source} need an estimated "
                         f"~{format_bytes(total)} (~{format_bytes(per_env)} each), above {why}: lower num_envs")
    return total


def team_observation_space(core: EnvCore) -> spaces.Dict:
    """One environment's observation: every key of the agent's Dict with a leading agent axis (N, …)."""
    one = observation_space(core)
    return spaces.Dict({k: spaces.Box(np.repeat(b.low[None], core.n, 0), np.repeat(b.high[None], core.n, 0),
                                      dtype=np.float32) for k, b in one.spaces.items()})


class CoverageVectorEnv(VectorEnv):
    """``num_envs`` copies of a scenario; env i is seeded ``seed + i``; autoreset on the next step."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, scenario: "str | Path | Scenario", num_envs: int, seed: int | None = None,
                 max_fields: int = MAX_FIELDS, max_memory: float | None = None, **options) -> None:
        if not (is_integer(num_envs) and num_envs >= 1):
            raise ValueError(f"num_envs = {num_envs!r}: expected an integer >= 1")
        if not (is_integer(max_fields) and max_fields >= 1):
            raise ValueError(f"max_fields = {max_fields!r}: expected an integer >= 1")
        if max_memory is not None and not (is_real(max_memory) and 0 < max_memory < float("inf")):
            raise ValueError(f"max_memory = {max_memory!r}: expected a number of bytes > 0 (as run --max-memory)")
        check_seed(seed, "seed", offset=int(num_envs) - 1)
        opts = EnvOptions.of(options)
        self.num_envs = int(num_envs)
        #: set before anything can fail, so that a refused batch is closed without error (gymnasium's __del__)
        self.envs, self.slabs, self._started = [], None, False
        first = EnvCore(scenario, seed, opts)
        base = first.base
        seed0 = base.seed if seed is None else int(seed)
        #: the environments' slabs of one field (None: a field each, for a scenario with information decay)
        self.slabs = None
        shared = not (base.decay_rate or base.decay_map or base.domain.distance == "geodesic")
        if not shared and self.num_envs > max_fields:
            raise ValueError(f"num_envs = {num_envs} > max_fields = {max_fields}: a scenario with information "
                             "decay or a geodesic distance keeps one coverage field per environment; lower num_envs")
        check_batch_memory(base, self.num_envs, max_memory, shared)
        if shared:
            from ..step.teams import batch_field

            self.slabs = batch_field(base, self.num_envs)
        from ..protocol.state import BatchState

        #: every environment's agent state as rows of one (B, N, …) batch (deviation 134)
        self.batch = BatchState(self.num_envs, first.n)
        self.envs = [EnvCore(base, seed0 + i, opts, slab=None if self.slabs is None else self.slabs[i],
                             state=self.batch.row(i)) for i in range(self.num_envs)]
        self.n = first.n
        self.single_observation_space = team_observation_space(first)
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(self.n, 4), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._limits = np.stack([e.limits for e in self.envs])
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self.seed0 = seed0
        self.clipped_actions = np.zeros(self.num_envs, dtype=np.int64)  #: per env, since its last reset

    def reset(self, *, seed: "int | list[int] | None" = None, options: dict | None = None):
        """Every environment anew: env i with ``seed + i`` (a list: one seed each), else its next seed."""
        if self.closed:
            raise closed_error("reset")
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (list, tuple, np.ndarray)):
            seeds = [check_seed(s, f"seed[{i}]") for i, s in enumerate(seed)]
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: {len(seeds)} seeds for {self.num_envs} environments")
        else:
            seed = check_seed(seed, "seed", offset=self.num_envs - 1)
            seeds = [seed + i for i in range(self.num_envs)]
            self.action_space.seed(seed)
        for e, s in zip(self.envs, seeds):
            e.start(s)
        self._needs_reset[:] = False
        self._started = True
        self.clipped_actions[:] = 0
        return observe_batch(self.envs), self._infos(np.zeros(self.num_envs, dtype=np.int64))

    def step(self, actions):
        """(B, N, 4) actions in [−1, 1]: wrong shape or NaN raise (naming env and agent), out of range is
        clipped and counted (``infos["clipped_actions"]``, :attr:`clipped_actions`)."""
        if self.closed:
            raise closed_error("step")
        if not self._started:
            raise RuntimeError("step() before reset(): call reset() first")
        b, n = self.num_envs, self.n
        given = action_values(actions)
        if given.shape != (b, n, 4):
            raise ActionError(f"actions: shape {given.shape}, expected ({b}, {n}, 4)")
        nan = np.isnan(given).any(axis=2)
        if nan.any():
            i, j = (int(x) for x in np.argwhere(nan)[0])
            raise ActionError(f"actions: NaN in the action of agent {j} of environment {i}: {given[i, j].tolist()}")
        a, _ = check_actions(given.reshape(b * n, 4), b * n)
        a = a.reshape(b, n, 4)
        clipped = np.count_nonzero((a != given).any(axis=2), axis=1)
        rewards = np.zeros((b, n))
        term = np.zeros(b, dtype=bool)
        trunc = np.zeros(b, dtype=bool)
        for i in np.flatnonzero(self._needs_reset):  # NEXT_STEP autoreset: this step resets env i, its action is ignored
            self.envs[i].start()
            self.clipped_actions[i] = 0
            clipped[i] = 0
        stepping = [i for i in range(b) if not self._needs_reset[i]]
        envs = [self.envs[i] for i in stepping]
        E_before = [e.sim.E for e in envs]
        from ..step.teams import step_teams  # the one step path: fields of their own or slabs of one (deviation 120)

        step_teams([e.sim for e in envs], [e.commands(a[i]) for e, i in zip(envs, stepping)])
        if envs:  # for all stepped environments at once (their rows of the batch)
            rewards[stepping], term[stepping], trunc[stepping] = EnvCore.outcome_batch(envs, E_before)
        self.clipped_actions += clipped
        self._needs_reset = term | trunc
        return observe_batch(self.envs), rewards, term, trunc, self._infos(clipped)

    def _infos(self, clipped: np.ndarray) -> dict:
        acting = np.stack([e.sim.acting for e in self.envs])
        mode = np.stack([e.sim.state.mode for e in self.envs])
        return {"acting": acting, "mode": mode, "clipped_actions": np.asarray(clipped, dtype=np.int64)}

    def close_extras(self, **kwargs) -> None:
        for e in self.envs:
            e.close()
        if self.slabs is not None:
            from ..step.teams import release_batch

            release_batch(self.slabs)
            self.slabs = None
