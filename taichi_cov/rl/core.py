"""One learning environment as arrays: a :class:`~taichi_cov.step.simulation.Simulation` stepped with actions.

No Gymnasium or PettingZoo here (they wrap this in :mod:`.parallel`, :mod:`.vector`, :mod:`.team`): the
observation of the whole team is a dict of (N, …) arrays, the step takes (N, 4) actions. The hybrid
protocol stays on as a shield: the actions are the commands of the agents it puts in local coverage
(``Simulation.step(local_commands=…)``); every other mode flies the protocol's command, and the
saturation and the safety guard always apply.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..protocol.automaton import Mode
from ..model.kinematics import body_integrals, level_flight
from ..model.learned import N_FEATURES, integral_features
from ..scenario import MAX_MAGNITUDE, Scenario, load_scenario

#: the upper bound of the log features of the ``integrals`` observation (they are clipped to it)
LOG_FEATURE_MAX = 30.0
OWN = ("x", "y", "z", "yaw", "voltage", "time_to_cutoff") + tuple(f"mode_{m.name.lower()}" for m in Mode)


@dataclass(frozen=True)
class EnvOptions:
    """The options of every environment (``parallel_env(scenario, seed, **options)``), validated once."""

    crop: int = 7  #: K: the egocentric deficit crop has K voxels a side (odd)
    neighbours: int = 4  #: the K nearest other agents observed
    team_reward: bool = False  #: every agent gets the team's −ΔE instead of its own share
    reward_scale: float = 100.0  #: reward = scale · (−ΔE) / E(0): percentage points of error reduction
    t_final: float | None = None  #: episode length [s] (default: the scenario's t_final)
    max_cycles: int | None = None  #: truncate after this many steps as well (PettingZoo's convention)

    def __post_init__(self) -> None:
        def bad(name: str, allowed: str) -> ValueError:
            return ValueError(f"option {name} = {getattr(self, name)!r}: expected {allowed}")

        # a bool is no integer or number here (README deviation 90): crop=True is refused, not K = 1
        if not (is_integer(self.crop) and 1 <= self.crop <= 31 and self.crop % 2 == 1):
            raise bad("crop", "an odd integer in [1, 31]")
        if not (is_integer(self.neighbours) and 0 <= self.neighbours <= 64):
            raise bad("neighbours", "an integer in [0, 64]")
        if not isinstance(self.team_reward, (bool, np.bool_)):
            raise bad("team_reward", "true or false")
        if not (is_real(self.reward_scale) and math.isfinite(self.reward_scale) and self.reward_scale > 0):
            raise bad("reward_scale", "a finite number > 0")
        if self.t_final is not None and not (is_real(self.t_final) and 0 < self.t_final < math.inf):
            raise bad("t_final", "a finite number > 0 (seconds)")
        if self.max_cycles is not None and not (is_integer(self.max_cycles) and self.max_cycles >= 1):
            raise bad("max_cycles", "an integer >= 1")
        for name, kind in (("crop", int), ("neighbours", int), ("team_reward", bool), ("reward_scale", float),
                           ("t_final", float), ("max_cycles", int)):  # NumPy scalars as Python's
            if getattr(self, name) is not None:
                object.__setattr__(self, name, kind(getattr(self, name)))

    @classmethod
    def of(cls, options: dict[str, Any]) -> "EnvOptions":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown option(s) {', '.join(unknown)} (allowed: {', '.join(sorted(known))})")
        return cls(**options)


def resolve_scenario(scenario: "str | Path | Scenario") -> Scenario:
    """A Scenario from a built-in name, a path or a Scenario; snapshots off (an environment keeps none)."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    return sc.with_overrides(snapshot_every=0.0)


