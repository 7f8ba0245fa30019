"""Seeded disturbances beyond the paper (issue 17): battery spread, gusts, actuation noise, sensor
dropouts and agent loss, as frozen specs and pure functions of (state, generator).

Every source draws from its own generator, derived from the scenario's ``seed`` by a keyed
:class:`numpy.random.SeedSequence` (``spawn_key = (SOURCE_KEY[source], ...)``), so switching one
source on or off never changes another's draws. Per-step sources (gust, noise, dropout, random
loss) draw a fixed-shape block for the whole team every step, whoever is airborne, so the draws of
one agent do not depend on the others' modes. Battery lifespans are keyed by (agent, sortie) and
need no generator state at all.

Bounds (README "Deviations and choices", items 46–47): ``|gust_i| <= gust.cap * U_max_i`` (the OU state
is projected onto that ball) and ``|noise_ik| <= noise.cap * limit_k`` per channel; the loader
requires ``gust.cap + sqrt(3) * noise.cap < 1`` so a disturbed agent keeps a positive speed
``U_eff = (1 - gust.cap - sqrt(3) * noise.cap) * U_max`` toward any target. The discrete safety
guard (``Simulation._safe_positions``) works on the disturbed displacement, so it keeps pairs apart
for any finite step; the bound is what keeps the energy argument (Theorem 2 with U_eff) meaningful.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from geometry import portable as pm

#: keys of the sources' seed sequences (never reuse or renumber: it would change every draw)
SOURCE_KEY = {"battery": 1, "gust": 2, "noise": 3, "dropout": 4, "loss": 5}
STEP_SOURCES = ("gust", "noise", "dropout", "loss")  #: sources with a per-step generator (checkpointed)


@dataclass(frozen=True)
class BatteryDisturbance:
    """Per-sortie lifespans: a normal around the schedule's T_i truncated to [T_i − width, min(T*, T_i + width)],
    or, with ``samples``, drawn uniformly from measured lifespans."""

    spread: float = 0.0  #: standard deviation of the lifespan [s] (0: off unless ``samples``)
    width: float = 0.0  #: half-width of the truncation [s]; 0: 2 · spread
    samples: tuple[float, ...] = ()  #: measured lifespans to resample from [s] (each <= T*)

    @property
    def on(self) -> bool:
        return self.spread > 0 or bool(self.samples)


@dataclass(frozen=True)
class GustDisturbance:
    """Wind: an Ornstein–Uhlenbeck velocity per agent (world frame), projected onto |g| <= cap · U_max."""

    sigma: float = 0.0  #: stationary standard deviation per axis, as a fraction of U_max (0: off)
    tau: float = 10.0  #: correlation time [s]
    cap: float = 0.3  #: largest |g| as a fraction of U_max
    vertical: float = 1.0  #: scale of the vertical component (0: horizontal wind only)

    @property
    def on(self) -> bool:
        return self.sigma > 0


@dataclass(frozen=True)
class NoiseDisturbance:
    """White actuation noise on (u, v, w, s), per channel a fraction of its limit (U_max, yaw_rate_max)."""

    sigma: float = 0.0  #: standard deviation as a fraction of the channel's limit (0: off)
    cap: float = 0.1  #: largest |noise| per channel as a fraction of its limit

    @property
    def on(self) -> bool:
        return self.sigma > 0


@dataclass(frozen=True)
class DropoutDisturbance:
    """Sensor dropouts: while airborne, S_i turns off at rate ``rate`` for exponential intervals."""

    rate: float = 0.0  #: onsets per airborne second with the sensor on [1/s] (0: off)
    mean_duration: float = 10.0  #: mean interval [s]
    max_duration: float = 60.0  #: intervals are cut at this length [s]

    @property
    def on(self) -> bool:
        return self.rate > 0


@dataclass(frozen=True)
class LossDisturbance:
    """Agent loss (radio loss): at given times and/or at a random rate while airborne; out for good."""

    agents: tuple[float, ...] = ()  #: agents lost at ``times`` (0-based ids)
    times: tuple[float, ...] = ()  #: their loss times [s]
    rate: float = 0.0  #: random losses per airborne second [1/s]
    max_losses: int = -1  #: at most this many losses in all; −1: N − 1 (someone is always left)

    @property
    def on(self) -> bool:
        return self.rate > 0 or bool(self.times)


@dataclass(frozen=True)
class DisturbanceSpec:
    """The ``[disturbances]`` section: every source off by default."""

    battery: BatteryDisturbance = field(default_factory=BatteryDisturbance)
    gust: GustDisturbance = field(default_factory=GustDisturbance)
    noise: NoiseDisturbance = field(default_factory=NoiseDisturbance)
    dropout: DropoutDisturbance = field(default_factory=DropoutDisturbance)
    loss: LossDisturbance = field(default_factory=LossDisturbance)

    @property
    def on(self) -> bool:
        """True when any source is on."""
        return any(getattr(self, f.name).on for f in fields(self))

    def loss_limit(self, n_agents: int) -> int:
        """The most agents that may be lost in a run."""
        return n_agents - 1 if self.loss.max_losses < 0 else min(self.loss.max_losses, n_agents)


SUBSECTIONS = {"battery": BatteryDisturbance, "gust": GustDisturbance, "noise": NoiseDisturbance,
               "dropout": DropoutDisturbance, "loss": LossDisturbance}


# ----------------------------------------------------------------------------- generators

def source_rng(seed: int, source: str, *key: int) -> np.random.Generator:
    """The generator of ``source`` (optionally keyed further, e.g. by agent and sortie) for ``seed``."""
    ss = np.random.SeedSequence(seed, spawn_key=(SOURCE_KEY[source], *key))
    return np.random.Generator(np.random.PCG64(ss))


def step_generators(seed: int) -> dict[str, np.random.Generator]:
    """One generator per per-step source (their states go into checkpoints)."""
    return {name: source_rng(seed, name) for name in STEP_SOURCES}


# ----------------------------------------------------------------------------- draws (pure)

def sortie_lifespan(spec: BatteryDisturbance, seed: int, agent: int, sortie: int, nominal: float,
                    t_star: float) -> float:
    """The lifespan agent ``agent`` gets on its ``sortie``-th flight (keyed draw; ``nominal`` without spread).

    Truncated normal by rejection (at most 1000 tries, then the nominal); always in (0, T*].
    """
    if not spec.on:
        return nominal
    rng = source_rng(seed, "battery", agent, sortie)
    if spec.samples:
        return float(spec.samples[int(rng.integers(len(spec.samples)))])
    width = spec.width or 2.0 * spec.spread
    lo, hi = max(nominal - width, 1e-6), min(t_star, nominal + width)
    for _ in range(1000):
        x = float(rng.normal(nominal, spec.spread))
        if lo <= x <= hi:
            return x
    return nominal


def gust_step(spec: GustDisturbance, g: np.ndarray, u_max: np.ndarray, dt: float,
              rng: np.random.Generator) -> np.ndarray:
    """The next OU gust velocity (N, 3) [m/s] from ``g``: exact discretisation, then the cap."""
    n = len(g)
    xi = rng.standard_normal((n, 3))
    if not spec.on:
        return g
    a = float(pm.exp(-dt / spec.tau))
    sig = spec.sigma * u_max[:, None] * np.array([1.0, 1.0, spec.vertical])
    new = a * g + sig * math.sqrt(1.0 - a * a) * xi
    return cap_norm(new, spec.cap * u_max)


def cap_norm(v: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Rows of ``v`` projected onto the balls |v_i| <= limit_i."""
    norm = np.linalg.norm(v, axis=1)
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-300), 1.0)
    return v * scale[:, None]


