"""Scaling of the footprint step: domain volume, number of agents, memory per voxel.

    python benchmarks/scaling.py [--arch cpu] [--threads N] [--dtype f32] [--json out.json]

* step time vs domain volume: hemispheres whose volume doubles from one radius to the next, the
  same 10 agents (same footprints) in each; the step must not grow with the domain (< 10 % per
  doubling), since E(t) is kept incrementally and no per-step pass touches the whole field;
* step time vs N: 1, 3, 10, 30 agents on rings in a 40 m hemisphere;
* memory: bytes of the domain blocks' payload per domain voxel, plus the block table (an int32 per
  4³ block of the bounding box) and block coordinates, and the largest domain that fits 16 GiB, next
  to the 2^31-entry limit of one Taichi field (the payload).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

GIB16 = 16 * 2 ** 30


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--dtype", default="f32")
    ap.add_argument("--steps", type=int, default=50, help="steps per timing burst")
    ap.add_argument("--rounds", type=int, default=9, help="interleaved bursts per case (best is kept)")
    ap.add_argument("--radii", type=float, nargs="+", default=[40.0 * 2 ** (k / 3) for k in range(4)])
    ap.add_argument("--agents", type=int, nargs="+", default=[1, 3, 10, 30])
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from taichi_cov import kernels as K
    from taichi_cov.arch import init_taichi

    import _workload as W

    arch = init_taichi(args.arch, args.threads)
    info = W.machine_info(arch)
    c_star = 10.0
    print(f"arch {arch}, CPU {info['cpu']}, {info['cpu_threads']} Taichi threads ({info['os_cpus']} CPUs), "
          f"taichi {info['taichi']}, {args.dtype}")
    res = {**info, "dtype": args.dtype, "volume": [], "agents": [], "memory": []}

    # --- step time vs domain volume (fixed agents and footprints)
    p10 = W.ring_params(10)
    act = np.ones(10, bool)
    nb = W.neighbours(p10, act)
    print("\nstep time vs domain volume (10 agents, same footprints)")
    print(f"{'radius m':>9s} {'domain vox':>11s} {'grid cells':>11s} {'ms/step':>9s} {'foot vox':>9s} {'change':>8s}")
    fields = {rad: W.make_field(W.hemisphere_grid(rad), c_star, p10, dtype=args.dtype) for rad in args.radii}
    times, outs = W.time_many([(f, p10, act, nb) for f in fields.values()], args.steps, args.rounds)
    prev = None
    for rad, t, out in zip(args.radii, times, outs):
        grid = fields[rad].grid
        foot = int(out["n_footprint"].sum())
        change = None if prev is None else t / prev - 1
        prev = t
        print(f"{rad:9.1f} {grid.n_domain:11d} {math.prod(grid.shape):11d} {1e3 * t:9.3f} {foot:9d} "
              f"{'' if change is None else f'{100 * change:+7.1f}%':>8s}")
        res["volume"].append({"radius_m": rad, "domain_voxels": grid.n_domain, "grid_cells": math.prod(grid.shape),
                              "step_ms": 1e3 * t, "footprint_voxels": foot,
                              "change_vs_previous": change})
    ch = [abs(r["change_vs_previous"]) for r in res["volume"] if r["change_vs_previous"] is not None]
    if ch:
        print(f"largest change per doubling of volume: {100 * max(ch):.1f}% (target < 10%)")

    # --- step time vs number of agents
    print("\nstep time vs number of agents (40 m hemisphere, 1 m grid)")
    print(f"{'agents':>7s} {'ms/step':>9s} {'foot vox':>9s} {'Mvox/s':>8s} {'us/agent':>9s}")
    grid = W.hemisphere_grid(40.0)
    cases = []
    for n in args.agents:
        p = W.ring_params(n)
        a = np.ones(n, bool)
        cases.append((W.make_field(grid, c_star, p, dtype=args.dtype), p, a, W.neighbours(p, a)))
    times, outs = W.time_many(cases, args.steps, args.rounds)
    for n, t, out in zip(args.agents, times, outs):
        foot = int(out["n_footprint"].sum())
        print(f"{n:7d} {1e3 * t:9.3f} {foot:9d} {foot / t / 1e6:8.2f} {1e6 * t / n:9.1f}")
        res["agents"].append({"n_agents": n, "step_ms": 1e3 * t, "footprint_voxels": foot,
                              "voxels_per_s": foot / t, "us_per_agent": 1e6 * t / n})

    # --- memory per domain voxel
    print("\nmemory (Q only, no mask: the sign bit marks domain voxels)")
    print(f"{'radius m':>9s} {'domain vox':>11s} {'leaf B/vox':>10s} {'+tbl B/vox':>10s} {'total B/vox':>11s}")
    for rad, field in fields.items():
        nd = field.grid.n_domain
        ptr = field.layout.table_bytes()  # the block table and coordinates ("pointer_table" in the JSON, as before)
        leaf = field.memory_bytes() - ptr
        print(f"{rad:9.1f} {nd:11d} {leaf / nd:10.3f} {ptr / nd:10.3f} {(leaf + ptr) / nd:11.3f}")
        res["memory"].append({"radius_m": rad, "domain_voxels": nd, "leaf_bytes": leaf, "pointer_table_bytes": ptr,
                              "leaf_bytes_per_domain_voxel": leaf / nd,
                              "total_bytes_per_domain_voxel": (leaf + ptr) / nd})
    last = res["memory"][-1]
    per = last["total_bytes_per_domain_voxel"]
    fit = GIB16 / per
    # a hemisphere of radius r voxels has (2/3)π r³ domain voxels: its payload (~ the domain) must stay < 2^31
    r_lim = (K.INDEX_LIMIT / (2 / 3 * math.pi)) ** (1 / 3)
    hemi_lim = 2 / 3 * math.pi * r_lim ** 3
    r_fit = (fit / (2 / 3 * math.pi)) ** (1 / 3)
    print(f"16 GiB holds {fit:.3g} domain voxels at {per:.2f} B/voxel (a hemisphere of radius {r_fit:.0f} voxels);")
    print(f"one Taichi field is limited to 2^31 entries: a hemisphere up to radius {r_lim:.0f} voxels "
          f"({hemi_lim:.3g} domain voxels, {hemi_lim * per / 2 ** 30:.1f} GiB); larger grids are refused")
    res["largest_domain_16GiB_voxels"] = fit
    res["largest_hemisphere_16GiB_radius_voxels"] = r_fit
    res["index_limit_cells"] = K.INDEX_LIMIT
    res["largest_hemisphere_one_field_radius_voxels"] = r_lim
    res["largest_hemisphere_one_field_voxels"] = hemi_lim
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
