"""The ``taichi-cov`` command line: a thin layer over the Python API."""
from __future__ import annotations

import argparse
import sys
import traceback
from pathlib import Path

from .errors import TaichiCovError

CHECKPOINT = "checkpoint.npz"
OLD_CHECKPOINT = "checkpoint.pkl"  #: the pickle format of taichi-cov 0.1, refused (it can run code)
_UNITS = {"": 1, "b": 1, "k": 1024, "kb": 1000, "kib": 1024, "m": 1024 ** 2, "mb": 1000 ** 2, "mib": 1024 ** 2,
          "g": 1024 ** 3, "gb": 1000 ** 3, "gib": 1024 ** 3, "t": 1024 ** 4, "tb": 1000 ** 4, "tib": 1024 ** 4}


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


def _threads(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--threads = {s!r}: must be an integer >= 1") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"--threads = {s!r}: must be an integer >= 1")
    return v


def _memory(s: str) -> float:
    """``2GiB``, ``512MB``, ``1.5G``, ``100000000`` (bytes): binary units for K/M/G/T and KiB..., decimal for KB..."""
    import re

    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", s)
    unit = m.group(2).lower() if m else None
    if m is None or unit not in _UNITS or not float(m.group(1)) > 0:
        raise argparse.ArgumentTypeError(f"--max-memory = {s!r}: must be a size > 0 such as 2GiB, 512MB or 1.5G")
    return float(m.group(1)) * _UNITS[unit]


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
    r.add_argument("--threads", type=_threads, default=None, help="CPU threads for Taichi")
    r.add_argument("--force", action="store_true",
                   help="reuse a results folder: delete the files an earlier run wrote there (its manifest), "
                        "never other files")
    r.add_argument("--max-memory", type=_memory, default=None,
                   help="refuse a run whose estimated peak memory exceeds this (e.g. 2GiB; default and upper "
                        "bound: the machine's available memory)")
    r.add_argument("--no-plots", action="store_true",
                   help="skip the figures and the exports (trajectories.mat, covered_*.ply)")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--allow-unsafe", action="store_true",
                   help="run even if the team exceeds Theorem 4's bound (the summary says so)")
    r.add_argument("--checkpoint-every", type=_positive_float("--checkpoint-every"), default=60.0,
                   help="simulated seconds between checkpoints (default 60)")

    rs = sub.add_parser("resume", help="continue a run from its last checkpoint")
    rs.add_argument("run_dir")
    rs.add_argument("--t-final", type=_positive_float("--t-final"), default=None)
    rs.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "vulkan", "auto"])
    rs.add_argument("--threads", type=_threads, default=None)
    rs.add_argument("--max-memory", type=_memory, default=None)
    rs.add_argument("--no-plots", action="store_true")
    rs.add_argument("--no-progress", action="store_true")
    rs.add_argument("--allow-unsafe", action="store_true")
    rs.add_argument("--checkpoint-every", type=_positive_float("--checkpoint-every"), default=60.0)

    cp = sub.add_parser("compare", help="run one scenario with each controller and tabulate the results")
    cp.add_argument("scenario")
    cp.add_argument("--controllers", required=True, help="comma-separated controller names, e.g. lyapunov_barrier,mpc")
    cp.add_argument("--out", required=True)
    cp.add_argument("--t-final", type=_positive_float("--t-final"), default=None)
    cp.add_argument("--force", action="store_true")

    sw = sub.add_parser("sweep", help="parameter sweep: every combination of a sweep file's parameter values "
                        "times its seeds, in local processes or as Ray tasks, gathered into one table")
    sw.add_argument("sweep", help="sweep TOML (scenario, seeds, t_final, arch, workers, cpus_per_task, [parameters])")
    sw.add_argument("--backend", default="local", choices=["local", "ray"],
                    help="local: `workers` processes on this machine (default); ray: one Ray task per run")
    sw.add_argument("--address", default=None,
                    help="Ray cluster address for ray.init(address=...); default: start a local Ray")
    sw.add_argument("--out", default=None, help="sweep folder (default runs/<sweep file name>); "
                    "re-running into it skips the runs already done")
    sw.add_argument("--force", action="store_true", help="start over: run every point again, overwrite the tables")

    sc_ = sub.add_parser("scale", help="scaling study: step time, memory, real-time factor over a grid")
    sc_.add_argument("study", help="study TOML (base, steps, radius, spacing, agents, arch, executor)")
    sc_.add_argument("--out", required=True)
    sc_.add_argument("--force", action="store_true")

    pn = sub.add_parser("plan", help="print a scenario's deployment schedule (Remark 3, Theorem 3)")
    pn.add_argument("scenario")
    pn.add_argument("--t-final", type=_positive_float("--t-final"), default=None)

    bd = sub.add_parser("bound", help="largest team the station can serve (Theorem 4, eq. 40)")
    bd.add_argument("--u-max", type=_positive_float("--u-max"), required=True, help="slowest agent's U_max [m/s]")
    bd.add_argument("--t-star", type=_positive_float("--t-star"), required=True, help="T* [s]")
    bd.add_argument("--radius", type=_positive_float("--radius"), required=True, help="domain radius R_D [m]")

    sub.add_parser("scenarios", help="list the built-in scenarios")
    sub.add_parser("controllers", help="list installed controllers (entry points)")

    pl = sub.add_parser("plot", help="(re)draw the figures of a results folder")
    pl.add_argument("run_dir")
    pl.add_argument("--export", action="store_true",
                    help="also (re)write trajectories.mat, covered_points.ply and covered_voxels.ply")

    rp = sub.add_parser("report", help="write RUN_DIR/report.html: scenario, summary, deployments, figures")
    rp.add_argument("run_dir")
    rp.add_argument("--force", action="store_true", help="overwrite an existing report.html")

    an = sub.add_parser("animate", help="GIF of the agents over time (top and side view), or of Q on y = 0")
    an.add_argument("run_dir")
    an.add_argument("--cross-section", action="store_true",
                    help="animate Q on the plane y = 0 from slices.npz instead (default out: cross_section.gif)")
    an.add_argument("--out", default=None, help="GIF file (default: RUN_DIR/agents.gif)")
    an.add_argument("--frames", type=int, default=150, help="at most this many frames (default 150)")
    an.add_argument("--force", action="store_true", help="overwrite an existing GIF")

    ex = sub.add_parser("export-domain", help="write a scenario's domain as a mesh file (STL/OBJ/PLY)")
    ex.add_argument("scenario")
    ex.add_argument("path")
    ex.add_argument("--force", action="store_true")
    return p


