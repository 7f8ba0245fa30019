"""The team as a PettingZoo ``ParallelEnv``: every agent for the whole episode, the protocol as a shield."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..protocol.automaton import Mode
from ..scenario import Scenario
from collections.abc import Mapping

from .core import BOUNDS, ActionError, EnvCore, EnvOptions, action_values, check_actions, check_seed, integral_bounds


def observation_space(core: EnvCore) -> spaces.Dict:
    """The Dict space of one agent's observation (float32 boxes)."""
    out = {}
    for key, shape in core.spaces_shapes().items():
        if key == "integrals":
            lo, hi = integral_bounds()
            out[key] = spaces.Box(lo, hi, dtype=np.float32)
        else:
            lo, hi = BOUNDS[key]
            out[key] = spaces.Box(lo, hi, shape=shape, dtype=np.float32)
    return spaces.Dict(out)


ACTION_SPACE = dict(low=-1.0, high=1.0, shape=(4,), dtype=np.float32)


class CoverageParallelEnv(ParallelEnv):
    """N quadrotors covering the scenario's domain (see :func:`taichi_cov.rl.parallel_env`)."""

    metadata = {"name": "taichi_cov_coverage_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, scenario: "str | Path | Scenario", seed: int | None = None, **options) -> None:
        self.core = EnvCore(scenario, seed, EnvOptions.of(options))
        self.possible_agents = [f"agent_{i}" for i in range(self.core.n)]
        self.agents: list[str] = []
        self.render_mode = None
        self._obs_space = observation_space(self.core)
        self._act_spaces = {a: spaces.Box(**ACTION_SPACE) for a in self.possible_agents}
        self.max_cycles = self.core.options.max_cycles

    def observation_space(self, agent: str) -> spaces.Dict:
        return self._obs_space  # one object for every agent and call, as PettingZoo requires

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_spaces[agent]

    @property
    def clipped_actions(self) -> int:
        """Agents' actions clipped to [−1, 1] since the last reset."""
        return self.core.clipped_actions

    @property
    def simulation(self):
        """The running :class:`~taichi_cov.step.simulation.Simulation` (read it, do not step it)."""
        return self.core.sim

    def reset(self, seed: int | None = None, options: dict | None = None):
        seed = check_seed(seed)  # before anything changes (README deviation 90)
        if self.core.closed:
            self.core.require_episode("reset")
        if self.max_cycles != self.core.options.max_cycles:  # set as an attribute (PettingZoo's API test does)
            from dataclasses import replace

            self.core.options = replace(self.core.options, max_cycles=self.max_cycles)
        if seed is not None:
            for i, a in enumerate(self.possible_agents):
                self._act_spaces[a].seed(int(seed) + i)
        obs = self.core.reset(seed)
        self.agents = list(self.possible_agents)
        return self._per_agent(obs), self._infos(0)

    def step(self, actions: dict):
        self.core.require_episode()  # after close() or before reset() (README deviation 89)
        if not self.agents:
            raise RuntimeError("step() after the episode ended: call reset()")
        if not isinstance(actions, Mapping):
            raise ActionError(f"actions: a {type(actions).__name__}, expected a dict {{agent: action}} "
                              f"(agents: {', '.join(self.possible_agents)})")
        unknown = sorted(set(actions) - set(self.possible_agents), key=repr)
        if unknown:
            raise ActionError(f"actions for unknown agent(s) {', '.join(map(repr, unknown))} "
                              f"(agents: {', '.join(self.possible_agents)})")
        arr = np.zeros((self.core.n, 4))
        for i, a in enumerate(self.possible_agents):
            if a in actions:
                v = action_values(actions[a], f"action of {a}")
                if v.shape != (4,):
                    raise ActionError(f"action of {a}: shape {v.shape}, expected (4,) (u, v, w, s in [-1, 1])")
                arr[i] = v
        arr, clipped = check_actions(arr, self.core.n, self.possible_agents)
        self.core.clipped_actions += clipped
        obs, rew, term, trunc = self.core.step(arr)
        agents = self.agents
        rewards = {a: float(rew[i]) for i, a in enumerate(self.possible_agents)}
        terminations = {a: term for a in agents}
        truncations = {a: trunc for a in agents}
        out = self._per_agent(obs), rewards, terminations, truncations, self._infos(clipped)
        if term or trunc:
            self.agents = []
        return out

    def _per_agent(self, obs: dict) -> dict:
        return {a: {k: v[i] for k, v in obs.items()} for i, a in enumerate(self.possible_agents)}

    def _infos(self, clipped: int) -> dict:
        acting, mode = self.core.infos()
        return {a: {"acting": bool(acting[i]), "mode": Mode(int(mode[i])).name, "clipped_actions": clipped}
                for i, a in enumerate(self.possible_agents)}

    def state(self) -> np.ndarray:
        """The team's observations concatenated (a centralised critic's input)."""
        self.core.require_episode("state")
        obs = self.core.observe()
        return np.concatenate([v.reshape(self.core.n, -1) for v in obs.values()], axis=1).ravel()

    def render(self) -> None:
        return None

    def close(self) -> None:
        self.core.close()
