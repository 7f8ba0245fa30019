"""Footprint-kernel throughput at the machine's limit (issue 35): M voxel updates/s of the whole step.

Work = one footprint step (Q update, ΔE, Δcovered, Δsensed, the a_ik integrands, the epilogue) for all agents
of a scenario at their initial poses (hemisphere-10: all ten airborne), at 1 m, 0.5 m and 0.25 m. A voxel
update is one footprint voxel (S_i > 0) of one agent. For each spacing it prints

* ours: M voxel updates/s, bytes and flops per update as the kernel does them (bytes: Q read and written, 8 B,
  plus the footprint list's 8 B written and read back for the voxels of chunks that are not solo; the row's
  early touch of its Q words reads the same cache lines, no more bytes; flops: the
  voxel path's arithmetic, counted from the code: ``FLOPS_PER_UPDATE``), and the fractions of the RAM bandwidth
  and f32 peak those rates use (``--bandwidth``, ``--peak``: the issue's measured roofline by default);
* numba (when ``numba`` is installed: ``pip install taichi-cov[bench]``): a plain Numba kernel of the same
  outputs (``_numba_footprint.py``), timed interleaved with ours in the same process (the machine is noisy).

    python benchmarks/footprint.py [--scenario hemisphere-10] [--spacings 1 0.5 0.25] [--threads N] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

#: flops of one footprint voxel's path in ``CoverageField._chunk_integrals`` (f32 unless noted), counted from the
#: code as it now runs (issue 35, deviations 128-129). Per lane of the vectorised geometry loop (about 1.15 lanes an
#: update: the analytic row bounds are one voxel wider each side and rows are padded to groups of 8): offsets, r²,
#: d·x̂, sphere/cone tests 12; rsqrt (sqrt + div) and the cosine 4; the 8-term arccos (Estrin) with its sqrt 20;
#: c1/c2 and S with its division 14; ∂S factors, sin² φ test, rsqrt, c/r 12; the augmented weight: shell test 6
#: and 3 a neighbour ball (hemisphere-10: about three balls meet a row) 9. Per update in the scalar Q pass: h', h''
#: and the e/ê/a0 sums 16; the four row sums 8; S dt, the Q update and the exact ΔE (f64 cubes), Δcovered,
#: Δsensed 20; block-table index 6; the row's f64 epilogue amortised ~3. The per-agent trigonometry (now in the
#: kernel's prologue) is ~0 a voxel.
FLOPS_PER_UPDATE = 140


def _timed(fn, steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="hemisphere-10")
    ap.add_argument("--spacings", type=float, nargs="+", default=[1.0, 0.5, 0.25])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="Taichi CPU threads (default: all cores)")
    ap.add_argument("--rounds", type=int, default=7, help="interleaved rounds; the best of each side is kept")
    ap.add_argument("--updates", type=float, default=3e6, help="voxel updates per timed burst")
    ap.add_argument("--bandwidth", type=float, default=18.8, help="measured RAM bandwidth [GB/s]")
    ap.add_argument("--peak", type=float, default=86.7, help="f32 peak [GFLOP/s]")
    ap.add_argument("--no-numba", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from taichi_cov import load_scenario
    from taichi_cov.step.arch import init_taichi
    from taichi_cov.domain import build_domain

    import _workload as W

    arch = init_taichi(args.arch, args.threads)
    nbf = None
    if not args.no_numba:
        try:
            import _numba_footprint as nbf
        except ImportError:
            nbf = None
    sc = load_scenario(args.scenario)
    domain = build_domain(sc)
    p = W.params_from_specs(sc.agents)
    n = len(p)
    active = np.ones(n, bool)
    nbrs = W.neighbours(p, active)
    info = W.machine_info(arch)
    print(f"scenario {sc.name}, {n} agents airborne, f32, arch {arch}, CPU {info['cpu']}, {info['cpu_threads']} "
          f"Taichi threads ({info['os_cpus']} CPUs), taichi {info['taichi']}; roofline {args.bandwidth} GB/s, "
          f"{args.peak} GFLOP/s f32")
    print(f"{'spacing':>8s} {'updates':>9s} {'ours M/s':>9s} {'B/upd':>6s} {'flop/upd':>8s} {'%BW':>6s} {'%peak':>6s} "
          f"{'numba M/s':>9s} {'ours/numba':>10s}")
    rows = []
    for h in args.spacings:
        grid = domain.make_grid(h)
        dt = 1e-6  # tiny, so every step does the same work
        field = W.make_field(grid, sc.c_star, p, dtype="f32")
        Q0 = field.to_numpy()
        out = field.footprint_step(p, active, nbrs, dt)  # compile
        foot = int(out["n_footprint"].sum())
        nc = int(field.counts.to_numpy()[0])
        ch = field.chunks.to_numpy()[:nc]
        listed = int(ch[:, 3].sum())
        bytes_per = 8.0 + 16.0 * listed / max(foot, 1)
        steps = max(3, int(args.updates / max(foot, 1)))
        anchor = None
        if nbf is not None:
            anchor = nbf.NumbaFootprint(grid, Q0, sc.c_star, p, active, nbrs)
            res = anchor.step(dt)  # compile
            assert int(res[:, 8].sum()) == foot, (int(res[:, 8].sum()), foot)
        t_ours = t_nb = math.inf
        for _ in range(args.rounds):
            t_ours = min(t_ours, _timed(lambda: field.footprint_step(p, active, nbrs, dt), steps))
            if anchor is not None:
                t_nb = min(t_nb, _timed(lambda: anchor.step(dt), steps))
        rate = foot / t_ours
        row = {"spacing": h, "updates_per_step": foot, "listed_updates": listed, "ours_updates_per_s": rate,
               "bytes_per_update": bytes_per, "flops_per_update": FLOPS_PER_UPDATE,
               "bandwidth_fraction": rate * bytes_per / (args.bandwidth * 1e9),
               "peak_fraction": rate * FLOPS_PER_UPDATE / (args.peak * 1e9),
               "numba_updates_per_s": foot / t_nb if anchor is not None else None}
        rows.append(row)
        nb_txt = f"{row['numba_updates_per_s'] / 1e6:9.1f} {t_nb / t_ours:10.2f}" if anchor is not None else \
            f"{'-':>9s} {'-':>10s}"
        print(f"{h:8.3g} {foot:9d} {rate / 1e6:9.1f} {bytes_per:6.1f} {FLOPS_PER_UPDATE:8d} "
              f"{100 * row['bandwidth_fraction']:5.1f}% {100 * row['peak_fraction']:5.1f}% {nb_txt}")
        field.close()
    if nbf is None and not args.no_numba:
        print("numba not installed: no anchor (pip install taichi-cov[bench])")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"scenario": sc.name, **info, "n_agents": n, "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
