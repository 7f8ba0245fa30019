"""Whole-step timing of the hybrid protocol: footprint kernel / controller plug-ins / other Python.

Runs each workload until every agent is airborne, then times ``--steps`` steps and splits the wall
time with the simulation's own timers (``summary()["wall_breakdown"]``: the kernel launch and its
I/O, the plug-in calls, the rest). Workloads: the built-in ``hemisphere-10`` (after its ten staggered
take-offs) and a hemisphere of R_D = 40 m with N = 10, 30, 100, 300 agents, T* = T_i = 300 s: all
N have taken off by t = T*, after which one lands as the next takes off (N or N - 1 airborne). Above
N = 13 that is beyond Theorem 4's bound, hence ``allow_unsafe``. Plain script: ``python benchmarks/step.py [--n 10,30,100,300] [--json FILE]``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _workload import machine_info  # noqa: E402

import taichi_cov  # noqa: E402
from taichi_cov.scenario import load_scenario  # noqa: E402


def team_scenario(n: int):
    """hemisphere-10's agents and protocol with N agents and T* = T_i = 300 s."""
    sc = load_scenario("hemisphere-10")
    agents = tuple(replace(sc.agents[0], position=(0.0, 0.0, 1.0)) for _ in range(n))
    battery = replace(sc.battery, t_star=300.0, lifespans=(300.0,))
    return replace(sc, name=f"hemisphere-40m-N{n}", agents=agents, battery=battery, t_final=4000.0,
                   snapshot_every=0.0)


def _breakdown(sim) -> dict:
    b = sim.summary()["wall_breakdown"]
    return {"wall": sim.wall_seconds, "kernel": b["kernel_seconds"], "plugins": b["controller_seconds"],
            "planning": b.get("planning_seconds", 0.0)}


def time_workload(sc, steps: int, arch: str) -> dict:
    """ms per step (whole, kernel, plug-ins, other) over ``steps`` steps once every agent has taken off."""
    with taichi_cov.Simulation(sc, arch=arch, allow_unsafe=True) as sim:
        n = sc.n_agents
        warm = int(math.ceil((sc.battery.t_star + 5.0) / sc.dt))  # every agent's first take-off is before T*
        sim.step(warm)
        airborne_before = sum(a.airborne for a in sim.agents)
        b0 = _breakdown(sim)
        t0 = time.perf_counter()
        sim.step(steps)
        elapsed = time.perf_counter() - t0
        b1 = _breakdown(sim)
        airborne_after = sum(a.airborne for a in sim.agents)
    d = {k: (b1[k] - b0[k]) / steps * 1e3 for k in b0}
    other = d["wall"] - d["kernel"] - d["plugins"]
    return {"scenario": sc.name, "n_agents": n, "airborne": [airborne_before, airborne_after],
            "warm_steps": warm, "steps": steps, "t_sim": sim.time,
            "ms_step": d["wall"], "ms_kernel": d["kernel"], "ms_plugins": d["plugins"], "ms_other": other,
            "ms_planning": d["planning"], "ms_bookkeeping": other - d["planning"],
            "other_over_kernel": other / d["kernel"] if d["kernel"] > 0 else math.nan,
            "step_over_kernel": d["wall"] / d["kernel"] if d["kernel"] > 0 else math.nan,
            "python_share": (d["wall"] - d["kernel"]) / d["wall"], "perf_counter_ms_step": elapsed / steps * 1e3}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--steps", type=int, default=400, help="timed steps per workload (default 400)")
    ap.add_argument("--n", default="10,30,100,300", help="team sizes for the R_D = 40 m workload")
    ap.add_argument("--no-hemisphere-10", action="store_true", help="skip the built-in hemisphere-10 workload")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    rows = []
    cases = [] if args.no_hemisphere_10 else [load_scenario("hemisphere-10")]
    cases += [team_scenario(int(n)) for n in args.n.split(",") if n.strip()]
    for sc in cases:
        steps = args.steps if sc.n_agents <= 100 else max(50, args.steps // 4)
        rows.append(time_workload(sc, steps, args.arch))
        r = rows[-1]
        print(f"{r['scenario']:>22}  N={r['n_agents']:<4} airborne {r['airborne'][0]:>3}->{r['airborne'][1]:<3} "
              f"step {r['ms_step']:7.3f} ms = kernel {r['ms_kernel']:6.3f} + plug-ins {r['ms_plugins']:6.3f} "
              f"+ other {r['ms_other']:6.3f} (planning {r['ms_planning']:6.3f})  (other/kernel {r['other_over_kernel']:.2f}, "
              f"step/kernel {r['step_over_kernel']:.2f}, Python {100 * r['python_share']:.0f} %)", flush=True)
    info = machine_info(args.arch)
    print(f"machine: {info}")
    by_n = {r["n_agents"]: r for r in rows if r["scenario"].startswith("hemisphere-40m")}
    if 10 in by_n and 100 in by_n:
        print(f"other Python N=100 / N=10: {by_n[100]['ms_other'] / by_n[10]['ms_other']:.2f}x; without waypoint "
              f"planning: {by_n[100]['ms_bookkeeping'] / by_n[10]['ms_bookkeeping']:.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": info, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
