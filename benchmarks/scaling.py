"""Scaling of whole runs with the protocol: domain radius and grid spacing.

    python benchmarks/scaling.py [--code DIR ...] [--radii 40 80 160 320] [--spacings 1 0.5 0.25 0.125]
                                 [--t-final 120] [--max-memory 2GiB] [--json out.json]

Each point is a run of hemisphere-10's team (its schedule, hybrid protocol, ``allow_unsafe`` for
Theorem 4's bound) from t = 0 for ``--t-final`` simulated seconds, in a fresh process of its own:
ms per step split into the footprint kernel, waypoint planning and the rest, peak RSS, start-up
seconds (build + the compiling first step), and one checkpoint's size and write time. Points are
R_D in ``--radii`` at 1 m and R_D = 40 m at each of ``--spacings``.

``--code DIR`` (repeatable) runs every point under the checkout DIR (``PYTHONPATH=DIR``, from /tmp),
one code after the other per point, so before and after are interleaved on the same machine. The
measurement itself is ``taichi_cov/studies/wholerun.py`` of *this* checkout, loaded by path.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
WHOLERUN = HERE / "taichi_cov" / "studies" / "wholerun.py"

_CHILD = """
import importlib.util, json, sys
spec = importlib.util.spec_from_file_location("wholerun", sys.argv[1])
m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)
a = json.loads(sys.argv[2])
print("ROW " + json.dumps(m.measure_run(**a)))
"""


def run_point(code: str, radius: float, spacing: float, t_final: float, max_memory, timeout: float) -> dict:
    env = dict(os.environ, PYTHONPATH=code)
    args = {"base": "hemisphere-10", "radius": radius, "spacing": spacing, "t_final": t_final,
            "allow_unsafe": True, "max_memory": max_memory}
    try:
        p = subprocess.run([sys.executable, "-c", _CHILD, str(WHOLERUN), json.dumps(args)], cwd="/tmp", env=env,
                           capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"radius": radius, "spacing": spacing, "error": f"timed out after {timeout:g} s"}
    rows = [ln[4:] for ln in p.stdout.splitlines() if ln.startswith("ROW ")]
    if p.returncode != 0 or not rows:
        last = (p.stderr.strip().splitlines() or ["?"])[-1]
        return {"radius": radius, "spacing": spacing, "error": f"exit {p.returncode}: {last[:200]}"}
    return json.loads(rows[-1])


def _size(s: str) -> float:
    units = {"k": 2 ** 10, "m": 2 ** 20, "g": 2 ** 30}
    s = s.strip().lower().removesuffix("ib").removesuffix("b")
    return float(s[:-1]) * units[s[-1]] if s[-1] in units else float(s)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--code", action="append", default=None, help="checkout to measure (repeatable)")
    ap.add_argument("--radii", type=float, nargs="*", default=[40.0, 80.0, 160.0, 320.0])
    ap.add_argument("--spacings", type=float, nargs="*", default=[1.0, 0.5, 0.25, 0.125])
    ap.add_argument("--t-final", type=float, default=120.0)
    ap.add_argument("--max-memory", type=_size, default=None, help="refuse points above this estimate")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per point")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    codes = args.code or [str(HERE)]
    points = [(r, 1.0) for r in args.radii] + [(40.0, h) for h in args.spacings if (40.0, h) not in
                                              [(r, 1.0) for r in args.radii]]
    out = []
    print(f"{'code':<24} {'R_D':>5} {'h':>6} {'domain vox':>11} {'ms/step':>8} {'kernel':>7} {'plan':>7} "
          f"{'other':>7} {'ms/plan':>8} {'peak RSS':>9} {'start s':>7} {'ckpt MB':>8} {'ckpt s':>6}")
    for r, h in points:
        for code in codes:
            row = {"code": code, **run_point(code, r, h, args.t_final, args.max_memory, args.timeout)}
            out.append(row)
            name = Path(code).name[-24:]
            if "error" in row:
                print(f"{name:<24} {r:>5g} {h:>6g}  {row['error']}", flush=True)
                continue
            print(f"{name:<24} {r:>5g} {h:>6g} {row['domain_voxels']:>11.4g} {row['step_ms']:>8.2f} "
                  f"{row['kernel_ms']:>7.2f} {row['planning_ms']:>7.2f} {row['other_ms']:>7.2f} "
                  f"{row['ms_per_plan']:>8.2f} {row['peak_rss'] / 2 ** 20:>7.0f}Mi {row['startup_s']:>7.1f} "
                  f"{row.get('checkpoint_bytes', 0) / 1e6:>8.2f} {row.get('checkpoint_s', 0):>6.2f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
