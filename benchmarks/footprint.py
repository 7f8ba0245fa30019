"""Footprint-step throughput: the Taichi kernel against the NumPy reference on the same work.

Work = one footprint step for every agent of a scenario (Q update + ê_i + a_i0..a_i5). Both
sides evaluate the same voxels (each agent's tight footprint box) and we count footprint
voxels as the voxels with S_i > 0 summed over agents. Prints a table and writes JSON.

    python benchmarks/footprint.py [--scenario hemisphere-10] [--arch cpu] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="hemisphere-10")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--ref-steps", type=int, default=5)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from taichi_cov import kernels as K
    from taichi_cov import load_scenario
    from taichi_cov import reference as ref
    from taichi_cov.simulation import Simulation

    sc = load_scenario(args.scenario)
    sim = Simulation(sc, arch=args.arch)
    rng = np.random.default_rng(0)
    grid, field = sim.grid, sim.field
    Q0 = np.where(grid.mask, rng.uniform(0, sc.c_star, grid.shape), 0.0)
    field.load(Q0)
    n = sc.n_agents
    p = sim._params.copy()
    p[:, :3] = sim.pos
    p[:, K.P_YAW] = sim.yaw
    p[:, K.P_INNER], p[:, K.P_OUTER] = -1.0, 1e30
    active = np.ones(n, bool)
    nbrs = sim._neighbours()
    dt = 1e-6  # keeps Q essentially unchanged so every repetition does the same work

    field.footprint_step(p, active, nbrs, dt)  # compile
    t0 = time.perf_counter()
    for _ in range(args.steps):
        out = field.footprint_step(p, active, nbrs, dt)
    t_ti = (time.perf_counter() - t0) / args.steps
    foot = int(out[:, K.O_NFOOT].sum())

    # NumPy reference on the same boxes
    lo, dims = K.footprint_boxes(grid, p, active)
    centres = grid.centres()
    Q = field.to_numpy()
    boxes = []
    for i in range(n):
        sl = tuple(slice(lo[i, d], lo[i, d] + dims[i, d]) for d in range(3))
        m = grid.mask[sl]
        boxes.append((sl, centres[sl][m], m))
    t0 = time.perf_counter()
    for _ in range(args.ref_steps):
        foot_ref = 0
        for i in range(n):
            sl, pts, m = boxes[i]
            qv = Q[sl][m]
            w = ref.augmentation_weight(pts, i, p[:, :3], p[:, K.P_R], p[:, K.P_BODY], (-1.0, 1e30))
            pose = ref.Pose(p[i, :3], p[i, K.P_YAW])
            sensor = ref.Sensor(p[i, K.P_R], p[i, K.P_ALPHA], p[i, K.P_MU])
            r = ref.footprint_integrals(pts, qv, w, pose, sensor, sc.c_star, grid.voxel_volume)
            S = ref.sensing(pts, pose, sensor)
            Q[sl][m] = qv + S * dt
            foot_ref += r["footprint_voxels"]
    t_np = (time.perf_counter() - t0) / args.ref_steps

    import taichi as ti

    res = {
        "scenario": sc.name, "arch": sim.arch, "n_agents": n, "cpu": platform.processor() or platform.machine(),
        "threads": os.cpu_count(), "taichi": ".".join(map(str, ti.__version__)),
        "footprint_voxels_per_step": foot, "footprint_voxels_per_step_numpy": foot_ref,
        "taichi_step_ms": 1e3 * t_ti, "numpy_step_ms": 1e3 * t_np,
        "taichi_voxels_per_s": foot / t_ti, "numpy_voxels_per_s": foot_ref / t_np,
        "ratio": t_np / t_ti,
    }
    print(f"scenario {res['scenario']}, {n} agents, arch {res['arch']}, {res['threads']} CPU threads, "
          f"taichi {res['taichi']}")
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
