"""Figures from a results folder (reads only the files a run wrote)."""
from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .results import load_timeseries  # noqa: E402


def plot_coverage(run_dir: Path, ts: dict, summary: dict) -> Path:
    """E(t) and the covered fraction over time with the 50/80/90 % times marked (cf. Figs. 9–10, 15)."""
    t = ts["t"]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, constrained_layout=True)
    ax1.plot(t, ts["E"], color="tab:blue")
    ax1.set_ylabel("coverage error E(t) [m³]")
    ax1.set_yscale("log" if np.all(ts["E"] > 0) else "linear")
    ax1.grid(alpha=0.3)
    ax2.plot(t, 100 * ts["covered_fraction"], label="covered fraction (Q ≥ C*)")
    ax2.plot(t, 100 * ts["error_reduction"], label="error reduction 1 − E/E(0)")
    for thr, ls in ((0.5, ":"), (0.8, "--"), (0.9, "-.")):
        when = summary["time_to"]["error_reduction"].get(f"{thr:g}")
        if when is not None:
            ax2.axvline(when, color="gray", ls=ls, lw=1, label=f"{thr:.0%} error reduction at {when:.0f} s")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("coverage [%]")
    ax2.set_ylim(0, 100)
    ax2.grid(alpha=0.3)
    ax2.legend(loc="lower right", fontsize=8)
    fig.suptitle(f"{summary.get('scenario', '')}: coverage over time")
    out = run_dir / "coverage.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_run(run_dir: str | Path) -> list[Path]:
    """All figures for a results folder."""
    d = Path(run_dir)
    summary = json.loads((d / "summary.json").read_text())
    ts = load_timeseries(d / "timeseries.csv")
    return [plot_coverage(d, ts, summary)]
