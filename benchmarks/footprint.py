"""Footprint-step throughput: the Taichi kernel against the NumPy reference on the same work.

Work = one footprint step for every agent of a scenario (Q update + ê_i + a_i0..a_i5), agents at
the scenario's initial poses (params built directly, not through Simulation, so the workload
stays fixed). Both sides evaluate the same voxels (each agent's tight footprint box) and we count
footprint voxels as the voxels with S_i > 0 summed over agents. Prints a table, optionally JSON.

    python benchmarks/footprint.py [--scenario hemisphere-10] [--arch cpu] [--threads N] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="hemisphere-10")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="Taichi CPU threads (default: all cores)")
    ap.add_argument("--dtype", default=None, help="f32 or f64 (default: the scenario's)")
    ap.add_argument("--steps", type=int, default=100, help="Taichi steps per round")
    ap.add_argument("--ref-steps", type=int, default=7, help="rounds (one NumPy step each)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from taichi_cov import kernels as K
    from taichi_cov import load_scenario
    from taichi_cov.step.arch import init_taichi
    from taichi_cov.domain import build_grid

    import _workload as W

    arch = init_taichi(args.arch, args.threads)
    sc = load_scenario(args.scenario)
    grid = build_grid(sc)
    p = W.params_from_specs(sc.agents)
    n = len(p)
    active = np.ones(n, bool)
    nbrs = W.neighbours(p, active)
    dtype = args.dtype or sc.dtype
    field = W.make_field(grid, sc.c_star, p, dtype=dtype)
    Q0 = field.to_numpy()
    # interleaved: each round one burst of Taichi steps and one NumPy step; the best of each is kept,
    # so the ratio compares the two under the same machine load
    t_ti = t_np = float("inf")
    for _ in range(args.ref_steps):
        t, out = W.time_taichi(field, p, active, nbrs, args.steps, repeats=1)
        t_ti = min(t_ti, t)
        t, foot_ref = W.time_numpy(grid, Q0, p, active, sc.c_star, 1)
        t_np = min(t_np, t)
    foot = int(out["n_footprint"].sum())

    res = {
        "scenario": sc.name, **W.machine_info(arch), "n_agents": n, "dtype": dtype,
        "domain_voxels": grid.n_domain, "grid_shape": list(grid.shape),
        "footprint_voxels_per_step": foot, "footprint_voxels_per_step_numpy": foot_ref,
        "taichi_step_ms": 1e3 * t_ti, "numpy_step_ms": 1e3 * t_np,
        "taichi_voxels_per_s": foot / t_ti, "numpy_voxels_per_s": foot_ref / t_np,
        "ratio": t_np / t_ti,
    }
    print(f"scenario {res['scenario']}, {n} agents, {dtype}, arch {arch}, CPU {res['cpu']}, "
          f"{res['cpu_threads']} Taichi threads ({res['os_cpus']} CPUs), taichi {res['taichi']}")
    print(f"footprint voxels per step (S > 0): {foot} (NumPy: {foot_ref})")
    print(f"{'':10s} {'ms/step':>10s} {'Mvox/s':>10s}")
    print(f"{'taichi':10s} {res['taichi_step_ms']:10.3f} {res['taichi_voxels_per_s'] / 1e6:10.2f}")
    print(f"{'numpy':10s} {res['numpy_step_ms']:10.3f} {res['numpy_voxels_per_s'] / 1e6:10.2f}")
    print(f"ratio (numpy / taichi time): {res['ratio']:.1f}x")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
