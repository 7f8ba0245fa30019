"""Monte Carlo answers of a sweep over seeds (issue 17): distributions of the figures and coverage bands.

A sweep's runs are grouped by their parameter values; within a group the seeds are the samples.
For every figure the group reports how many runs gave a value (a time-to figure is missing when the
threshold was not reached in the run), and over those the mean, the sample standard deviation and
the 5/50/95th percentiles (linear interpolation, :func:`numpy.percentile`), and the minimum, median and maximum
(issue 32: the time to 50 / 80 / 90 % of sensed fraction, error reduction and covered fraction, and the final
values, over the seeds).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..files.results import load_timeseries

#: the figures whose distribution over seeds a sweep reports (columns of ``sweep.csv``)
STAT_FIGURES = ("t_error_reduction_0.5", "t_error_reduction_0.8", "t_error_reduction_0.9", "t_covered_0.5",
                "t_covered_0.8", "t_covered_0.9", "error_reduction", "covered_fraction", "strandings",
                "collisions", "safety_interventions", "min_pair_distance", "agents_lost", "dropout_intervals",
                "t_sensed_0.5", "t_sensed_0.8", "t_sensed_0.9", "sensed_fraction")
PERCENTILES = (5, 50, 95)
BAND_KEYS = ("covered_fraction", "error_reduction")


def describe(values) -> dict:
    """n, mean, std (ddof = 1; None below 2 values), the 5/50/95th percentiles, min, median and max of the values
    that are not None."""
    x = np.asarray([float(v) for v in values if v is not None], dtype=np.float64)
    if len(x) == 0:
        return {"n": 0, "mean": None, "std": None, **{f"p{p}": None for p in PERCENTILES}, "min": None,
                "median": None, "max": None}
    return {"n": int(len(x)), "mean": float(x.mean()), "std": float(x.std(ddof=1)) if len(x) > 1 else None,
            **{f"p{p}": float(np.percentile(x, p)) for p in PERCENTILES}, "min": float(x.min()),
            "median": float(np.median(x)), "max": float(x.max())}


def _group_key(row: dict, param_keys: list[str]) -> str:
    return json.dumps({k: row.get(k) for k in param_keys})


def seed_statistics(rows: list[dict], param_keys: list[str]) -> list[dict]:
    """One row per (parameter values, figure): ``runs`` (finished runs in the group) and :func:`describe`.

    ``rows`` are :func:`~taichi_cov.studies.sweep.sweep_rows` rows; runs that did not finish are left out.
    """
    groups: dict[str, list[dict]] = {}
    for r in rows:
        if r["status"] in ("ok", "skipped"):
            groups.setdefault(_group_key(r, param_keys), []).append(r)
    out = []
    for key, members in groups.items():
        params = json.loads(key)
        for fig in STAT_FIGURES:
            out.append({**params, "figure": fig, "runs": len(members), **describe(r.get(fig) for r in members)})
    return out


def coverage_bands(out_dir: Path, records: list[dict]) -> list[dict]:
    """Per parameter group: the common time axis and, per curve in ``BAND_KEYS``, every seed's curve
    (rows, interpolated onto that axis) and its 5/50/95th percentiles over seeds."""
    groups: dict[str, list[dict]] = {}
    for rec in records:
        if rec["status"] in ("ok", "skipped") and (out_dir / rec["run"] / "timeseries.csv").is_file():
            groups.setdefault(json.dumps(rec["parameters"]), []).append(rec)
    bands = []
    for key, members in groups.items():
        series = [load_timeseries(out_dir / rec["run"] / "timeseries.csv") for rec in members]
        t_end = min(float(ts["t"][-1]) for ts in series)
        t = next(ts["t"] for ts in series if float(ts["t"][-1]) == t_end)
        band = {"parameters": json.loads(key), "seeds": [rec["seed"] for rec in members], "t": t}
        for name in BAND_KEYS:
            curves = np.array([np.interp(t, ts["t"], ts[name]) for ts in series])
            band[name] = {"curves": curves, **{f"p{p}": np.percentile(curves, p, axis=0) for p in PERCENTILES}}
        bands.append(band)
    return bands


def format_statistics(stats: list[dict], param_keys: list[str]) -> str:
    """A text table of :func:`seed_statistics` rows (one line per group and figure)."""
    def f(v):
        return "—" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))

    head = [*param_keys, "figure", "n/runs", "mean", "std", "p5", "p50", "p95"]
    body = [[*(f(r.get(k)) for k in param_keys), r["figure"], f"{r['n']}/{r['runs']}", f(r["mean"]), f(r["std"]),
             f(r["p5"]), f(r["p50"]), f(r["p95"])] for r in stats]
    widths = [max(len(row[c]) for row in [head] + body) for c in range(len(head))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in [head] + body)
