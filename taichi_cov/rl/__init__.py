"""Learning environments on the simulation: PettingZoo, batched and single-agent Gymnasium APIs.

Needs the ``[rl]`` extra (gymnasium, pettingzoo); importing this package without them raises an
ImportError that says so. ``taichi_cov`` itself never imports it.

* :func:`parallel_env` — the team as a PettingZoo ``ParallelEnv`` (one agent per quadrotor).
* :func:`vector_env` — B environments stepped together, arrays with leading axes (B, N, …).
* :func:`team_env` — the whole team as one ``gymnasium.Env`` (centralised boxes).

May import every room of the core below it (the step, the scenario, the model); nothing imports it.
"""
from __future__ import annotations

try:
    import gymnasium  # noqa: F401
    import pettingzoo  # noqa: F401
except ImportError as exc:  # pragma: no cover - exercised where the extra is missing
    raise ImportError(f"taichi_cov.rl needs the [rl] extra: pip install -e '.[rl]' in the checkout (CPU-only: "
                      f"torch's CPU build first, docs/learned.md) ({exc})") from None

from .core import OWN, ActionError, EnvOptions  # noqa: E402
from .parallel import CoverageParallelEnv  # noqa: E402
from .team import TeamEnv  # noqa: E402
from .vector import CoverageVectorEnv  # noqa: E402

__all__ = ["OWN", "ActionError", "CoverageParallelEnv", "CoverageVectorEnv", "EnvOptions", "TeamEnv",
           "parallel_env", "team_env", "vector_env"]


def parallel_env(scenario, seed: int | None = None, **options) -> CoverageParallelEnv:
    """A PettingZoo ParallelEnv of ``scenario`` (a built-in name, a path or a Scenario).

    Agents ``agent_0`` … are the whole team for the whole episode (landing and recharging are not
    death); ``infos[agent]`` has ``acting`` and ``mode``. Options: :class:`EnvOptions`.
    """
    return CoverageParallelEnv(scenario, seed, **options)


def vector_env(scenario, num_envs: int, seed: int | None = None, **options) -> CoverageVectorEnv:
    """``num_envs`` environments of ``scenario`` stepped together; env i is seeded ``seed + i``."""
    return CoverageVectorEnv(scenario, num_envs, seed, **options)


def team_env(scenario, seed: int | None = None, **options) -> TeamEnv:
    """The team as one single-agent ``gymnasium.Env``: actions (N, 4), observations the (N, …) arrays."""
    return TeamEnv(scenario, seed, **options)
