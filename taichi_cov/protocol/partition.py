"""Energy-aware domain partitioning (§3.1.3, eq. 27–36).

The hemisphere of radius ``R_D`` is split, in the shell norm (Euclidean or the ∞-norm the
experiments used; the caller measures positions), into a core ``[0, R_cr]`` for the
power-critical agent ``i_cr`` (eq. 27, 30) and ``N - 1`` concentric shells of equal volume
(eq. 33–36), shell 1 outermost, assigned by decreasing voltage.

Deviation from the printed eq. 36: as printed it divides by ``N - 1`` at every step, which does
not give the equal volumes that eq. 34 demands (nor the ``R_{N-2} = R_D/(N-1)^{1/3}`` used in the
proof of Theorem 4).  We use the closed form that does satisfy eq. 34:
``R_rho^3 = R_D^3 - rho (R_D^3 - R_cr^3) / (N - 1)``, of which eq. 35 is the case rho = 1.

Agents that are not airborne (on the pad at O: landed, waiting for the battery swap, or not
yet deployed) never become ``i_cr``: eq. 27's argmin runs over airborne agents only (a
just-landed agent has ``V ~ V^co`` and would otherwise keep the role while an airborne agent
with a nearly flat battery sits in a far shell, breaking Remark 2).  Two policies place them:

* ``grounded="hold"`` (default): ``N`` is the team size.  Grounded agents hold the outermost
  shells (they will next fly on a fresh pack, Assumption 2, so they rank above every airborne
  agent; ties by id) and those shells go unpatrolled while they wait; airborne agents fill the
  inner shells and the core by decreasing voltage.  Then a take-off (a fresh pack joins at the
  top of the airborne order) moves no airborne agent, and every agent steps one shell inward
  only at a cutoff, i.e. once every ``T*/N`` (Theorem 3) — exactly the one-shell-per-period
  motion the proof of Theorem 4 and its footnote 1 rely on.  A lone airborne agent is ``i_cr``
  with ``R_cr = min((R_D^3/N)^{1/3}, kappa (V - V^co))``: it covers the core and retracts to O
  as its pack drains (Theorem 2), which keeps Remark 2.
* ``grounded="release"``: ``N`` is the number of airborne agents ``n_air`` and grounded agents
  get an empty subdomain ``(0, 0)``.  More coverage (a lone agent is ``i_cr`` with the cap
  ``R_D``, so it covers the whole domain while ``kappa (V - V^co) >= R_D``), but shells
  re-expand while an agent waits on the pad and shrink at its take-off, so agents may face
  more than one shell of inward transfer per period; Theorem 4's bound then does not cover
  the worst case.

With no airborne agent there is no ``i_cr``: every agent gets ``(0, 0)``.
Ties in voltage are broken by agent id (the lower id is ``i_cr`` / the outer one).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable, Literal, Sequence

import numpy as np
from numpy.typing import ArrayLike

from geometry import portable as pm

#: shell index of the power-critical agent in :attr:`Partition.shell`
CRITICAL = 0
#: shell index of an agent that is not airborne
GROUNDED = -1

ShellRadiiFn = Callable[[float, float, int], Sequence[float]]


def _shell_radii(R_D: float, R_cr: float, n: int) -> tuple[float, ...]:
    """Interior radii (R_1, ..., R_{n-2}) of the n - 1 equal-volume shells between R_cr and R_D.

    Eq. 35–36 in the closed form R_rho^3 = R_D^3 - rho (R_D^3 - R_cr^3)/(n - 1) that satisfies eq. 34.
    """
    from geometry.shells import shell_radii

    return tuple(float(r) for r in shell_radii(R_D, R_cr, n))


def power_critical(voltages: ArrayLike, v_cutoff: float, airborne: ArrayLike) -> int:
    """i_cr = argmin over airborne agents of V_i - V^co (eq. 27); the lowest id on ties."""
    v = np.asarray(voltages, dtype=np.float64)
    air = np.asarray(airborne, dtype=bool)
    if v.ndim != 1 or air.shape != v.shape:
        raise ValueError(f"airborne has shape {air.shape}, voltages {v.shape}: allowed: two (N,) arrays")
    if not air.any():
        raise ValueError("airborne = all False: eq. 27 needs at least one airborne agent")
    margin = np.where(air, v - v_cutoff, np.inf)  # eq. 27
    return int(np.argmin(margin))


@dataclass(frozen=True)
class Partition:
    """Subdomains of one instant: agent i patrols inner[i] <= r <= outer[i] (shell norm)."""

    n: int  #: N used in eq. 30 and 34–36 (team size, or n_air under grounded="release")
    n_air: int  #: number of airborne agents
    i_cr: int | None  #: the power-critical agent (eq. 27), None when nobody flies
    r_cr: float  #: R_cr of eq. 30
    boundaries: tuple[float, ...]  #: (R_D, R_1, ..., R_{N-2}, R_cr) (N = 1: (R_D, R_cr)); () when nobody flies
    order: tuple[int, ...]  #: agent ids of shells 1..N-1, outermost first
    shell: tuple[int, ...]  #: per agent: CRITICAL (0), shell index l >= 1 (grounded agents too under "hold"), or GROUNDED (-1)
    inner: tuple[float, ...]  #: per agent inner radius
    outer: tuple[float, ...]  #: per agent outer radius
    airborne: tuple[bool, ...]  #: per agent

    def radii(self, agent: int) -> tuple[float, float]:
        """(inner, outer) radius of the agent's subdomain."""
        return self.inner[agent], self.outer[agent]

    @property
    def outer_agent(self) -> int | None:
        """The agent of shell 1 (the paper's i = 1, whose domain is all of D), if it flies."""
        if self.order and self.airborne[self.order[0]]:
            return self.order[0]
        return None

    def in_subdomain(self, agent: int, r: float) -> bool:
        """The appendix-6.1 domain test: r <= R_D for the outer agent, r <= its outer radius else.

        One-sided, as in the paper: an agent inside its inner radius is "in" its subdomain (its
        coverage mask M_3 pushes it outward).  False for an agent that is not airborne.
        """
        if not self.airborne[agent] or self.i_cr is None:
            return False
        if agent == self.outer_agent:
            return r <= self.boundaries[0]
        return r <= self.outer[agent]

    def contains(self, agent: int, r: ArrayLike) -> np.ndarray:
        """Two-sided membership inner <= r <= outer, e.g. for the masks M_2, M_3 (eq. 29, 38)."""
        rr = np.asarray(r, dtype=np.float64)
        return (rr >= self.inner[agent]) & (rr <= self.outer[agent])


