"""The whole team as one single-agent ``gymnasium.Env`` (centralised boxes), for single-agent libraries."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import gymnasium as gym
from gymnasium import spaces

from ..protocol.automaton import Mode
from ..scenario import Scenario
from .core import EnvCore, EnvOptions, check_actions, check_seed
from .vector import team_observation_space


class TeamEnv(gym.Env):
    """Action Box(−1, 1, (N, 4)); observation the Dict of (N, …) arrays; reward the team's −ΔE (scaled)."""

    metadata = {"render_modes": []}

    def __init__(self, scenario: "str | Path | Scenario", seed: int | None = None, **options) -> None:
        options.setdefault("team_reward", True)
        self.core = EnvCore(scenario, seed, EnvOptions.of(options))
        self.observation_space = team_observation_space(self.core)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.core.n, 4), dtype=np.float32)
        self.render_mode = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = check_seed(seed)  # ours, before Gymnasium's seeding (README deviation 90)
        if self.core.closed:
            self.core.require_episode("reset")
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(int(seed))
        obs = self.core.reset(seed)
        return obs, self._info(0)

    def step(self, action):
        self.core.require_episode()  # after close() or before reset() (README deviation 89)
        a, clipped = check_actions(action, self.core.n)
        self.core.clipped_actions += clipped
        obs, rew, term, trunc = self.core.step(a)
        reward = float(rew[0]) if self.core.options.team_reward else float(rew.sum())
        return obs, reward, term, trunc, self._info(clipped)

    def _info(self, clipped: int) -> dict:
        acting, mode = self.core.infos()
        return {"acting": acting, "mode": [Mode(int(m)).name for m in mode], "clipped_actions": clipped}

    def close(self) -> None:
        self.core.close()