def _cmd_run(args) -> int:
    from .domain import check_memory
    from .results import FolderLock, check_out_dir, default_out_dir, prepare_out_dir, record_files, \
        remove_previous_run
    from .scenario import load_scenario

    sc = load_scenario(args.scenario)
    changes = {}
    if args.t_final is not None:
        changes["t_final"] = args.t_final
    if args.seed is not None:
        changes["seed"] = args.seed
    if changes:
        sc = sc.with_overrides(**changes)
    check_memory(sc, args.max_memory)  # before anything grid-sized exists
    out = Path(args.out) if args.out else default_out_dir(sc.name)
    check_out_dir(out)
    with FolderLock(out):  # exclusive from here on: a second run into `out` is refused
        if args.force:
            remove_previous_run(out)
        prepare_out_dir(out, args.force)  # refuse a non-empty folder before any work starts
        from .results import atomic_write_bytes
        from .scenario import to_toml
        from .simulation import Simulation

        sim = Simulation(sc, arch=args.arch, threads=args.threads, allow_unsafe=args.allow_unsafe)
        record_files(out, [out / "scenario.toml", out / CHECKPOINT])
        atomic_write_bytes(out / "scenario.toml", to_toml(sc).encode())  # resume needs it from the start
        (out / CHECKPOINT).unlink(missing_ok=True)
        return _drive(sim, out, args)


