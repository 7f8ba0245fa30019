"""``compare``, ``sweep`` and ``scale``: many runs, through :mod:`taichi_cov.studies`."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import TaichiCovError


def _cmd_compare(args) -> int:
    from ..studies import compare_controllers

    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    if not names:
        raise TaichiCovError("--controllers: give at least one controller name")
    from ..files.results import FolderLock, check_out_dir

    check_out_dir(args.out)
    from ..step.progress import say

    with FolderLock(args.out):
        compare_controllers(args.scenario, names, args.out, t_final=args.t_final, force=args.force, seed=args.seed,
                            arch=args.arch, progress=not args.no_progress, log=say)
    print(Path(args.out, "compare.md").read_text(), end="")
    first = Path(args.out, names[0])
    print(f"each run's results are in {Path(args.out)}/<controller>/ (no figures); draw them with "
          f"`taichi-cov plot {first}` or `taichi-cov report {first}`")
    return 0


def _cmd_sweep(args) -> int:
    from ..files.results import FolderLock, check_out_dir, default_out_dir
    from ..studies import SweepInterrupted, format_sweep_table, load_sweep, run_sweep

    from dataclasses import replace

    from ..step.progress import say, task_bar

    if args.batch is not None and args.batch > 1 and args.backend != "local":  # before any work (deviation 103)
        from ..errors import TaichiCovError

        raise TaichiCovError(f"--batch = {args.batch}: only with --backend local (a Ray task holds one run)")
    spec = load_sweep(args.sweep)
    if args.seed is not None or args.arch is not None:
        spec = replace(spec, seeds=spec.seeds if args.seed is None else (args.seed,),
                       arch=spec.arch if args.arch is None else args.arch)
    out = Path(args.out) if args.out else default_out_dir(Path(args.sweep).stem)
    check_out_dir(out)
    bar = {"bar": None, "done": None}

    def log(msg: str) -> None:
        if bar["bar"] is not None and hasattr(bar["bar"], "write"):
            bar["bar"].write(f"taichi-cov: {msg}", file=sys.stderr)
        else:
            say(msg)

    def on_start(n_todo: int, n_runs: int) -> None:
        seeds = ", ".join(map(str, spec.seeds))
        say(f"sweep {Path(args.sweep).name}: {n_runs} runs ({n_runs // max(1, len(spec.seeds))} parameter points x "
            f"seeds {seeds}) of {spec.scenario}, arch = {spec.arch}, "
            + (f"{spec.workers} at a time" if args.backend == "local" else "as Ray tasks")
            + f"; {n_todo} to run, into {out}")
        bar["bar"], bar["done"] = task_bar(n_todo, "run", enabled=not args.no_progress and n_todo > 0)

    with FolderLock(out):
        try:
            rows = run_sweep(spec, out, backend=args.backend, address=args.address, force=args.force,
                             log=log, batch=args.batch, on_start=on_start, on_done=lambda line: bar["done"](line))
        except SweepInterrupted as stop:
            if bar["bar"] is not None:
                bar["bar"].close()
            print(format_sweep_table(stop.rows), flush=True)
            done = sum(r["status"] in ("ok", "skipped", "failed") for r in stop.rows)
            print(f"taichi-cov: interrupted: {done} of {len(stop.rows)} runs finished, the rest not run; table in "
                  f"{out / 'sweep.csv'}; run the same command again to do the rest", file=sys.stderr)
            return 130
        finally:
            if bar["bar"] is not None:
                bar["bar"].close()
    print(format_sweep_table(rows))
    count = {s: sum(r["status"] == s for r in rows) for s in ("ok", "skipped", "failed")}
    print(f"{len(rows)} runs: {count['ok']} ok, {count['skipped']} skipped (results already in {out}), "
          f"{count['failed']} failed; table in {out / 'sweep.csv'}")
    return 1 if count["failed"] else 0


def _cmd_scale(args) -> int:
    from dataclasses import replace

    from ..step.progress import say, task_bar
    from ..files.results import FolderLock, check_out_dir
    from ..studies import load_study, run_study
    from ..studies.scale import slope_against

    study = load_study(args.study)
    if args.arch is not None:
        study = replace(study, arch=(args.arch,))
    check_out_dir(args.out)
    with FolderLock(args.out):
        n = len(study.points)
        say(f"scale {Path(args.study).name}: {n} points of {study.base} ({study.t_final:g} simulated s each, "
            + ("serially, one fresh process each" if study.executor == "process" else "as Ray tasks")
            + f"), arch {', '.join(study.arch)}" + (f", seed {args.seed}" if args.seed is not None else "")
            + f", into {args.out}")
        bar, done = task_bar(n, "point", enabled=not args.no_progress)
        try:
            res = run_study(study, args.out, force=args.force, seed=args.seed, log=say,
                            on_done=lambda k, r: done(f"N = {r['agents']}, {r['step_ms']:.2f} ms/step"))
        finally:
            bar.close()
    for r in res["points"]:
        print(f"R = {r['radius']:g} m, h = {r['spacing']:g} m, N = {r['agents']}, {r['arch_used']}: "
              f"{r['domain_voxels']} voxels, {r['step_ms']:.3f} ms/step (kernel {r['kernel_ms']:.3f}, planning "
              f"{r['planning_ms']:.3f}, other {r['other_ms']:.3f}), peak RSS {r['peak_rss'] / 2 ** 20:.0f} MiB, "
              f"start-up {r['startup_s']:.1f} s, checkpoint {r['checkpoint_bytes'] / 1e6:.2f} MB in "
              f"{r['checkpoint_s']:.2f} s")
    for axis, sl in res["slopes"].items():
        print(f"log-log slope against {slope_against(axis)} (varying {axis}): "
              + ", ".join(f"{k} {v:.2f}" for k, v in sl.items()))
    print(f"wrote {args.out}")
    return 0
