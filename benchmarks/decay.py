"""Step time with information decay: R_D = 40 m and 80 m, δ = 0 and δ > 0 (issue 16).

The lazy decay touches only the voxels agents sense, so a step should cost the same for both domains
and with or without decay. Workload: ``benchmarks/step.py``'s hemisphere of radius R_D with N = 10
agents (T* = T_i = 300 s, timed once all have taken off), logging switched off during the timed
steps; the full pass a decaying run makes at each log (E, covered count, ages: it grows with the
domain) is timed on its own. ``python benchmarks/decay.py [--steps 400] [--rate 0.01] [--json FILE]``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _workload import machine_info  # noqa: E402
from step import team_scenario, time_workload  # noqa: E402

import taichi_cov  # noqa: E402


def workload(radius: float, rate: float, n: int = 10):
    sc = team_scenario(n)
    return replace(sc, name=f"hemisphere-{radius:g}m-N{n}-d{rate:g}", domain=replace(sc.domain, radius=radius),
                   decay_rate=rate, log_every=1e6)


def full_pass_ms(sc, arch: str, repeats: int = 5) -> float:
    """Mean wall time of one full pass (E, covered, Σ Q, ages) on this scenario's field after a few steps."""
    with taichi_cov.Simulation(sc, arch=arch, allow_unsafe=True) as sim:
        sim.step(50)
        sim._full_pass()
        t0 = time.perf_counter()
        for _ in range(repeats):
            sim._full_pass()
        return (time.perf_counter() - t0) / repeats * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--rate", type=float, default=0.01)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    rows = []
    for radius in (40.0, 80.0):
        for rate in (0.0, args.rate):
            sc = workload(radius, rate)
            r = time_workload(sc, args.steps, args.arch)
            r.update(radius=radius, decay_rate=rate, full_pass_ms=full_pass_ms(sc, args.arch) if rate else None)
            rows.append(r)
            print(f"R_D = {radius:4.0f} m  δ = {rate:<5g} step {r['ms_step']:7.3f} ms (kernel {r['ms_kernel']:6.3f}, "
                  f"plug-ins {r['ms_plugins']:6.3f}, other {r['ms_other']:6.3f})"
                  + (f"  full pass at a log {r['full_pass_ms']:.2f} ms" if rate else ""), flush=True)
    by = {(r["radius"], r["decay_rate"]): r for r in rows}
    d = args.rate
    for key in ("ms_step", "ms_kernel"):
        print(f"{key}: δ>0 80 m / 40 m = {by[80.0, d][key] / by[40.0, d][key]:.3f};  δ>0 / δ=0 at 40 m = "
              f"{by[40.0, d][key] / by[40.0, 0.0][key]:.3f}, at 80 m = {by[80.0, d][key] / by[80.0, 0.0][key]:.3f}")
    info = machine_info(args.arch)
    print(f"machine: {info}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": info, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