def _drive(sim, out: Path, args) -> int:
    """Run to the scenario's t_final with checkpoints; write results (partial ones on Ctrl-C)."""
    sc = sim.scenario
    print(f"taichi-cov: {sc.name}: {sc.n_agents} agents, {sim.n_domain} domain voxels {sim.grid.shape}, "
          f"arch = {sim.arch}, t = {sim.time:g} -> {sc.t_final:g} s", file=sys.stderr)
    progress = None
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=round(sc.t_final, 3), initial=round(sim.time, 3), unit="sim s", file=sys.stderr,
                   dynamic_ncols=True, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}{postfix}]")

        def progress(s) -> None:
            bar.n = round(s.time, 3)
            sps = s.steps / s.wall_seconds if s.wall_seconds > 0 else 0.0
            bar.set_postfix_str(f"covered {s.covered_fraction:.1%}, E red. {s.error_reduction:.1%}, "
                                f"{sps:.0f} steps/s", refresh=True)
    interrupted = False
    try:
        try:
            result = sim.run(sc.t_final, progress=progress, checkpoint_path=out / CHECKPOINT,
                             checkpoint_every=args.checkpoint_every)
        except KeyboardInterrupt:
            interrupted = True
            result = sim.result(complete=False)
        finally:
            if bar is not None:
                bar.close()
        result.save(out, force=True, plots=not args.no_plots and not interrupted)
        if not args.no_plots and not interrupted:
            from .export import MAT_NAME, POINTS_NAME, VOXELS_NAME, export_all
            from .results import record_files

            record_files(out, [out / MAT_NAME, out / POINTS_NAME, out / VOXELS_NAME])
            export_all(out)
    except OSError as exc:
        kept = (f"the last checkpoint {out / CHECKPOINT} is kept; free space or fix the folder, then "
                f"`taichi-cov resume {out}`") if (out / CHECKPOINT).is_file() else "no checkpoint was written yet"
        raise TaichiCovError(f"{getattr(exc, 'filename', None) or out}: cannot write results: "
                             f"{exc.strerror or exc}; {kept}") from None
    s = result.summary
    if interrupted:
        print(f"taichi-cov: interrupted at t = {sim.time:g} s; partial results (complete: false) and a checkpoint "
              f"are in {out}; continue with `taichi-cov resume {out}`", file=sys.stderr)
        return 130
    print(f"taichi-cov: wrote {out}: covered {s['covered_fraction']:.1%}, error reduction "
          f"{s['error_reduction']:.1%}, collisions {s['collisions']}, {s['wall_seconds']:.1f} s wall", file=sys.stderr)
    return 0


def _cmd_resume(args) -> int:
    from .domain import check_memory
    from .results import FolderLock
    from .scenario import load_scenario

    d = Path(args.run_dir)
    ck = d / CHECKPOINT
    if not ck.is_file() and (d / OLD_CHECKPOINT).is_file():
        raise TaichiCovError(f"{d / OLD_CHECKPOINT}: a checkpoint in the old pickle format, which can run code "
                             "when loaded; refused. Start the run again (`taichi-cov run ... --force`)")
    if not (d / "scenario.toml").is_file() or not ck.is_file():
        raise TaichiCovError(f"{d}: no scenario.toml and {CHECKPOINT} to resume from")
    with FolderLock(d):
        sc = load_scenario(d / "scenario.toml")
        if args.t_final is not None:
            sc = sc.with_overrides(t_final=args.t_final)
        check_memory(sc, args.max_memory)
        from .checkpoint import read_checkpoint, scenario_digest

        read_checkpoint(ck, scenario_digest(sc))  # damaged or foreign: refused before Taichi starts
        from .simulation import Simulation

        sim = Simulation(sc, arch=args.arch, threads=args.threads, allow_unsafe=args.allow_unsafe)
        sim.restore(ck)
        if sc.t_final < sim.time - 1e-9:
            raise TaichiCovError(f"--t-final = {sc.t_final:g}: must be >= the checkpoint's time t = {sim.time:g} s "
                                 f"({ck})")
        return _drive(sim, d, args)


def _cmd_compare(args) -> int:
    from .studies import compare_controllers

    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    if not names:
        raise TaichiCovError("--controllers: give at least one controller name")
    from .results import FolderLock, check_out_dir

    check_out_dir(args.out)
    with FolderLock(args.out):
        compare_controllers(args.scenario, names, args.out, t_final=args.t_final, force=args.force)
    print(Path(args.out, "compare.md").read_text(), end="")
    return 0


def _cmd_sweep(args) -> int:
    from .results import FolderLock, check_out_dir, default_out_dir
    from .studies import format_sweep_table, load_sweep, run_sweep

    spec = load_sweep(args.sweep)
    out = Path(args.out) if args.out else default_out_dir(Path(args.sweep).stem)
    check_out_dir(out)
    with FolderLock(out):
        rows = run_sweep(spec, out, backend=args.backend, address=args.address, force=args.force,
                         log=lambda msg: print(f"taichi-cov: {msg}", file=sys.stderr))
    print(format_sweep_table(rows))
    count = {s: sum(r["status"] == s for r in rows) for s in ("ok", "skipped", "failed")}
    print(f"{len(rows)} runs: {count['ok']} ok, {count['skipped']} skipped (results already in {out}), "
          f"{count['failed']} failed; table in {out / 'sweep.csv'}")
    return 1 if count["failed"] else 0


