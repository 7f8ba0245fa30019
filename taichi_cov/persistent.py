"""Persistent coverage with information decay (issue 16): the metrics of a run that never ends.

Pure NumPy on logged samples and on the field's per-voxel update times: trailing-window averages,
the age of information (time since each voxel was last sensed), a detected steady state, and the
sizing bound's inputs for a scenario (its sensing integral, domain volume and battery duty cycle).
"""
from __future__ import annotations

import math

import numpy as np

#: the trailing average has "stopped changing" when it moves by at most this (absolute, on a fraction)
#: between one window and the next, from some time on to the end of the run
STEADY_TOL = 0.03
#: columns a decaying run adds to timeseries.csv (after the per-agent columns)
COLUMNS = ("q_mean", "age_mean", "age_p95", "age_max", "error_reduction_avg", "covered_fraction_avg")


def trailing_mean(t: np.ndarray, y: np.ndarray, window: float) -> np.ndarray:
    """At each sample k, the mean of the samples y_j with t_k − window < t_j ≤ t_k (regular logs: a time average)."""
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if len(t) == 0:
        return np.zeros(0)
    csum = np.concatenate([[0.0], np.cumsum(y)])
    first = np.searchsorted(t, t - window + 1e-9, side="left")
    idx = np.arange(len(t))
    return (csum[idx + 1] - csum[first]) / (idx + 1 - first)


def ages(updated: np.ndarray, mask: np.ndarray, now: float) -> "tuple[float, float, float]":
    """Age of information over the domain voxels: (mean, 95th percentile, max) of now − last update [s]."""
    age = np.maximum(0.0, now - updated[mask])
    if age.size == 0:
        return 0.0, 0.0, 0.0
    return float(age.mean()), float(np.percentile(age, 95)), float(age.max())


def steady_state(t: np.ndarray, y: np.ndarray, window: float, tol: float = STEADY_TOL) -> "dict | None":
    """The first time t_s from which the trailing average of ``y`` changes by at most ``tol`` over one window
    at every later sample, and the level (the mean of y from t_s to the end); None when the run holds no
    such stretch of at least one window after two windows of history."""
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if len(t) < 3 or t[-1] - t[0] < 3 * window:
        return None
    avg = trailing_mean(t, y, window)
    prev = np.interp(t - window, t, avg)
    ok = (t - t[0] >= 2 * window) & (np.abs(avg - prev) <= tol)
    bad = np.flatnonzero(~ok)
    k = 0 if len(bad) == 0 else int(bad[-1]) + 1
    if k >= len(t) or t[-1] - t[k] < window:
        return None
    return {"t": float(t[k]), "level": float(y[k:].mean()), "min": float(y[k:].min()), "max": float(y[k:].max())}


def duty_cycle(sc) -> float:
    """Mean fraction of the time an agent is airborne: T̄_i / T* for the hybrid protocol's battery schedule
    (each agent flies one battery of lifespan T_i per period T*, Remark 3); 1 for the local protocol."""
    if sc.protocol != "hybrid":
        return 1.0
    from .deployment import agent_lifespans

    lifes = [life for agent in agent_lifespans(sc) for life in agent]
    return float(np.mean(lifes) / sc.battery.t_star)


def sensing_integral(sc) -> float:
    """Mean over the team of ∫S_i dV of one agent's whole footprint (eq. 5)."""
    from . import reference as ref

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
    from .domain import build_domain, build_grid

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
    from .scenario import decay_rates

    g = _grid(sc, grid)
    return float(decay_rates(sc, g)[g.mask].mean())


def scenario_bound(sc, level: "float | None" = None, decay_rate: "float | None" = None, grid=None):
    """:func:`taichi_cov.bounds.persistent_bound` for a scenario: its mean δ (or ``decay_rate``), q = C* (or
    ``level``), its domain volume, its team's sensing integral and its battery duty cycle."""
    from .bounds import persistent_bound

    g = _grid(sc, grid)
    rate = mean_rate(sc, g) if decay_rate is None else float(decay_rate)
    if not rate > 0 or not math.isfinite(rate):
        raise ValueError(f"decay rate δ = {rate!r} is out of range; allowed: finite and > 0 1/s "
                         "(set coverage.decay_rate or pass --decay-rate)")
    return persistent_bound(rate, sc.c_star if level is None else float(level), domain_volume(sc, g),
                            sensing_integral(sc), duty_cycle(sc))
