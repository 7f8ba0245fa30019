"""Peak memory of whole `taichi-cov run`s against `check_memory`'s estimate, one fresh process per size.

    python benchmarks/memory.py [--radius 40] [--spacings 1 0.5 0.33] [--t-final 2] [--json out.json]

Each size is hemisphere-10 with the given radius and spacing, run by the CLI (results written) for
``--t-final`` simulated seconds in a process of its own. The process reads its RSS after importing
the CLI and starting Taichi (the "base"), then runs; its peak RSS (``VmHWM``) minus the base is
the *increase* that :func:`taichi_cov.domain.estimate_memory`'s grid part must predict. Printed per
size: box and domain voxels, base, peak, increase, the estimate's grid part, and their ratio.
The same measurement backs tests/system/test_memory_estimate.py.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _child import RSS_PRELUDE  # noqa: E402

_CHILD = RSS_PRELUDE + r"""
from taichi_cov import cli
base = rss()
rc = cli.main(sys.argv[1:])
# VmHWM, this address space's peak: ru_maxrss would also count the parent's RSS when it was vforked
peak = next(int(ln.split()[1]) * 1024 for ln in open("/proc/self/status") if ln.startswith("VmHWM:"))
print("ROW " + json.dumps({"rc": rc, "base": base, "peak": peak}))
"""


def scenario_text(radius: float, spacing: float, base: str = "hemisphere-10", cuboid: bool = False) -> str:
    """hemisphere-10's scenario file with another radius and spacing (``cuboid``: a 2R x 2R x R box instead)."""
    from taichi_cov.scenario import builtin_path

    text = builtin_path(base).read_text()
    dom = (f'kind = "cuboid"\nsize = [{2 * radius!r}, {2 * radius!r}, {float(radius)!r}]' if cuboid
           else f"kind = \"hemisphere\"\nradius = {float(radius)!r}")
    text = re.sub(r'(?m)^kind = "hemisphere"\nradius = .*$', dom, text, count=1)
    text = re.sub(r"(?m)^spacing = .*$", f"spacing = {float(spacing)!r}", text, count=1)
    return text


def measure(radius: float, spacing: float, t_final: float = 2.0, extra=(), timeout: float = 1200.0,
            cuboid: bool = False) -> dict:
    """One CLI run in a fresh process: its base RSS, peak RSS and increase, with the estimate's parts."""
    from taichi_cov.domain import estimate_memory
    from taichi_cov.scenario import load_scenario

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "scale.toml"
        path.write_text(scenario_text(radius, spacing, cuboid=cuboid))
        sc = load_scenario(path)
        est = estimate_memory(sc)
        cmd = [sys.executable, "-c", _CHILD, "run", str(path), "--t-final", f"{t_final:g}", "--out",
               str(Path(d) / "out"), "--allow-unsafe", *extra]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=d,
                           env=dict(os.environ, MPLBACKEND="Agg"))
    rows = [ln[4:] for ln in p.stdout.splitlines() if ln.startswith("ROW ")]
    if not rows:
        raise RuntimeError(f"run failed (exit {p.returncode}): {p.stderr.strip()[-400:]}")
    row = json.loads(rows[-1])
    row.update(radius=radius, spacing=spacing, kind="cuboid" if cuboid else "hemisphere", box_voxels=est.voxels, domain_voxels=est.domain_voxels,
               estimate=est.bytes, estimate_grid=est.grid_bytes, increase=row["peak"] - row["base"])
    row["ratio"] = row["estimate_grid"] / row["increase"]
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--radius", type=float, default=40.0)
    ap.add_argument("--spacings", type=float, nargs="+", default=[1.0, 0.5, 0.33])
    ap.add_argument("--t-final", type=float, default=2.0)
    ap.add_argument("--cuboid", action="store_true", help="a 2R x 2R x R box instead of the hemisphere")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    out = []
    mib = 2 ** 20
    print(f"{'h':>6} {'box vox':>10} {'domain vox':>10} {'base':>7} {'peak':>7} {'increase':>8} {'estimate':>8} "
          f"{'ratio':>6}  (MiB)")
    for h in args.spacings:
        r = measure(args.radius, h, args.t_final, cuboid=args.cuboid)
        out.append(r)
        print(f"{h:>6g} {r['box_voxels']:>10.4g} {r['domain_voxels']:>10.4g} {r['base'] / mib:>7.0f} "
              f"{r['peak'] / mib:>7.0f} {r['increase'] / mib:>8.0f} {r['estimate_grid'] / mib:>8.0f} "
              f"{r['ratio']:>6.2f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