def _call_shell_fn(fn: ShellRadiiFn, R_D: float, R_cr: float, n: int) -> tuple[float, ...]:
    radii = tuple(float(x) for x in fn(R_D, R_cr, n))
    if len(radii) == n:  # the function returned (R_D, R_1, ..., R_cr): keep the interior
        radii = radii[1:-1]
    if len(radii) != n - 2:
        raise ValueError(f"shell_radii_fn returned {len(radii)} radii for N = {n}; allowed: the N - 2 interior "
                         "radii (R_1, ..., R_{N-2}) or all N boundaries (R_D, ..., R_cr)")
    full = (R_D, *radii, R_cr)
    if any(b > a for a, b in zip(full, full[1:])):
        raise ValueError(f"shell_radii_fn returned {radii!r}; allowed: non-increasing from R_D = {R_D} to R_cr = {R_cr}")
    return radii


def partition(voltages: ArrayLike, airborne: ArrayLike, v_cutoff: float, kappa: float | ArrayLike, R_D: float,
              shell_radii_fn: ShellRadiiFn | None = None, *,
              grounded: Literal["hold", "release"] = "hold") -> Partition:
    """Assign the core and the shells (eq. 27–36); see the module docstring for grounded agents.

    ``kappa`` is kappa_icr of eq. 30 [m/V], one value or one per agent.  ``shell_radii_fn(R_D,
    R_cr, N)`` may replace the built-in equal-volume radii.
    """
    v = np.asarray(voltages, dtype=np.float64)
    air = np.asarray(airborne, dtype=bool)
    if v.ndim != 1 or v.size < 1:
        raise ValueError(f"voltages has shape {v.shape}; allowed: (N,) with N >= 1")
    if air.shape != v.shape:
        raise ValueError(f"airborne has shape {air.shape}; allowed: {v.shape}, like voltages")
    if not np.all(np.isfinite(v[air])):
        raise ValueError(f"voltages = {v.tolist()!r}; allowed: finite for every airborne agent")
    if not math.isfinite(v_cutoff):
        raise ValueError(f"v_cutoff = {v_cutoff!r} is out of range; allowed: finite")
    if not (math.isfinite(R_D) and R_D > 0):
        raise ValueError(f"R_D = {R_D!r} is out of range; allowed: finite and > 0 m")
    k = np.broadcast_to(np.asarray(kappa, dtype=np.float64), v.shape)
    if not np.all(np.isfinite(k) & (k > 0)):
        raise ValueError(f"kappa = {kappa!r} is out of range; allowed: finite and > 0 m/V")
    if grounded not in ("hold", "release"):
        raise ValueError(f"grounded = {grounded!r} is out of range; allowed: 'hold' or 'release'")
    n_agents, n_air = v.size, int(air.sum())
    airborne_t = tuple(bool(a) for a in air)
    if n_air == 0:
        zeros = (0.0,) * n_agents
        return Partition(n=n_agents if grounded == "hold" else 0, n_air=0, i_cr=None, r_cr=0.0, boundaries=(),
                         order=(), shell=(GROUNDED,) * n_agents, inner=zeros, outer=zeros, airborne=airborne_t)

    i_cr = power_critical(v, v_cutoff, air)  # eq. 27
    n = n_agents if grounded == "hold" else n_air
    cap = float(pm.cbrt(R_D * R_D * R_D / n))
    r_cr = max(0.0, min(cap, float(k[i_cr] * (v[i_cr] - v_cutoff))))  # eq. 30, clipped at 0

    ids = np.arange(n_agents)
    fliers = [int(i) for i in sorted(ids[air & (ids != i_cr)], key=lambda i: (-v[i], i))]  # V_i1 > V_i2 > ...
    on_pad = [int(i) for i in ids[~air]] if grounded == "hold" else []
    order = tuple(on_pad + fliers)  # shells 1..N-1, outermost first

    if n >= 2:
        interior = _call_shell_fn(shell_radii_fn, R_D, r_cr, n) if shell_radii_fn else _shell_radii(R_D, r_cr, n)
        boundaries = (float(R_D), *interior, r_cr)
    else:  # a lone agent: the core only; r_cr < r <= R_D belongs to nobody
        boundaries = (float(R_D), r_cr)
    shell = [GROUNDED] * n_agents
    inner = [0.0] * n_agents
    outer = [0.0] * n_agents
    shell[i_cr], outer[i_cr] = CRITICAL, r_cr
    for ell, agent in enumerate(order, start=1):
        shell[agent] = ell
        outer[agent], inner[agent] = boundaries[ell - 1], boundaries[ell]
    return Partition(n=n, n_air=n_air, i_cr=i_cr, r_cr=r_cr, boundaries=boundaries, order=order,
                     shell=tuple(shell), inner=tuple(inner), outer=tuple(outer), airborne=airborne_t)


