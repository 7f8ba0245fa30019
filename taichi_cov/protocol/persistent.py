"""Persistent coverage with information decay (issue 16): the metrics of a run that never ends.

Pure NumPy on logged samples and on the field's per-voxel update times: trailing-window averages,
the age of information (time since each voxel was last sensed) and a detected steady state (the sizing
bound of a scenario is :mod:`taichi_cov.scenario.sizing`).
"""
from __future__ import annotations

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
