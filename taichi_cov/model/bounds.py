"""Team-size bound of Theorem 4 (eq. 40, 45) and the kappa limit of Theorem 2 (eq. 32).

With ``f = U_max T* / R_D`` and ``F = f^3``, eq. 45 reads ``N^3 / (N - 1) <= F``, i.e.
``N^3 - F N + F <= 0``.  Eq. 40 is Cardano's formula for the depressed cubic
``N^3 + p N + q = 0`` with ``p = -F``, ``q = F``: writing ``N = u + v`` with ``u v = F/3``,

    u^3 = -q/2 + sqrt(q^2/4 + p^3/27) = (sqrt(3) sqrt(27 F^2 - 4 F^3) - 9 F) / 18 = g^3 / 18,

so ``u = g / (2^{1/3} 3^{2/3})`` and ``v = F / (3u) = (2/3)^{1/3} F / g``, the two terms of eq. 40.
For ``F > 27/4`` the discriminant is negative (three real roots, the casus irreducibilis) and
``g`` is complex; the three cube-root branches ``g ω^k`` give the three real roots.  We evaluate
all three branches in complex arithmetic and return the largest real one.  For ``F < 27/4``
only one root is real, and it is negative.  ``N^3/(N-1)`` increases for ``N > 3/2``, so the
integers ``N >= 2`` satisfying eq. 45 are exactly ``2..floor(root)``; the smallest value over
integers ``N >= 2`` is 8 (at ``N = 2``), so no team of two or more exists when ``f^3 < 8``.
"""
from __future__ import annotations

import cmath
import math
from fractions import Fraction
from dataclasses import dataclass

_OMEGA = complex(-0.5, math.sqrt(3.0) / 2.0)  # primitive cube root of unity
#: above this f the bound (about f^1.5 agents) is taken as floor(f^1.5): floats no longer resolve
#: the integer N in eq. 45, and f^3 overflows for f > 5e102
F_EXACT_MAX = 1e4


def _positive(name: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} = {value!r} is out of range; allowed: finite and > 0")
    return float(value)


def f_parameter(u_max: float, t_star: float, radius: float) -> float:
    """f = U_max T* / R_D (§3.1.4), kept inside the positive finite floats when the product over- or underflows."""
    f = _positive("u_max", u_max) * _positive("t_star", t_star) / _positive("radius", radius)
    return min(max(f, 5e-324), 1.7976931348623157e308)


def bound_eq40(f: float) -> float:
    """The right-hand side of eq. 40: the largest real root of N^3 - f^3 N + f^3 = 0.

    Negative when f^3 < 27/4 (the cubic then has no positive root).
    """
    f = _positive("f", f)
    if f > F_EXACT_MAX:
        return f ** 1.5 if f < 1e200 else math.inf  # N^3 ≈ F N: eq. 40 would overflow; rel. error < 1e-6
    if f < 1e-10:
        return -f  # N^3 ≈ -F: eq. 40 would underflow to 0 / 0
    F = f**3
    if F < 27.0 / 4.0:  # one real root: Cardano with the cancellation-free branch v^3 = -q/2 - sqrt(D)
        v = -((F / 2.0 + math.sqrt(F * F / 4.0 - F**3 / 27.0)) ** (1.0 / 3.0))
        return v + (F / 3.0) / v  # u = (F/3) / v since u v = F/3
    g3 = math.sqrt(3.0) * cmath.sqrt(27.0 * F**2 - 4.0 * F**3) - 9.0 * F  # g^3 of eq. 40
    g0 = g3 ** (1.0 / 3.0)  # principal cube root (g3 is never 0 for f > 0)
    best = -math.inf
    for k in range(3):
        g = g0 * _OMEGA**k
        n = (2.0 / 3.0) ** (1.0 / 3.0) * F / g + g / (2.0 ** (1.0 / 3.0) * 3.0 ** (2.0 / 3.0))  # eq. 40
        if abs(n.imag) <= 1e-7 * max(1.0, abs(n)):
            best = max(best, n.real)
    return best


def satisfies_eq45(n: int, f: float) -> bool:
    """N^3 / (N - 1) <= f^3 (eq. 45), for an integer N >= 2."""
    if n < 2:
        raise ValueError(f"n = {n!r} is out of range; allowed: an integer >= 2 (eq. 45 assumes N >= 2)")
    return Fraction(n) ** 3 <= Fraction(f) ** 3 * (n - 1)  # eq. 45 multiplied out, exact: no overflow, no rounding


@dataclass(frozen=True)
class BoundResult:
    """Outcome of the Theorem 4 bound for one f (and, from check_team_size, one team size)."""

    f: float  #: U_max T* / R_D
    n_max: int  #: largest integer N >= 2 with N^3/(N-1) <= f^3; 0 when none exists
    n_real_root: float  #: eq. 40's value, the largest real root of N^3 - f^3 N + f^3
    feasible: bool  #: max_agents: n_max >= 2; check_team_size: the requested team is covered
    message: str  #: human-readable explanation
    n: int | None = None  #: the team size checked (check_team_size only)


def _bound(f: float) -> BoundResult:
    root = bound_eq40(f)
    if f > F_EXACT_MAX:
        n = int(min(root, 1e18))
        return BoundResult(f=f, n_max=n, n_real_root=root, feasible=True,
                           message=f"Theorem 4: at most about {n:.3g} agents for f = {f:g} (f^1.5: any practical team)")
    if f**3 < 8.0:
        msg = (f"no team of N >= 2 satisfies N^3/(N-1) <= f^3 (eq. 45): f = {f:g} gives f^3 = {f**3:g} < 8, "
               "the minimum of N^3/(N-1) over integers N >= 2 (at N = 2); raise U_max or T*, or shrink R_D")
        return BoundResult(f=f, n_max=0, n_real_root=root, feasible=False, message=msg)
    n = max(2, int(math.floor(root)))
    while satisfies_eq45(n + 1, f):  # guard against rounding in eq. 40 near an integer
        n += 1
    while n > 2 and not satisfies_eq45(n, f):
        n -= 1
    msg = f"Theorem 4: at most {n} agents for f = {f:g} (eq. 40 gives {root:.6g})"
    return BoundResult(f=f, n_max=n, n_real_root=root, feasible=True, message=msg)