def _cmd_scale(args) -> int:
    from .studies import load_study, run_study

    from .results import FolderLock, check_out_dir

    study = load_study(args.study)
    check_out_dir(args.out)
    with FolderLock(args.out):
        res = run_study(study, args.out, force=args.force)
    for r in res["points"]:
        print(f"R = {r['radius']:g} m, h = {r['spacing']:g} m, N = {r['agents']}, {r['arch_used']}: "
              f"{r['domain_voxels']} voxels, {r['step_ms']:.3f} ms/step, {r['bytes_per_voxel']:.2f} B/voxel, "
              f"real-time x{r['real_time_factor']:.0f}")
    for axis, sl in res["slopes"].items():
        print(f"log-log slope along {axis}: " + ", ".join(f"{k} {v:.2f}" for k, v in sl.items()))
    print(f"wrote {args.out}")
    return 0


def _cmd_plan(args) -> int:
    from .hybrid import schedule_for
    from .scenario import load_scenario, team_size_check

    sc = load_scenario(args.scenario)
    t_end = args.t_final or sc.t_final
    b = sc.battery
    print(f"{sc.name}: N = {sc.n_agents}, T* = {b.t_star:g} s, virtual deployment points every T*/N = "
          f"{b.t_star / sc.n_agents:g} s, schedule = {b.schedule}")
    print(team_size_check(sc).message)
    print(f"{'agent':>5s} {'battery':>7s} {'virtual':>9s} {'T_w':>7s} {'take-off':>9s} {'T_i':>7s} {'cutoff':>9s}")
    for s in schedule_for(sc, t_end):
        print(f"{s.agent:5d} {s.battery_index:7d} {s.nominal:9.1f} {s.takeoff - s.nominal:7.1f} {s.takeoff:9.1f} "
              f"{s.lifespan:7.1f} {s.cutoff:9.1f}")
    return 0


def _cmd_bound(args) -> int:
    from .bounds import bound_for

    r = bound_for(args.u_max, args.t_star, args.radius)
    print(f"f = U_max T*/R_D = {r.f:.6g}")
    print(r.message)
    return 0 if r.feasible else 1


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
    from .results import record_files

    for f in plot_run(d):
        record_files(d, [f])
        print(f)
    if args.export:
        from .export import export_all

        for f in export_all(d):
            record_files(d, [f])
            print(f)
    return 0


def _results_dir(path: str) -> Path:
    d = Path(path)
    if not (d / "summary.json").is_file() or not (d / "timeseries.csv").is_file():
        raise TaichiCovError(f"{d}: not a results folder (no summary.json / timeseries.csv)")
    return d


def _cmd_report(args) -> int:
    from .report import write_report

    from .results import record_files

    d = _results_dir(args.run_dir)
    path = write_report(d, force=args.force)
    record_files(d, [path])
    print(path)
    return 0


def _cmd_animate(args) -> int:
    from .plots import animate_cross_section, animate_run

    d = _results_dir(args.run_dir)
    if not 1 <= args.frames <= 150:
        raise TaichiCovError(f"--frames = {args.frames}: must be between 1 and 150")
    out = Path(args.out) if args.out else d / ("cross_section.gif" if args.cross_section else "agents.gif")
    if out.suffix.lower() != ".gif":
        raise TaichiCovError(f"--out {out}: must end in .gif")
    if out.exists() and not args.force:
        raise FileExistsError(f"{out}: exists (use --force to overwrite)")
    from .results import record_files

    if args.cross_section:
        if not (d / "slices.npz").is_file():
            raise TaichiCovError(f"{d / 'slices.npz'}: no cross-section snapshots in this run "
                                 "(time.snapshot_every must be > 0)")
        path = animate_cross_section(d, out, max_frames=args.frames)
    else:
        path = animate_run(d, out, max_frames=args.frames)
    record_files(d, [path])  # listed only when it lies in the results folder
    print(path)
    return 0


def _cmd_export(args) -> int:
    from .domain import build_domain
    from .scenario import load_scenario

    dom = build_domain(load_scenario(args.scenario))
    dom.export(args.path, overwrite=args.force)
    print(args.path)
    return 0


COMMANDS = {"run": _cmd_run, "resume": _cmd_resume, "scale": _cmd_scale, "compare": _cmd_compare, "sweep": _cmd_sweep, "plan": _cmd_plan, "bound": _cmd_bound, "scenarios": _cmd_scenarios, "controllers": _cmd_controllers, "plot": _cmd_plot,
            "export-domain": _cmd_export, "report": _cmd_report, "animate": _cmd_animate}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (TaichiCovError, FileExistsError) as exc:
        if args.debug:
            traceback.print_exc()
        print(f"taichi-cov: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a disk or folder problem outside a run's own handling
        if args.debug:
            traceback.print_exc()
        where = exc.filename or ""
        print(f"taichi-cov: error: {where}{': ' if where else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("taichi-cov: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
