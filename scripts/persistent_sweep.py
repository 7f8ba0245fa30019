"""The persistent-coverage sweep of docs/persistent.md: steady state against δ and against N, beside the bound.

Runs the built-in ``persistent-hemisphere`` (N = 6, δ = 0.01 1/s) with δ and N varied one at a time,
one process, sequentially (kept short for a shared 2-core machine), and writes ``sweep.json`` and two
figures into ``--out``. ``python scripts/persistent_sweep.py --out docs/figures [--t-final 900]``.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from taichi_cov.scenario.sizing import scenario_bound
from taichi_cov.scenario import load_scenario
from taichi_cov.step.simulation import Simulation

DELTAS = (0.005, 0.01, 0.02, 0.04)
TEAMS = (2, 3, 4, 6, 8)


def variant(base, rate: float, n: int):
    """``base`` with decay rate ``rate`` and ``n`` agents on a ring of radius 6 m at z = 4 m facing outwards."""
    spec = base.agents[0]
    agents = tuple(replace(spec, position=(6 * math.cos(a), 6 * math.sin(a), 4.0), yaw=a)
                   for a in (2 * math.pi * k / n for k in range(n)))
    return replace(base, agents=agents, decay_rate=rate, name=f"persistent-d{rate:g}-N{n}", snapshot_every=0.0)


def run_one(sc) -> dict:
    t0 = time.perf_counter()
    with Simulation(sc) as sim:
        res = sim.run()
    s = res.summary
    p = s["persistent"]
    b = scenario_bound(sc)
    ex = sim.series.extra
    last = max(1, int(sc.window / sc.log_every))  # samples in the trailing window
    q_bound = sc.n_agents * b.duty_cycle * b.sensing_integral / (b.decay_rate * b.volume)
    steady = p["steady_state"]["covered_fraction"]
    return {"decay_rate": sc.decay_rate, "n_agents": sc.n_agents, "n_min": b.n_min,
            "n_airborne_min": b.n_airborne_min, "held_possible": sc.n_agents >= b.n_min,
            "covered_fraction_avg": p["covered_fraction_avg"], "error_reduction_avg": p["error_reduction_avg"],
            "covered_steady": steady, "error_steady": p["steady_state"]["error_reduction"],
            "covered_max": float(np.max(sim.series.covered_fraction)),
            "q_mean_avg": float(np.mean(ex["q_mean"][-last:])), "q_mean_bound": q_bound,
            "age_mean_avg": float(np.mean(ex["age_mean"][-last:])), "age_p95_avg": float(np.mean(ex["age_p95"][-last:])),
            "age_max": p["age_max"], "full_pass_ms": p["full_pass_ms"], "ms_per_step": s["wall_breakdown"]["ms_per_step"],
            "wall_s": time.perf_counter() - t0}


def figure(rows: list, key: str, path: Path, xlabel: str, c_star: float) -> None:
    """Three panels against ``key``: covered fraction and error reduction; the mean level Q̄ beside its bound
    N duty ∫S / (δ V) and C*; the age of information. Points below the sizing bound are marked red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(rows, key=lambda r: r[key])
    x = np.array([r[key] for r in rows])
    below = np.array([not r["held_possible"] for r in rows])
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(7, 9), sharex=True, constrained_layout=True)
    cov = np.array([100 * r["covered_fraction_avg"] for r in rows])
    ax1.plot(x, cov, "o-", color="tab:green", label="covered fraction (Q ≥ C*)")
    ax1.plot(x, [100 * r["error_reduction_avg"] for r in rows], "s-", color="tab:purple", label="error reduction")
    ax1.plot(x[below], cov[below], "o", ms=11, mfc="none", mec="tab:red", mew=2,
             label="below the sizing bound N ≥ δ C* V / (duty ∫S)")
    ax1.set_ylabel("trailing mean at the end [%]")
    ax1.set_ylim(0, 100)
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8, loc="best")
    ax2.plot(x, [r["q_mean_avg"] for r in rows], "o-", color="tab:blue", label="mean level Q̄ (simulated)")
    ax2.plot(x, [r["q_mean_bound"] for r in rows], "^--", color="tab:blue", alpha=0.6,
             label="steady-state bound N duty ∫S dV / (δ V)")
    ax2.axhline(c_star, color="k", lw=1, ls=":", label=f"C* = {c_star:g} (the level to hold)")
    ax2.set_ylabel("Q̄ = ∫Q dV / V")
    ax2.set_ylim(bottom=0)
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8, loc="best")
    ax3.plot(x, [r["age_mean_avg"] for r in rows], "o-", label="age of information: mean")
    ax3.plot(x, [r["age_p95_avg"] for r in rows], "s-", label="95th percentile")
    ax3.set_ylabel("age [s] (trailing mean)")
    ax3.set_xlabel(xlabel)
    ax3.grid(alpha=0.3)
    ax3.legend(fontsize=8)
    if key == "decay_rate":
        ax3.set_xscale("log")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--t-final", type=float, default=None)
    ap.add_argument("--replot", action="store_true", help="redraw the figures from --out's persistent_sweep.json")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = load_scenario("persistent-hemisphere")
    if args.t_final:
        base = replace(base, t_final=args.t_final)
    n0, d0 = base.n_agents, base.decay_rate
    cases = [(d, n0) for d in DELTAS] + [(d0, n) for n in TEAMS if n != n0]
    rows = json.loads((out / "persistent_sweep.json").read_text())["rows"] if args.replot else []
    for d, n in ([] if args.replot else cases):
        rows.append(run_one(variant(base, d, n)))
        r = rows[-1]
        print(f"δ = {d:<6g} N = {n:<2d} bound N >= {r['n_min']:<3d} covered {100 * r['covered_fraction_avg']:5.1f} % "
              f"E red. {100 * r['error_reduction_avg']:5.1f} %  Q̄ {r['q_mean_avg']:.3f} (bound {r['q_mean_bound']:.3f})  "
              f"age mean {r['age_mean_avg']:.0f} s p95 {r['age_p95_avg']:.0f} s  [{r['wall_s']:.0f} s]", flush=True)
    if not args.replot:
        (out / "persistent_sweep.json").write_text(json.dumps({"t_final": base.t_final, "rows": rows}, indent=1))
    figure([r for r in rows if r["n_agents"] == n0], "decay_rate", out / "persistent_vs_decay.png",
           f"decay rate δ [1/s] (N = {n0})", base.c_star)
    figure([r for r in rows if r["decay_rate"] == d0], "n_agents", out / "persistent_vs_team.png",
           f"team size N (δ = {d0:g} 1/s)", base.c_star)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
