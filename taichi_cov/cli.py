"""The ``taichi-cov`` command line: a thin layer over the Python API."""
from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path

from .errors import TaichiCovError


def _positive_float(name: str):
    def conv(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {s!r}: must be a number > 0") from None
        if not v > 0 or v != v or v == float("inf"):
            raise argparse.ArgumentTypeError(f"{name} = {s!r}: must be a finite number > 0")
        return v
    return conv


def _seed(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seed = {s!r}: must be an integer >= 0") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"--seed = {s!r}: must be an integer >= 0")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="taichi-cov", description=__doc__)
    p.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scenario and write a results folder")
    r.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    r.add_argument("--out", default=None, help="results folder (default: runs/<scenario>)")
    r.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "vulkan", "auto"])
    r.add_argument("--t-final", type=_positive_float("--t-final"), default=None, help="simulated seconds")
    r.add_argument("--seed", type=_seed, default=None)
    r.add_argument("--threads", type=int, default=None, help="CPU threads for Taichi")
    r.add_argument("--force", action="store_true", help="overwrite a non-empty --out folder")
    r.add_argument("--no-plots", action="store_true")
    r.add_argument("--no-progress", action="store_true")

    sub.add_parser("scenarios", help="list the built-in scenarios")
    sub.add_parser("controllers", help="list installed controllers (entry points)")

    pl = sub.add_parser("plot", help="(re)draw the figures of a results folder")
    pl.add_argument("run_dir")

    ex = sub.add_parser("export-domain", help="write a scenario's domain as a mesh file (STL/OBJ/PLY)")
    ex.add_argument("scenario")
    ex.add_argument("path")
    ex.add_argument("--force", action="store_true")
    return p


def _cmd_run(args) -> int:
    from .results import prepare_out_dir
    from .scenario import load_scenario

    sc = load_scenario(args.scenario)
    changes = {}
    if args.t_final is not None:
        changes["t_final"] = args.t_final
    if args.seed is not None:
        changes["seed"] = args.seed
    if changes:
        sc = sc.with_overrides(**changes)
    out = Path(args.out or Path("runs") / sc.name)
    prepare_out_dir(out, args.force)  # refuse before any work starts
    from .simulation import Simulation

    sim = Simulation(sc, arch=args.arch, threads=args.threads)
    print(f"taichi-cov: {sc.name}: {sc.n_agents} agents, {sim.n_domain} domain voxels {sim.grid.shape}, "
          f"arch = {sim.arch}", file=sys.stderr)
    progress = None
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=round(sc.t_final, 3), unit="sim s", file=sys.stderr, dynamic_ncols=True,
                   bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}{postfix}]")

        def progress(s) -> None:
            bar.n = round(s.time, 3)
            sps = s.steps / s.wall_seconds if s.wall_seconds > 0 else 0.0
            bar.set_postfix_str(f"covered {s.covered_fraction:.1%}, E red. {s.error_reduction:.1%}, "
                                f"{sps:.0f} steps/s", refresh=True)
    try:
        result = sim.run(sc.t_final, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    result.save(out, force=True, plots=not args.no_plots)
    s = result.summary
    print(f"taichi-cov: wrote {out}: covered {s['covered_fraction']:.1%}, error reduction "
          f"{s['error_reduction']:.1%}, collisions {s['collisions']}, {s['wall_seconds']:.1f} s wall", file=sys.stderr)
    return 0


def _cmd_scenarios(args) -> int:
    from .scenario import builtin_names, load_scenario

    for name in builtin_names():
        sc = load_scenario(name)
        print(f"{name:16s} {sc.n_agents:3d} agents  {sc.domain.kind:10s} {sc.description}")
    return 0


def _cmd_controllers(args) -> int:
    from .plugins import available

    for info in available():
        print(f"{info.name:20s} role={info.role!s:8s} package={info.package:14s} {info.target}")
    return 0


def _cmd_plot(args) -> int:
    from .plots import plot_run

    d = Path(args.run_dir)
    if not (d / "summary.json").is_file():
        raise TaichiCovError(f"{d}: not a results folder (no summary.json)")
    for f in plot_run(d):
        print(f)
    return 0


def _cmd_export(args) -> int:
    from .domain import build_domain
    from .scenario import load_scenario

    dom = build_domain(load_scenario(args.scenario))
    dom.export(args.path, overwrite=args.force)
    print(args.path)
    return 0


COMMANDS = {"run": _cmd_run, "scenarios": _cmd_scenarios, "controllers": _cmd_controllers, "plot": _cmd_plot,
            "export-domain": _cmd_export}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (TaichiCovError, FileExistsError) as exc:
        if args.debug:
            traceback.print_exc()
        print(f"taichi-cov: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("taichi-cov: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
