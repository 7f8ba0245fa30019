"""What a scenario's numbers imply for persistent coverage: the steady-state bound of eq. (persistent)
for its domain volume, mean decay rate δ, team sensing integral and battery duty cycle (deviation 50s;
:func:`taichi_cov.model.bounds.persistent_bound` is the formula). Here rather than in the protocol because it
builds the scenario's domain and reads its decay map.
"""
from __future__ import annotations

import math

import numpy as np

def duty_cycle(sc) -> float:
    """Mean fraction of the time an agent is airborne: T̄_i / T* for the hybrid protocol's battery schedule
    (each agent flies one battery of lifespan T_i per period T*, Remark 3); 1 for the local protocol."""
    if sc.protocol != "hybrid":
        return 1.0
    from ..protocol.deployment import agent_lifespans

    lifes = [life for agent in agent_lifespans(sc) for life in agent]
    return float(np.mean(lifes) / sc.battery.t_star)


def sensing_integral(sc) -> float:
    """Mean over the team of ∫S_i dV of one agent's whole footprint (eq. 5)."""
    from ..model import reference as ref

    vals = {}
    for a in sc.agents:
        key = (a.sensing_range, a.half_angle, a.mu)
        if key not in vals:
            vals[key] = ref.sensing_integral(ref.Sensor(a.sensing_range, a.half_angle, a.mu,
                                                        sc.c1_units == "normalised"))
    return float(np.mean([vals[(a.sensing_range, a.half_angle, a.mu)] for a in sc.agents]))


def _grid(sc, grid):
    if grid is not None:
        return grid
    from ..domain import build_domain, build_grid

    return build_grid(sc, build_domain(sc))


def domain_volume(sc, grid=None) -> float:
    """|D| [m³] as the simulation sees it: the domain voxels times the voxel volume (``grid``: the scenario's,
    when the caller has it)."""
    g = _grid(sc, grid)
    return float(g.n_domain * g.voxel_volume)


def mean_rate(sc, grid=None) -> float:
    """δ averaged over the domain voxels (the scenario's decay_rate without a decay_map)."""
    if not sc.decay_map:
        return float(sc.decay_rate)
    from .loading import decay_rates

    g = _grid(sc, grid)
    return float(decay_rates(sc, g)[g.mask].mean())


def scenario_bound(sc, level: "float | None" = None, decay_rate: "float | None" = None, grid=None):
    """:func:`taichi_cov.model.bounds.persistent_bound` for a scenario: its mean δ (or ``decay_rate``), q = C* (or
    ``level``), its domain volume, its team's sensing integral and its battery duty cycle."""
    from ..model.bounds import persistent_bound

    g = _grid(sc, grid)
    rate = mean_rate(sc, g) if decay_rate is None else float(decay_rate)
    if not rate > 0 or not math.isfinite(rate):
        raise ValueError(f"decay rate δ = {rate!r} is out of range; allowed: finite and > 0 1/s "
                         "(set coverage.decay_rate or pass --decay-rate)")
    return persistent_bound(rate, sc.c_star if level is None else float(level), domain_volume(sc, g),
                            sensing_integral(sc), duty_cycle(sc))