@dataclass(frozen=True)
class ShellBounds:
    """:func:`partition` as arrays (what the step loop needs every step), without per-agent Python."""

    inner: np.ndarray  #: (N,) inner radius per agent (0 for grounded agents and i_cr)
    outer: np.ndarray  #: (N,) outer radius per agent (0 for grounded agents)
    i_cr: int | None  #: the power-critical agent (eq. 27), None when nobody flies
    outer_agent: int | None  #: the agent of shell 1 if it flies (the paper's i = 1)
    n_air: int


@functools.lru_cache(maxsize=64)
def _boundaries(R_D: float, r_cr: float, n: int) -> np.ndarray:
    """(R_D, R_1, ..., R_{n-2}, R_cr) as a read-only array; R_cr is often capped, so it repeats step to step."""
    b = np.array((R_D, *_shell_radii(R_D, r_cr, n), r_cr))
    b.setflags(write=False)
    return b


def shell_bounds(voltages: np.ndarray, airborne: np.ndarray, v_cutoff: float, kappa: float, R_D: float, *,
                 grounded: Literal["hold", "release"] = "hold", volume=None) -> ShellBounds:
    """The same subdomains as :func:`partition` (bitwise), for inputs it has already validated.

    ``volume`` (issue 23, a :class:`geometry.geodesic.VolumeMap`): radii in a distance whose balls do not
    grow as r^3 (geodesic g). Eq. 30's cap and eq. 34's equal volumes are then solved in the volume radius
    u(r) = R_D (V(r) / V_D)^(1/3), where they read as printed, and mapped back to r; R_cr stays
    kappa (V - V^co) in r, so Theorem 2's retreat speed is unchanged."""
    v = np.asarray(voltages, dtype=np.float64)
    air = np.asarray(airborne, dtype=bool)
    n_agents = v.size
    n_air = int(np.count_nonzero(air))
    inner = np.zeros(n_agents)
    outer = np.zeros(n_agents)
    if n_air == 0:
        return ShellBounds(inner, outer, None, None, 0)
    i_cr = int(np.argmin(np.where(air, v - v_cutoff, np.inf)))  # eq. 27
    n = n_agents if grounded == "hold" else n_air
    cap = float(pm.cbrt(R_D * R_D * R_D / n))
    if volume is not None:
        cap = volume.to_r(cap)  # the ball holding 1/n of the volume
    r_cr = max(0.0, min(cap, float(kappa * (v[i_cr] - v_cutoff))))  # eq. 30, clipped at 0
    ids = np.arange(n_agents)
    fliers = ids[air & (ids != i_cr)]
    fliers = fliers[np.lexsort((fliers, -v[fliers]))]  # V_i1 > V_i2 > ..., ties by id
    order = np.concatenate([ids[~air], fliers]) if grounded == "hold" else fliers
    if n >= 2:
        b = _boundaries(float(R_D), r_cr, n) if volume is None else volume.boundaries(float(R_D), r_cr, n)
        outer[order] = b[:len(order)]
        inner[order] = b[1:len(order) + 1]
    outer[i_cr] = r_cr
    outer_agent = int(order[0]) if len(order) and air[order[0]] else None
    return ShellBounds(inner, outer, i_cr, outer_agent, n_air)


