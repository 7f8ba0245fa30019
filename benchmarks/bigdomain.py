"""Start-up time and memory of big domains: bytes per domain voxel and start-up seconds per million voxels.

    python benchmarks/bigdomain.py [--sizes 40:1 40:0.5 40:0.25 40:0.125] [--big] [--steps 2] [--max-memory 16GiB]

Each size ``R:h`` is hemisphere-10 with radius R and spacing h, built and stepped in a fresh process of its own
(no results written): the process reads its RSS after importing taichi-cov and starting Taichi (the "base"),
checks the start-up against ``--max-memory`` as a run does (:func:`taichi_cov.domain.check_memory` of the build),
makes the :class:`~taichi_cov.step.simulation.Simulation` (the grid, the block layout, the field filled by chunks,
the protocol's shells; README deviations 113-115) and takes ``--steps`` steps. Printed per size: box and domain
voxels, the start-up and step seconds (the taichi-cov imported is PYTHONPATH's: run it with another checkout's
path for a before/after), the peak RSS (``VmHWM``), the bytes per domain voxel of the peak over the
base, start-up seconds per million domain voxels and the estimate of the build; "(cpu)" is the process's CPU time
(all threads), which on a shared machine says more than the wall time. ``--big`` adds R_D = 45 m at
0.05 m (1.5e9 domain voxels, 2.9e9 box voxels: ~15 GiB and minutes; run it alone on the machine).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from _child import RSS_PRELUDE  # noqa: E402

_CHILD = RSS_PRELUDE + r"""
from taichi_cov.scenario import load_scenario
from taichi_cov.domain import check_memory
from taichi_cov.step.simulation import Simulation
base = rss()
sc = load_scenario(sys.argv[1])
try:
    est = check_memory(sc, float(sys.argv[2]), build_only=True)
    build = est.build_bytes
except TypeError:  # a checkout from before the streamed build (no build_only): its whole-run estimate
    est = check_memory(sc, float(sys.argv[2]))
    build = est.bytes
t0, c0 = time.perf_counter(), time.process_time()
sim = Simulation(sc, allow_unsafe=True)
t1, c1 = time.perf_counter(), time.process_time()
sim.step(int(sys.argv[3]))
t2, c2 = time.perf_counter(), time.process_time()
peak = next(int(ln.split()[1]) * 1024 for ln in open("/proc/self/status") if ln.startswith("VmHWM:"))
print("ROW " + json.dumps({"base": base, "peak": peak, "startup_s": t1 - t0, "steps_s": t2 - t1,
                           "startup_cpu_s": c1 - c0, "steps_cpu_s": c2 - c1,
                           "domain_voxels": int(sim.n_domain), "box_voxels": int(sim.grid.mask.size),
                           "stored_voxels": int(sim.field.layout.payload_size), "estimate_build": build,
                           "E": sim.E}))
"""


def _memory(text: str) -> float:
    units = {"KIB": 2 ** 10, "MIB": 2 ** 20, "GIB": 2 ** 30, "TIB": 2 ** 40, "B": 1}
    t = text.strip().upper()
    for u, f in units.items():
        if t.endswith(u):
            return float(t[: -len(u)]) * f
    return float(t)


def measure(radius: float, spacing: float, steps: int = 2, max_memory: float = 16 * 2 ** 30,
            timeout: float = 1800.0) -> dict:
    """One start-up and ``steps`` steps in a fresh process: times, base and peak RSS, the per-voxel figures."""
    from memory import scenario_text  # benchmarks/memory.py: hemisphere-10 with another radius and spacing

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "big.toml"
        path.write_text(scenario_text(radius, spacing))
        p = subprocess.run([sys.executable, "-c", _CHILD, str(path), repr(float(max_memory)), str(int(steps))],
                           capture_output=True, text=True, timeout=timeout, cwd=d)
    rows = [ln[4:] for ln in p.stdout.splitlines() if ln.startswith("ROW ")]
    if not rows:
        raise RuntimeError(f"R = {radius}, h = {spacing}: failed (exit {p.returncode}): {p.stderr.strip()[-600:]}")
    row = json.loads(rows[-1])
    row.update(radius=radius, spacing=spacing, increase=row["peak"] - row["base"])
    row["bytes_per_domain_voxel"] = row["increase"] / row["domain_voxels"]
    row["startup_s_per_mvoxel"] = row["startup_s"] / (row["domain_voxels"] / 1e6)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="*", default=["40:1", "40:0.5", "40:0.25", "40:0.125"],
                    help="R:h pairs (radius and spacing, metres)")
    ap.add_argument("--big", action="store_true", help="add R_D = 45 m at 0.05 m (1.5e9 domain voxels)")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--max-memory", type=_memory, default=16 * 2 ** 30)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    sizes = [tuple(float(v) for v in s.split(":")) for s in args.sizes] + ([(45.0, 0.05)] if args.big else [])
    gib, out = 2 ** 30, []
    print(f"{'R':>4} {'h':>6} {'box vox':>9} {'domain':>9} {'start s':>8} {'(cpu)':>7} {'steps s':>8} {'(cpu)':>7} "
          f"{'peak GiB':>8} {'est GiB':>7} {'B/voxel':>7} {'s/Mvox':>7}", flush=True)
    for r, h in sizes:
        row = measure(r, h, args.steps, args.max_memory)
        out.append(row)
        print(f"{r:>4g} {h:>6g} {row['box_voxels']:>9.3g} {row['domain_voxels']:>9.3g} {row['startup_s']:>8.1f} "
              f"{row['startup_cpu_s']:>7.1f} {row['steps_s']:>8.2f} {row['steps_cpu_s']:>7.2f} {row['peak'] / gib:>8.2f} {row['estimate_build'] / gib:>7.2f} "
              f"{row['bytes_per_domain_voxel']:>7.1f} {row['startup_s_per_mvoxel']:>7.3f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
