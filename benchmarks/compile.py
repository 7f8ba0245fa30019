"""Compile cost of a new layout in a running process (issue 33, item 2): seconds before the first step.

For each spacing of one scenario, in one process and in order, it builds a :class:`Simulation`, runs its first
step and closes it, and prints the seconds from ``Simulation(...)`` to the end of that step, the domain voxels,
the kernels Taichi compiled for it (the footprint field's kernel cache) and the field's capacity class. The
first layout pays the compile (or Taichi's offline cache serves it, in a second process); the layouts after
it should not (deviation 110). The median and the largest of the layouts after the first are the figures; the
seconds the controller registry spends reading the plug-ins' entry points (every lookup reads them: no compile) are
printed apart.

    python benchmarks/compile.py [--scenario demo] [--spacings 1 0.95 0.9 0.85 0.8 0.75 0.7] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time


def compiled_kernels() -> int:
    """Kernels Taichi compiled so far in this process for coverage fields and their planning sums."""
    try:
        from taichi_cov.kernels import compiled_kernel_count
    except ImportError:  # a checkout before issue 33: count the kernel caches here
        from taichi_cov.kernels.footprint import CoverageField
        from taichi_cov.kernels.planning import ShellCubeSums

        return sum(len(getattr(v, "_primal").compiled_kernels) for c in (CoverageField, ShellCubeSums)
                   for k in dir(c) for v in [getattr(c, k, None)] if hasattr(v, "_primal"))
    return compiled_kernel_count()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--spacings", type=float, nargs="+", default=[1.0, 0.95, 0.9, 0.85, 0.8, 0.75, 0.7])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--steps", type=int, default=1, help="steps timed after construction")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    t_import = time.perf_counter()
    from taichi_cov import Simulation, load_scenario
    from taichi_cov.step.arch import init_taichi

    init_taichi(args.arch, None)
    t_import = time.perf_counter() - t_import
    from taichi_cov.control import registry

    reads = [0.0]  # seconds in the plug-ins' entry-point reads (no compile: printed apart)
    plain = registry.entry_points

    def timed_entry_points(*a, **kw):
        t = time.perf_counter()
        try:
            return plain(*a, **kw)
        finally:
            reads[0] += time.perf_counter() - t

    registry.entry_points = timed_entry_points
    base = load_scenario(args.scenario)
    print(f"scenario {base.name}, arch {args.arch}; import and ti.init {t_import:.2f} s")
    print(f"{'spacing':>8s} {'voxels':>9s} {'to 1st step s':>13s} {'build s':>8s} {'entry pts s':>11s} {'kernels':>8s} "
          "class")
    rows = []
    for h in args.spacings:
        sc = base.with_overrides(spacing=(h, h, h))
        k0 = compiled_kernels()
        reads[0] = 0.0
        t0 = time.perf_counter()
        sim = Simulation(sc)
        t1 = time.perf_counter()
        sim.step(args.steps)
        t2 = time.perf_counter()
        cls = getattr(sim.field, "capacity_class", None)
        row = {"spacing": h, "voxels": int(sim.grid.n_domain), "seconds_to_first_step": t2 - t0,
               "build_seconds": t1 - t0, "entry_point_seconds": reads[0], "kernels_compiled": compiled_kernels() - k0,
               "capacity_class": None if cls is None else list(cls)}
        rows.append(row)
        print(f"{h:8.3g} {row['voxels']:9d} {row['seconds_to_first_step']:13.3f} {row['build_seconds']:8.3f} "
              f"{reads[0]:11.3f} {row['kernels_compiled']:8d} {'' if cls is None else cls}")
        sim.close()
    later = [r["seconds_to_first_step"] for r in rows[1:]]
    if later:
        print(f"first layout {rows[0]['seconds_to_first_step']:.3f} s; the {len(later)} after it: median "
              f"{statistics.median(later):.3f} s, largest {max(later):.3f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"scenario": base.name, "arch": args.arch, "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