@dataclass(frozen=True)
class BatchShellBounds:
    """:func:`shell_bounds_batch`'s subdomains of B teams: (B, N) radii and (B,) agents (−1: none)."""

    inner: np.ndarray  #: (B, N)
    outer: np.ndarray  #: (B, N)
    i_cr: np.ndarray  #: (B,) int64, −1 where nobody flies
    outer_agent: np.ndarray  #: (B,) int64, −1 where shell 1 has no flier
    n_air: np.ndarray  #: (B,) int64


@functools.lru_cache(maxsize=64)
def _caps(R_D: float, n_agents: int) -> np.ndarray:
    """Eq. 30's cap ``cbrt(R_D³ / n)`` for n = 0 … n_agents (entry 0 unused), as :func:`shell_bounds` computes it."""
    caps = np.zeros(n_agents + 1)
    for n in range(1, n_agents + 1):
        caps[n] = float(pm.cbrt(R_D * R_D * R_D / n))
    caps.setflags(write=False)
    return caps


def shell_bounds_batch(voltages: np.ndarray, airborne: np.ndarray, v_cutoff: float, kappa: float,
                       R_D: float) -> BatchShellBounds:
    """:func:`shell_bounds` (``grounded="release"``, no volume map) of B teams at once from (B, N) voltages and
    airborne flags, bitwise each team's alone (issue 32, item 2; deviation 135): the same IEEE operations element
    by element (eq. 27's argmin per row, eq. 30's clip as Python's ``min``/``max`` pick, the fliers ordered by a
    per-row lexsort, eq. 34's radii by the closed form ``cbrt(R_D³ − ρ·step)`` with ``pm.cbrt``)."""
    v = np.asarray(voltages, dtype=np.float64)
    air = np.asarray(airborne, dtype=bool)
    b, n_agents = v.shape
    n_air = np.count_nonzero(air, axis=1)
    inner = np.zeros((b, n_agents))
    outer = np.zeros((b, n_agents))
    fly = n_air > 0
    i_cr = np.argmin(np.where(air, v - v_cutoff, np.inf), axis=1)  # eq. 27 (rows without fliers: masked below)
    rows = np.arange(b)
    cap = _caps(float(R_D), n_agents)[n_air]
    x = kappa * (v[rows, i_cr] - v_cutoff)
    y = np.where(x < cap, x, cap)  # min(cap, x)
    r_cr = np.where(y > 0.0, y, 0.0)  # max(0.0, y): eq. 30, clipped at 0
    ids = np.broadcast_to(np.arange(n_agents), (b, n_agents))
    fliers = air & (ids != i_cr[:, None])
    perm = np.lexsort((ids, np.where(fliers, -v, np.inf)), axis=-1)  # V_i1 > V_i2 > ..., ties by id; then the rest
    rank = np.empty_like(perm)
    np.put_along_axis(rank, perm, ids, axis=-1)
    n = np.maximum(n_air, 2).astype(np.float64)
    R3 = R_D * R_D * R_D
    step = (R3 - r_cr * r_cr * r_cr) / (n - 1.0)  # geometry.shells.shell_radii

    def edge(k: np.ndarray, bi: np.ndarray) -> np.ndarray:  # (R_D, R_1, …, R_{n-2}, R_cr)[k] of team bi
        radius = pm.cbrt(R3 - k.astype(np.float64) * step[bi]) if len(k) else np.zeros(0)
        return np.where(k == 0, float(R_D), np.where(k == n_air[bi] - 1, r_cr[bi], radius))

    bi, ai = np.nonzero(fliers)  # only where n_air >= 2
    k = rank[bi, ai]
    outer[bi, ai] = edge(k, bi)
    inner[bi, ai] = edge(k + 1, bi)
    outer[rows[fly], i_cr[fly]] = r_cr[fly]
    outer_agent = np.where(n_air >= 2, perm[:, 0], -1)
    return BatchShellBounds(inner, outer, np.where(fly, i_cr, -1), outer_agent, n_air)
