"""The deployment schedule of Remark 3 and Theorem 3.

Virtual deployment points occur every ``T*/N``; the m-th point belongs to agent ``m mod N`` and
is that agent's sortie ``k = m // N``.  The agent takes off ``T_i^w = T* - T_i`` after its virtual
point, ``T_i`` being the lifespan of the battery it flies on that sortie, so it reaches its
cutoff at ``nominal + T*`` and consecutive cutoffs are exactly ``T*/N`` apart (Theorem 3).  An
agent lands at its cutoff exactly at its next virtual point, then waits ``T^w`` for the new
battery's take-off (Assumption 2).

Agent-index convention: agents have 0-based ids ``0..N-1`` and deploy in id order, id 0 first,
as in the paper's Table 2 (agents 1, 2, 3 launched at 0, 330, 660 s).  In the proof of
Theorem 3 the first deployer is called agent ``N``: our id ``j`` is the proof's agent ``N - j``
and Table 2's agent ``j + 1``.  Battery cycling: an agent's k-th sortie (0-based) flies its
battery ``k mod len(lifespans_by_agent[agent])``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from taichi_cov.protocol.battery import waiting_period


@dataclass(frozen=True)
class Sortie:
    """One flight of one agent: virtual point, take-off and cutoff times [s]."""

    agent: int  #: 0-based agent id
    battery_index: int  #: index into that agent's lifespan list
    nominal: float  #: the virtual deployment point (Remark 3)
    takeoff: float  #: t_i^d = nominal + T_i^w
    cutoff: float  #: t_i^co = t_i^d + T_i
    lifespan: float  #: T_i of the battery flown
    sortie: int = 0  #: 0-based count of this agent's sorties

    def __post_init__(self) -> None:
        for name in ("agent", "battery_index", "sortie"):
            v = getattr(self, name)
            if v < 0:
                raise ValueError(f"Sortie.{name} = {v!r} is out of range; allowed: >= 0")
        if not (math.isfinite(self.lifespan) and self.lifespan > 0):
            raise ValueError(f"Sortie.lifespan = {self.lifespan!r} is out of range; allowed: finite and > 0 s")
        if not self.takeoff >= self.nominal:
            raise ValueError(f"Sortie.takeoff = {self.takeoff!r} is out of range; allowed: >= nominal = {self.nominal!r}")
        if not self.cutoff > self.takeoff:
            raise ValueError(f"Sortie.cutoff = {self.cutoff!r} is out of range; allowed: > takeoff = {self.takeoff!r}")

    @property
    def waiting(self) -> float:
        """T_i^w = takeoff - nominal [s]."""
        return self.takeoff - self.nominal

    def airborne(self, t: float) -> bool:
        """True while takeoff <= t < cutoff."""
        return self.takeoff <= t < self.cutoff


def deployment_schedule(lifespans_by_agent: Sequence[Sequence[float]], t_star: float, t_end: float) -> list[Sortie]:
    """The sorties whose virtual point is before ``t_end``, in order of virtual point (= of cutoff).

    Filtering on the virtual point keeps the list gap-free (take-off times are not monotone
    when waiting periods differ); a sortie may take off at or after ``t_end``.

    ``lifespans_by_agent[j]`` lists agent j's batteries in order of use.  Raises ``ValueError``
    if a lifespan exceeds ``t_star`` ("T* must bound every lifespan").
    """
    n = len(lifespans_by_agent)
    if n < 1:
        raise ValueError("deployment_schedule: lifespans_by_agent = [] is out of range; allowed: at least one agent")
    if not (math.isfinite(t_star) and t_star > 0):
        raise ValueError(f"deployment_schedule: t_star = {t_star!r} is out of range; allowed: finite and > 0 s")
    for j, lifes in enumerate(lifespans_by_agent):
        if len(lifes) < 1:
            raise ValueError(f"deployment_schedule: lifespans_by_agent[{j}] = {list(lifes)!r} is out of range; "
                             "allowed: at least one battery")
        for b, life in enumerate(lifes):
            try:
                waiting_period(float(life), float(t_star))
            except ValueError as e:
                raise ValueError(f"deployment_schedule: lifespans_by_agent[{j}][{b}] = {life!r}: {e}") from None
    if not (math.isfinite(t_end) and t_end >= 0):
        raise ValueError(f"deployment_schedule: t_end = {t_end!r} is out of range; allowed: finite and >= 0 s")
    period = t_star / n  # virtual points every T*/N (Remark 3)
    out: list[Sortie] = []
    m = 0
    while m * period < t_end:
        agent, k = m % n, m // n
        lifes = lifespans_by_agent[agent]
        b = k % len(lifes)
        life = float(lifes[b])
        nominal = m * t_star / n
        takeoff = nominal + waiting_period(life, t_star)  # t^d = virtual point + T^w (Remark 3)
        out.append(Sortie(agent=agent, battery_index=b, nominal=nominal, takeoff=takeoff,
                          cutoff=takeoff + life, lifespan=life, sortie=k))  # t^co = t^d + T_i (§2.2)
        m += 1
    return out


def airborne_mask(schedule: Sequence[Sortie], n_agents: int, t: float) -> np.ndarray:
    """Boolean (n_agents,): which agents fly at time t (takeoff <= t < cutoff)."""
    mask = np.zeros(n_agents, dtype=bool)
    for s in schedule:
        if s.airborne(t):
            mask[s.agent] = True
    return mask


def active_sortie(schedule: Sequence[Sortie], agent: int, t: float) -> Sortie | None:
    """The sortie of ``agent`` in flight at time t, or None while it is on the pad."""
    for s in schedule:
        if s.agent == agent and s.airborne(t):
            return s
    return None


def agent_lifespans(sc) -> list[list[float]]:
    """Each agent's battery lifespans: its own ``lifespans`` or the scenario's."""
    return [list(a.lifespans or sc.battery.lifespans) for a in sc.agents]


def schedule_for(sc, t_end: float) -> list[Sortie]:
    """The scenario's sorties until ``t_end``.

    "theorem3": take-off = virtual point + T_w (Remark 3), the whole schedule shifted so the first
    take-off is at t = 0 (a shift keeps Theorem 3's cutoff spacing). "virtual": take-off at the
    virtual points (as the paper's trials did, Tables 2–3); a landing may then overlap a take-off.
    """
    sorties = deployment_schedule(agent_lifespans(sc), sc.battery.t_star, t_end + sc.battery.t_star)
    if sc.battery.schedule == "virtual":
        sorties = [replace(s, takeoff=s.nominal, cutoff=s.nominal + s.lifespan) for s in sorties]
    else:
        shift = min(s.takeoff for s in sorties)
        sorties = [replace(s, nominal=s.nominal - shift, takeoff=s.takeoff - shift, cutoff=s.cutoff - shift)
                   for s in sorties]
    return [s for s in sorties if s.takeoff < t_end]


def retime_after_losses(nominal: np.ndarray, waiting: np.ndarray, losses: Sequence[dict], t_star: float) -> np.ndarray:
    """Take-off times (N, S) after agent losses (issue 17): the schedule shifted to the remaining team.

    ``nominal[i, k]`` is agent i's k-th virtual point (+inf: none), ``waiting`` its T^w. Each loss
    (in order; a dict with ``agent`` and ``next_sortie``, the agents' next-sortie indices at the loss)
    drops the lost agent's sorties from its next one on, and re-spaces every remaining not-yet-flown
    sortie, in their order, ``T*/M`` apart for the M agents left, starting at the first of them:
    Remark 3's spacing for the smaller team. A take-off that falls before its agent has landed waits.
    """
    v = np.array(nominal, dtype=np.float64)
    alive = np.ones(len(v), dtype=bool)
    for loss in losses:
        i = int(loss["agent"])
        nxt = np.asarray(loss["next_sortie"], dtype=np.int64)
        alive[i] = False
        v[i, :] = np.where(np.arange(v.shape[1]) >= nxt[i], np.inf, v[i, :])
        m = int(alive.sum())
        if m == 0:
            continue
        fut = [(v[j, k], j, k) for j in np.flatnonzero(alive) for k in range(int(nxt[j]), v.shape[1])
               if np.isfinite(v[j, k])]
        fut.sort()
        if not fut:
            continue
        v0 = fut[0][0]
        for idx, (_, j, k) in enumerate(fut):
            v[j, k] = v0 + idx * t_star / m
    return v + waiting