def is_integer(x) -> bool:
    """An int or NumPy integer, not a bool (README deviation 90)."""
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def is_real(x) -> bool:
    """An int or float (Python's or NumPy's), not a bool nor a complex (README deviation 90)."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def check_seed(seed, what: str = "seed", offset: int = 0) -> int | None:
    """``seed`` as an int (None stays None): an integer from 0 to the scenario's bound, ``seed + offset`` too (a
    vector env seeds env i with ``seed + i``); a bool, a float such as 1.5, a string such as "7" or a negative
    seed is refused naming ``what``, before anything is built (README deviation 90)."""
    if seed is None:
        return None
    if not (is_integer(seed) and 0 <= seed and seed + offset <= MAX_MAGNITUDE):
        top = f"{MAX_MAGNITUDE:.0e}" + (f" - {offset}" if offset else "")
        raise ValueError(f"{what} = {seed!r}: expected an integer from 0 to {top}")
    return int(seed)


class ActionError(ValueError):
    """Actions that are no real numbers, of the wrong shape, or NaN (naming the agent)."""


def action_values(actions, what: str = "actions") -> np.ndarray:
    """``actions`` as a float64 array, refused (ActionError naming ``what``) unless it holds real numbers: None,
    strings (even "0.5"), bools, complex numbers and ragged or mixed lists are no actions (README deviation 90)."""
    if actions is None or isinstance(actions, (str, bytes)):
        raise ActionError(f"{what}: {actions!r}, expected real numbers in [-1, 1] (u, v, w, s per agent)")
    try:
        a = np.asarray(actions)
    except (TypeError, ValueError) as exc:  # ragged nesting
        raise ActionError(f"{what}: not an array of numbers ({exc})") from None
    if a.dtype.kind not in "fiu":
        kind = {"b": "bools", "c": "complex numbers", "U": "strings", "S": "bytes", "O": "Python objects"}.get(
            a.dtype.kind, f"{a.dtype} values")
        raise ActionError(f"{what}: {kind}, expected real numbers in [-1, 1] (u, v, w, s per agent)")
    return a.astype(np.float64, copy=False)


def check_actions(actions, n: int, names=None) -> tuple[np.ndarray, int]:
    """(N, 4) actions as float64, clipped to [−1, 1], and how many agents' actions were clipped.

    No real numbers (:func:`action_values`) or a wrong shape: ActionError with the shape; NaN: ActionError naming
    the first agent with one.
    """
    a = action_values(actions)
    if a.shape != (n, 4):
        raise ActionError(f"actions: shape {a.shape}, expected ({n}, 4) (u, v, w, s in [-1, 1] per agent)")
    nan = np.isnan(a).any(axis=1)
    if nan.any():
        i = int(np.flatnonzero(nan)[0])
        who = names[i] if names is not None else f"agent {i}"
        raise ActionError(f"actions: NaN in the action of {who}: {a[i].tolist()}")
    out = np.clip(a, -1.0, 1.0)
    clipped = int(np.count_nonzero((out != a).any(axis=1)))
    return out, clipped


class EnvCore:
    """A Simulation, its observation arrays and its reward: what every environment API wraps."""

    def __init__(self, scenario: "str | Path | Scenario", seed: int | None = None, options: EnvOptions | None = None,
                 slab=None, state=None):
        self.base = resolve_scenario(scenario)
        self.options = options or EnvOptions()
        self.n = self.base.n_agents
        seed = check_seed(seed)
        self.seed = self.base.seed if seed is None else seed
        self._seeder = np.random.default_rng(self.seed)
        self.slab = slab  # this environment's slab of a vector env's field (kernels.env_slabs), or None: a field of its own
        #: this environment's row of its vector env's BatchState (every episode's Simulation holds it), or None
        self.row = state
        self.sim = None
        self.closed = False  #: after close(): reset and step refuse (README deviation 89)
        self.clipped_actions = 0  #: agents' actions clipped to [-1, 1] since the last reset
        self.cycles = 0
        sc = self.base
        self.limits = np.array([[a.u_max, a.u_max, a.u_max, a.yaw_rate_max] for a in sc.agents])
        self.sensor = tuple(np.array([getattr(a, k) for a in sc.agents]) for k in ("sensing_range", "half_angle", "mu"))

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """A fresh episode: the scenario with seed ``seed`` (default: the next seed of this environment's
        sequence, the constructor's on the first reset), and its first observation. Exactly reproducible given
        the seed."""
        self.start(seed)
        return self.observe()

    def start(self, seed: int | None = None) -> None:
        """:meth:`reset` without the observation (a vector env observes all its environments at once)."""
        if self.closed:
            raise closed_error("reset")
        seed = check_seed(seed)
        if seed is not None:
            self.seed = seed
            self._seeder = np.random.default_rng(self.seed)
        elif self.sim is not None:
            self.seed = int(self._seeder.integers(0, 2 ** 31 - 1))
        self._end_episode()
        from ..step.simulation import Simulation  # Taichi starts here, not at import

        over = {"seed": self.seed}
        if self.options.t_final is not None:
            over["t_final"] = float(self.options.t_final)
        sc = self.base.with_overrides(**over)
        self.sim = sim = Simulation(sc, field=self.slab, state=self.row)
        self.t_final = sc.t_final
        grid = sim.grid
        self._lo = grid.origin
        self._centre = grid.origin + 0.5 * (grid.upper - grid.origin)
        self._half = 0.5 * (grid.upper - grid.origin)
        self.clipped_actions = 0
        self.cycles = 0

    def _end_episode(self) -> None:
        if self.sim is not None:
            self.sim.close()
            self.sim = None

    def close(self) -> None:
        """The simulation's resources back (its field to the pool); later resets and steps refuse (deviation 89).
        Closing twice is allowed (Gymnasium's checker asks for it)."""
        self._end_episode()
        self.closed = True

    def require_episode(self, what: str = "step") -> None:
        """RuntimeError unless an episode runs: ``what``() after close() or before the first reset()."""
        if self.closed:
            raise closed_error(what)
        if self.sim is None:
            raise RuntimeError(f"{what}() before reset(): call reset() first")

    def step(self, actions: np.ndarray) -> tuple[dict, np.ndarray, bool, bool]:
        """Apply (N, 4) actions already checked by :func:`check_actions`: (obs, rewards, terminated, truncated)."""
        self.require_episode()
        E_before = self.sim.E
        self.sim.step(1, local_commands=self.commands(actions))
        return self.finish_step(E_before)

    def commands(self, actions: np.ndarray) -> np.ndarray:
        """The body-frame commands of (N, 4) checked actions in [−1, 1]."""
        return actions * self.limits

    def finish_step(self, E_before: float) -> tuple[dict, np.ndarray, bool, bool]:
        """After the simulation's step: (obs, rewards, terminated, truncated)."""
        return (self.observe(), *self.outcome(E_before))

    def outcome(self, E_before: float) -> tuple[np.ndarray, bool, bool]:
        """After the simulation's step (alone or with its batch): (rewards, terminated, truncated)."""
        sim = self.sim
        self.cycles += 1
        dE = sim.integrals["delta_E"] * sim.vol  # per agent; Σ = E(t+dt) − E(t) without decay
        opt = self.options
        if opt.team_reward:
            dE = np.full(self.n, sim.E - E_before if not sim.decay else float(dE.sum()))
        rewards = -dE / sim.E0 * opt.reward_scale
        terminated = sim.covered >= sim.n_domain
        truncated = (sim.time + 1e-9 >= self.t_final
                     or (opt.max_cycles is not None and self.cycles >= opt.max_cycles)) and not terminated
        return rewards, bool(terminated), bool(truncated)

    @staticmethod
    def outcome_batch(envs: "list[EnvCore]", E_before: "list[float]") -> "tuple[np.ndarray, np.ndarray, np.ndarray]":
        """:meth:`outcome` of B environments of one scenario and options at once: (B, N) rewards, (B,) terminated
        and truncated flags, each row bitwise its environment's :meth:`outcome` (the same element-wise operations
        on the stacked (B, N) arrays)."""
        sims = [e.sim for e in envs]
        b = len(sims)
        for e in envs:
            e.cycles += 1
        opt = envs[0].options
        vol = np.fromiter((s.vol for s in sims), dtype=np.float64, count=b)[:, None]
        E0 = np.fromiter((s.E0 for s in sims), dtype=np.float64, count=b)[:, None]
        dE = np.stack([s.integrals["delta_E"] for s in sims]) * vol  # per agent; Σ = E(t+dt) − E(t) without decay
        if opt.team_reward:
            team = [float(dE[k].sum()) if s.decay else s.E - E_before[k] for k, s in enumerate(sims)]
            dE = np.repeat(np.asarray(team, dtype=np.float64)[:, None], dE.shape[1], axis=1)
        rewards = -dE / E0 * opt.reward_scale
        terminated = np.fromiter((s.covered >= s.n_domain for s in sims), dtype=bool, count=b)
        t_end = np.fromiter((s.time + 1e-9 >= e.t_final for s, e in zip(sims, envs)), dtype=bool, count=b)
        if opt.max_cycles is not None:
            t_end |= np.fromiter((e.cycles >= opt.max_cycles for e in envs), dtype=bool, count=b)
        return rewards, terminated, t_end & ~terminated

    # ------------------------------------------------------------------ observation
    def observe(self) -> dict[str, np.ndarray]:
        """The team's observation: own (N, 12), deficit (N, K, K, K), neighbours (N, Kn, 3),
        neighbour_mask (N, Kn), integrals (N, 8); float32."""
        self.require_episode("observe")
        return {k: v[0] for k, v in observe_batch([self]).items()}

    def spaces_shapes(self) -> dict[str, tuple]:
        k, kn = self.options.crop, self.options.neighbours
        return {"own": (len(OWN),), "deficit": (k, k, k), "neighbours": (kn, 3), "neighbour_mask": (kn,),
                "integrals": (N_FEATURES,)}

    def infos(self) -> tuple[np.ndarray, np.ndarray]:
        """Per agent: acting (its action was used on the last step) and the mode (a Mode)."""
        return self.sim.acting.copy(), self.sim.state.mode.copy()


def closed_error(what: str) -> RuntimeError:
    """What reset/step/observe of a closed environment raise (README deviation 89)."""
    return RuntimeError(f"{what}() after close(): a closed environment has given its coverage field back (the next "
                        "environment may sense on it); make a new environment")


def observe_batch(envs: "list[EnvCore]") -> dict[str, np.ndarray]:
    """The observations of B environments of one scenario (and options) at once: each key (B, N, …), float32.

    Every operation is per agent (elementwise, or along one agent's own row), so env i's entries are
    bitwise what it observes alone; the crops of environments on slabs of one field are read in one launch."""
    e0 = envs[0]
    b, n = len(envs), e0.n
    sims = [e.sim for e in envs]
    st = _Stacked([s.state for s in sims])
    sc = sims[0].scenario
    own = np.zeros((b, n, len(OWN)))
    own[..., 0:3] = np.clip((st.position - e0._centre) / e0._half, -1.5, 1.5)
    own[..., 3] = st.yaw / math.pi
    bat = sc.battery
    if sc.protocol == "hybrid":
        now = np.array([s.time for s in sims])[:, None]
        own[..., 4] = np.clip((st.voltage - bat.v_cutoff) / (bat.v0 - bat.v_cutoff), 0.0, 1.0)
        ttc = np.where(np.isfinite(st.t_deploy), st.t_deploy + st.lifespan - now, 0.0)
        own[..., 5] = np.clip(ttc / bat.t_star, 0.0, 1.0)
    else:  # no batteries: always full
        own[..., 4:6] = 1.0
    own.reshape(b * n, -1)[np.arange(b * n), 6 + st.mode.ravel()] = 1.0
    return {"own": own.astype(np.float32), "deficit": _deficit(envs, st), **_neighbours(e0, st),
            "integrals": _integrals(envs, st)}


class _Stacked:
    """The agents' state arrays of B environments: (B, N, …) each. Where the states are the rows of one
    :class:`~taichi_cov.protocol.state.BatchState` in order (a vector env's), its arrays themselves (read-only
    here, no copy: deviation 134); else stacked."""

    NAMES = ("position", "yaw", "voltage", "t_deploy", "lifespan", "mode", "airborne", "roll", "pitch")

    def __init__(self, states) -> None:
        batch = getattr(states[0], "batch", None)
        whole = (batch is not None and batch.n_teams == len(states)
                 and all(getattr(s, "batch", None) is batch and s.batch_row == b for b, s in enumerate(states)))
        for name in self.NAMES:
            setattr(self, name, batch.arrays[name] if whole else np.stack([getattr(s, name) for s in states]))


def _deficit(envs: "list[EnvCore]", st: _Stacked) -> np.ndarray:
    """clip((C* − Q)/C*, 0, 1) on a K³ crop around each agent, axes along its body x, y, z (rotated with
    its yaw), at the grid's spacing; nearest voxel centre; 0 outside the domain. (B, N, K, K, K)."""
    e0 = envs[0]
    grid, k = e0.sim.grid, e0.options.crop
    b, n = st.yaw.shape
    cy, sy = np.cos(st.yaw)[..., None, None], np.sin(st.yaw)[..., None, None]
    c = np.arange(k) - (k - 1) / 2.0  # the crop's offsets along each body axis, in voxels
    ox, oy, oz = c[:, None] * grid.spacing[0], c[None, :] * grid.spacing[1], c * grid.spacing[2]
    # R_z(Ψ) of the body-frame offset (ox_a, oy_b, oz_c): x and y depend on (a, b), z on c only
    world = (cy * ox - sy * oy, sy * ox + cy * oy, oz)
    pts = np.empty((b, n, k, k, k, 4), dtype=np.int32)  # (i, j, k, env) of each crop voxel
    for d in range(3):  # the nearest voxel centre, clipped to one voxel past the box (the gather says "outside")
        p = st.position[:, :, d, None, None] if d < 2 else st.position[:, :, d, None]
        f = np.clip(np.floor((p + world[d] - grid.origin[d]) / grid.spacing[d]), -1, grid.shape[d])
        pts[..., d] = f[..., None] if d < 2 else f[:, :, None, None, :]
    slabs = [getattr(e.sim.field, "env", None) for e in envs]
    if None not in slabs and len({id(e.sim.field.field) for e in envs}) == 1:  # one field: one launch
        pts[..., 3] = np.asarray(slabs, dtype=np.int32).reshape(b, 1, 1, 1, 1)
        q = envs[0].sim.field.field.values_at_points(pts.reshape(-1, 4), outside=-1.0).reshape(b, -1)
    else:
        ijk = pts[..., :3].reshape(b, -1, 3)
        inside = np.all((ijk >= 0) & (ijk < np.asarray(grid.shape)), axis=2)
        inside[inside] = grid.mask[tuple(ijk[inside].T)]
        q = np.full(inside.shape, -1.0)
        for i, e in enumerate(envs):
            if inside[i].any():
                q[i, inside[i]] = e.sim.field.values_at(ijk[i, inside[i]])
    cs = e0.sim.scenario.c_star
    d = np.where(q >= 0, np.clip((cs - q) / cs, 0.0, 1.0), 0.0)  # Q ≥ 0 in the domain; −1 outside it
    return d.reshape(b, n, k, k, k).astype(np.float32)


def _neighbours(e0: EnvCore, st: _Stacked) -> dict[str, np.ndarray]:
    """The K nearest other airborne agents: positions relative to the agent in its yaw frame, in units of
    2 R_i (clipped to ±5), nearest first, and a mask (1: a neighbour, 0: padding). (B, N, Kn, 3), (B, N, Kn)."""
    kn = e0.options.neighbours
    b, n = st.yaw.shape
    rel = np.zeros((b, n, kn, 3))
    mask = np.zeros((b, n, kn))
    if kn and n > 1:
        from ..step.act_step import pair_distances

        p = st.position
        d = pair_distances(p)  # per environment
        d[~np.broadcast_to(st.airborne[:, None, :], d.shape)] = np.inf
        d[:, np.arange(n), np.arange(n)] = np.inf
        order = np.argsort(d, axis=2, kind="stable")[..., :kn]
        m = min(kn, n - 1)
        cy, sy = np.cos(st.yaw), np.sin(st.yaw)
        R2 = 2 * e0.sensor[0]
        for slot in range(m):
            j = order[..., slot]
            ok = np.isfinite(np.take_along_axis(d, j[..., None], axis=2)[..., 0])
            delta = np.take_along_axis(p, j[..., None], axis=1) - p
            body = np.stack([cy * delta[..., 0] + sy * delta[..., 1], -sy * delta[..., 0] + cy * delta[..., 1],
                             delta[..., 2]], axis=-1)
            rel[:, :, slot] = np.where(ok[..., None], np.clip(body / R2[:, None], -5, 5), 0.0)
            mask[:, :, slot] = ok
    return {"neighbours": rel.astype(np.float32), "neighbour_mask": mask.astype(np.float32)}


def _integrals(envs: "list[EnvCore]", st: _Stacked) -> np.ndarray:
    """:func:`taichi_cov.model.learned.integral_features` of the last kernel pass (zeros before the first step)."""
    b, n = len(envs), envs[0].n
    out = np.concatenate([e.sim.integrals for e in envs])
    if level_flight(st.roll, st.pitch):  # every team level: Simulation.local_integrals of each, at once (per agent)
        a = body_integrals(out, *(getattr(st, k).reshape(b * n) for k in ("roll", "pitch", "yaw")), envs[0].sim.vol)
    else:  # a team's frame: per environment
        a = np.concatenate([e.sim.local_integrals(e.sim.integrals) for e in envs])
    vol = envs[0].sim.vol
    e_hat = out["e_hat"] * vol
    e_aug = out["e_hat_aug"] * vol
    f = integral_features(a, e_hat, e_aug, *(np.tile(x, b) for x in envs[0].sensor))
    f[:, :3] = np.minimum(f[:, :3], LOG_FEATURE_MAX)
    return f.astype(np.float32).reshape(b, n, -1)


#: the bounds of each observation key (low, high)
BOUNDS = {"own": (-1.5, 1.5), "deficit": (0.0, 1.0), "neighbours": (-5.0, 5.0), "neighbour_mask": (0.0, 1.0),
          "integrals": None}


def integral_bounds() -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([0, 0, 0, -10, -10, -10, -10, -10], dtype=np.float32)
    hi = np.array([LOG_FEATURE_MAX] * 3 + [10] * 5, dtype=np.float32)
    return lo, hi