def bound_for(u_max: float, t_star: float, radius: float) -> BoundResult:
    """The Theorem 4 bound for these parameters, with an explanation."""
    return _bound(f_parameter(u_max, t_star, radius))


def max_agents(u_max: float, t_star: float, radius: float) -> int:
    """Largest integer N >= 2 with N^3/(N-1) <= f^3 (eq. 40/45); 0 if there is none.

    The explanation for 0 is in :func:`bound_for`'s message.
    """
    return bound_for(u_max, t_star, radius).n_max


def check_team_size(n: int, u_max: float, t_star: float, radius: float) -> BoundResult:
    """Whether a team of n agents meets Theorem 4's sufficient condition.

    N = 1 is accepted: Theorem 4 assumes N >= 2; a lone agent is always i_cr and is kept safe by
    Theorem 2 alone.
    """
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n = {n!r} is out of range; allowed: an integer >= 1")
    n = int(n)
    b = bound_for(u_max, t_star, radius)
    if n == 1:
        return BoundResult(b.f, b.n_max, b.n_real_root, True,
                           "N = 1: Theorem 4 does not apply (it assumes N >= 2); the lone agent is the "
                           "power-critical agent, kept safe by Theorem 2", n)
    if satisfies_eq45(n, b.f):
        return BoundResult(b.f, b.n_max, b.n_real_root, True,
                           f"N = {n} satisfies N^3/(N-1) <= f^3 (eq. 45); the bound is {b.n_max}", n)
    why = b.message if b.n_max == 0 else f"the bound for f = {b.f:g} is {b.n_max} (eq. 40 gives {b.n_real_root:.6g})"
    return BoundResult(b.f, b.n_max, b.n_real_root, False,
                       f"N = {n} violates N^3/(N-1) <= f^3 (eq. 45): {why}", n)


def kappa_limit(u_max: float, rate_at_cutoff: float) -> float:
    """Theorem 2: kappa_icr must be < U_max / |dV/dt at cutoff| (eq. 32); inf if the rate is 0."""
    u = _positive("u_max", u_max)
    if not math.isfinite(rate_at_cutoff):
        raise ValueError(f"rate_at_cutoff = {rate_at_cutoff!r} is out of range; allowed: finite [V/s]")
    r = abs(rate_at_cutoff)
    return math.inf if r == 0.0 else u / r  # eq. 32


def kappa_is_safe(kappa: float, u_max: float, rate_at_cutoff: float) -> bool:
    """kappa < U_max / |dV/dt at cutoff| (eq. 32, strict)."""
    return 0.0 < kappa < kappa_limit(u_max, rate_at_cutoff)


# ----------------------------------------------------------------------------- persistent coverage (issue 16)

@dataclass(frozen=True)
class PersistentBound:
    """The steady-state sizing bound of persistent coverage with information decay.

    In a steady state sensing replaces what decays: Σ_airborne ∫S_i dV ≥ δ ∫_D Q dV, so holding Q ≥ q
    everywhere needs N_airborne ∫S dV ≥ δ q V; with agents airborne a fraction ``duty_cycle`` of the time,
    N ≥ δ q V / (duty · ∫S dV). A necessary condition: overlap, travel and footprints cut by ∂D only raise it.
    """

    decay_rate: float  #: δ [1/s]
    level: float  #: q, the level to hold everywhere (C* for "covered")
    volume: float  #: V = |D| [m³]
    sensing_integral: float  #: ∫S dV of one airborne agent [m³/s in Q's units]
    duty_cycle: float  #: mean fraction of the time an agent is airborne (T̄_i / T* for the battery schedule)
    n_airborne_min: float  #: δ q V / ∫S dV
    n_min: int  #: ceil(n_airborne_min / duty_cycle)
    message: str


def persistent_bound(decay_rate: float, level: float, volume: float, sensing_integral: float,
                     duty_cycle: float = 1.0) -> PersistentBound:
    """The smallest team that can hold Q ≥ ``level`` on a domain of ``volume`` against decay ``decay_rate``."""
    d = _positive("decay_rate", decay_rate)
    q = _positive("level", level)
    v = _positive("volume", volume)
    s = _positive("sensing_integral", sensing_integral)
    duty = _positive("duty_cycle", duty_cycle)
    if duty > 1:
        raise ValueError(f"duty_cycle = {duty_cycle!r} is out of range; allowed: 0 < duty_cycle <= 1")
    n_air = d * q * v / s
    if not math.isfinite(n_air / duty) or n_air / duty > 1e15:
        raise ValueError(f"level = {level!r}, decay_rate = {decay_rate!r}: δ q V / ∫S dV = {n_air / duty:.4g} agents; "
                         "the product of the level and the decay rate is out of range (the team would exceed 1e15)")
    n_min = max(1, math.ceil(n_air / duty - 1e-12))
    msg = (f"persistent coverage: holding Q >= {q:g} on {v:.6g} m³ against δ = {d:g} 1/s needs "
           f"N_airborne ∫S dV >= δ q V, i.e. N_airborne >= {n_air:.4g} (∫S dV = {s:.6g} per agent); with a duty "
           f"cycle of {duty:.4g} (time airborne / T*) at least N = {n_min} agents")
    return PersistentBound(d, q, v, s, duty, n_air, n_min, msg)