def actuation_noise(spec: NoiseDisturbance, limits: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N, 4) noise on (u, v, w, s): normal with σ = sigma · limit, clipped to ± cap · limit; ``limits`` (N, 4)."""
    xi = rng.standard_normal(limits.shape)
    if not spec.on:
        return np.zeros_like(limits)
    bound = spec.cap * limits
    return np.clip(spec.sigma * limits * xi, -bound, bound)


def dropout_step(spec: DropoutDisturbance, off_until: np.ndarray, airborne: np.ndarray, t: float, dt: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """New ``off_until`` (N,) and the agents whose dropout starts now; an agent is off while t < off_until."""
    n = len(off_until)
    u = rng.random(n)
    dur = rng.exponential(spec.mean_duration, n) if spec.on else np.zeros(n)
    if not spec.on:
        return off_until, np.zeros(n, dtype=bool)
    start = airborne & (t >= off_until) & (u < -float(pm.expm1(-spec.rate * dt)))
    new = np.where(start, t + np.minimum(dur, spec.max_duration), off_until)
    return new, start


def scheduled_losses(spec: LossDisturbance, t: float, dt: float) -> list[int]:
    """Agents whose given loss time falls in [t, t + dt)."""
    return [int(a) for a, when in zip(spec.agents, spec.times) if t - 1e-9 <= when < t + dt - 1e-9]


def random_losses(spec: LossDisturbance, airborne: np.ndarray, dt: float, rng: np.random.Generator) -> np.ndarray:
    """Airborne agents lost in this step at the random rate (a Bernoulli draw per agent, every step)."""
    u = rng.random(len(airborne))
    if spec.rate <= 0:
        return np.zeros(len(airborne), dtype=bool)
    return airborne & (u < -float(pm.expm1(-spec.rate * dt)))


def validate_disturbances(d: DisturbanceSpec, n_agents: int, t_star: float, check) -> None:
    """Range checks; ``check(ok, field, value, allowed)`` raises the scenario's error."""
    b = d.battery
    check(b.spread >= 0, "disturbances.battery.spread", b.spread, "must be >= 0 s")
    check(b.width >= 0, "disturbances.battery.width", b.width, "must be >= 0 s (0: 2 x spread)")
    for k, x in enumerate(b.samples):
        check(0 < x <= t_star, f"disturbances.battery.samples[{k}]", x,
              f"must satisfy 0 < T_i <= T* = {t_star} s (T* bounds every lifespan)")
    g = d.gust
    check(g.sigma >= 0, "disturbances.gust.sigma", g.sigma, "must be >= 0 (a fraction of U_max)")
    check(g.tau > 0, "disturbances.gust.tau", g.tau, "must be > 0 s")
    check(0 <= g.cap < 1, "disturbances.gust.cap", g.cap, "must satisfy 0 <= cap < 1 (a fraction of U_max)")
    check(g.vertical >= 0, "disturbances.gust.vertical", g.vertical, "must be >= 0")
    nz = d.noise
    check(nz.sigma >= 0, "disturbances.noise.sigma", nz.sigma, "must be >= 0 (a fraction of each limit)")
    check(0 <= nz.cap < 1, "disturbances.noise.cap", nz.cap, "must satisfy 0 <= cap < 1 (a fraction of each limit)")
    check(g.cap + math.sqrt(3) * nz.cap < 1, "disturbances.noise.cap", nz.cap,
          f"must satisfy gust.cap + sqrt(3) * noise.cap < 1 (gust.cap = {g.cap:g}): a disturbed agent must keep "
          "a positive speed toward its target")
    dr = d.dropout
    check(dr.rate >= 0, "disturbances.dropout.rate", dr.rate, "must be >= 0 per s")
    check(dr.mean_duration > 0, "disturbances.dropout.mean_duration", dr.mean_duration, "must be > 0 s")
    check(dr.max_duration > 0, "disturbances.dropout.max_duration", dr.max_duration, "must be > 0 s")
    lo = d.loss
    check(len(lo.agents) == len(lo.times), "disturbances.loss.times", list(lo.times),
          f"must list one time per entry of disturbances.loss.agents ({len(lo.agents)})")
    for k, a in enumerate(lo.agents):
        check(float(a).is_integer() and 0 <= a < n_agents, f"disturbances.loss.agents[{k}]", a,
              f"must be an agent id 0..{n_agents - 1}")
    check(len(set(lo.agents)) == len(lo.agents), "disturbances.loss.agents", list(lo.agents),
          "must not list an agent twice (a lost agent is out for good)")
    for k, x in enumerate(lo.times):
        check(x >= 0, f"disturbances.loss.times[{k}]", x, "must be >= 0 s")
    check(lo.rate >= 0, "disturbances.loss.rate", lo.rate, "must be >= 0 per s")
    check(isinstance(lo.max_losses, int) and not isinstance(lo.max_losses, bool) and -1 <= lo.max_losses <= n_agents,
          "disturbances.loss.max_losses", lo.max_losses, f"must be an integer -1 (N - 1) .. {n_agents}")
