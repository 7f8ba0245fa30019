"""``run`` and ``resume``: one simulation driven to its end, its checkpoints, results folder and summary."""
from __future__ import annotations

import os
import sys
import traceback
from pathlib import Path

from ..errors import TaichiCovError
from .options import _check_threads, _one_line

CHECKPOINT = "checkpoint.npz"
OLD_CHECKPOINT = "checkpoint.pkl"  #: the pickle format of taichi-cov 0.1, refused (it can run code)

def _cmd_run(args) -> int:
    from ..domain import check_memory, check_scenario_mesh
    from ..files.results import FolderLock, check_out_dir, default_out_dir, prepare_out_dir, record_files, \
        remove_previous_run
    from ..scenario import load_scenario

    _check_threads(args.threads)
    check_scenario_mesh(args.scenario, args.max_memory)  # the mesh's size from its header, before it is parsed
    sc = load_scenario(args.scenario)
    changes = {}
    if args.t_final is not None:
        changes["t_final"] = args.t_final
    if args.seed is not None:
        changes["seed"] = args.seed
    if changes:
        sc = sc.with_overrides(**changes)
    check_memory(sc, args.max_memory, plots=not args.no_plots)  # before anything grid-sized exists
    out = Path(args.out) if args.out else default_out_dir(sc.name)
    check_out_dir(out)
    with FolderLock(out):  # exclusive from here on: a second run into `out` is refused
        if args.force:
            remove_previous_run(out)
        prepare_out_dir(out, args.force)  # refuse a non-empty folder before any work starts
        from ..files.results import atomic_write_bytes
        from ..files.field_chain import field_files
        from ..files.run_logs import log_path
        from ..scenario import to_toml
        from ..step.simulation import Simulation

        sim = Simulation(sc, arch=args.arch, threads=args.threads, allow_unsafe=args.allow_unsafe)
        record_files(out, [out / "scenario.toml", out / CHECKPOINT, log_path(out / CHECKPOINT)])
        atomic_write_bytes(out / "scenario.toml", to_toml(sc).encode())  # resume needs it from the start
        (out / CHECKPOINT).unlink(missing_ok=True)
        log_path(out / CHECKPOINT).unlink(missing_ok=True)  # deviation 100: the checkpoint's log
        for f in field_files(out / CHECKPOINT):  # deviation 117: a big field's chain
            f.unlink(missing_ok=True)
        return _drive(sim, out, args)


def _drive(sim, out: Path, args) -> int:
    """Run to the scenario's t_final with checkpoints; write results (partial ones on Ctrl-C or a plug-in's
    failure: exit 130 / 1, the last checkpoint kept)."""
    from ..errors import PluginError

    sc = sim.scenario
    print(f"taichi-cov: {sc.name}: {_count(sc.n_agents, 'agent')}, {sim.n_domain} domain voxels {sim.grid.shape}, "
          f"arch = {sim.arch}, t = {sim.time:g} -> {sc.t_final:g} s", file=sys.stderr)
    progress = None
    bar = None
    if not args.no_progress:
        from ..step.progress import sim_bar

        bar, progress = sim_bar(sc.t_final, sim.time)

    def on_interrupt() -> None:  # in the signal handler: os.write, as print may be inside a write to stderr
        try:
            os.write(sys.stderr.fileno(), b"\ntaichi-cov: stopping after this step (Ctrl-C again to stop now)\n")
        except (OSError, ValueError, AttributeError):  # no usable stderr: the message is only a courtesy
            pass

    def on_abandon(result, message: str) -> None:  # the watchdog thread, before it ends the process (exit 1)
        result.save(out, force=True)
        print(f"\ntaichi-cov: error: {message}\ntaichi-cov: partial results (complete: false) from the last "
              f"consistent state, t = {result.summary.get('sim_seconds', 0):g} s, and its checkpoint are in {out}",
              file=sys.stderr, flush=True)

    interrupted = False
    failure = None
    import time as _time

    parts = {"stepping_seconds": -sim.wall_seconds, "checkpoint_seconds": -sim.checkpoint_seconds,
             "results_seconds": 0.0, "figures_seconds": 0.0, "exports_seconds": 0.0}
    try:
        try:
            result = sim.run(sc.t_final, progress=progress, checkpoint_path=out / CHECKPOINT,
                             checkpoint_every=args.checkpoint_every, on_interrupt=on_interrupt,
                             on_abandon=on_abandon, streamed=True)  # saved at once: Q read by chunk (dev. 126)
        except KeyboardInterrupt:
            interrupted = True
            result = sim.result(complete=False, streamed=True)
        except PluginError as exc:  # a plug-in raised, exited, hung past the limit or returned garbage
            failure = exc
            result = sim.result(complete=False, streamed=True)
            result.summary["error"] = _one_line(exc)
        finally:
            if bar is not None:
                bar.close()
        parts["stepping_seconds"] += sim.wall_seconds
        parts["checkpoint_seconds"] += sim.checkpoint_seconds
        t0 = _time.perf_counter()
        result.save(out, force=True)
        parts["results_seconds"] = _time.perf_counter() - t0
        if not args.no_plots and not interrupted and failure is None:
            from ..files.export import MAT_NAME, POINTS_NAME, VOXELS_NAME, export_all
            from ..pictures.plots import plot_run
            from ..files.results import record_files

            t0 = _time.perf_counter()
            plot_run(out)
            parts["figures_seconds"] = _time.perf_counter() - t0
            t0 = _time.perf_counter()
            record_files(out, [out / MAT_NAME, out / POINTS_NAME, out / VOXELS_NAME])
            export_all(out)
            parts["exports_seconds"] = _time.perf_counter() - t0
        _record_command_wall(result.summary, parts, getattr(args, "started", None), out)
    except OSError as exc:
        kept = (f"the last checkpoint {out / CHECKPOINT} is kept; free space or fix the folder, then "
                f"`taichi-cov resume {out}`") if (out / CHECKPOINT).is_file() else "no checkpoint was written yet"
        raise TaichiCovError(f"{getattr(exc, 'filename', None) or out}: cannot write results: "
                             f"{exc.strerror or exc}; {kept}") from None
    s = result.summary
    if failure is not None:
        if args.debug:
            traceback.print_exception(failure)
        print(f"taichi-cov: error: {_one_line(failure)}\ntaichi-cov: partial results (complete: false) from the last "
              f"consistent state, t = {sim.time:g} s, and its checkpoint are in {out}; fix the plug-in, then "
              f"`taichi-cov resume {out}`", file=sys.stderr)
        return 1
    if interrupted:
        print(f"taichi-cov: interrupted; partial results (complete: false) at t = {sim.time:g} s and a checkpoint "
              f"are in {out}; continue with `taichi-cov resume {out}`", file=sys.stderr)
        return 130
    print(run_summary_text(s, out, plots=not args.no_plots))
    return 0


def _record_command_wall(s: dict, parts: dict, started: float | None, out: Path) -> None:
    """Add this command's wall time and its parts to ``summary["wall_breakdown"]`` and rewrite summary.json.

    ``command_seconds`` runs from the command's start (imports, Taichi's start-up and compilation are
    ``setup_seconds``, the rest); stepping, checkpoints, results files, figures and exports are timed apart.
    """
    import json
    import time as _time

    from ..files.results import atomic_write_bytes

    total = _time.perf_counter() - started if started is not None else sum(parts.values())
    wb = s.setdefault("wall_breakdown", {})
    wb.update({k: float(v) for k, v in parts.items()})
    wb["command_seconds"] = float(total)
    wb["setup_seconds"] = float(max(0.0, total - sum(parts.values())))
    atomic_write_bytes(out / "summary.json", (json.dumps(s, indent=2) + "\n").encode())


def _count(n: int, noun: str) -> str:
    """'1 agent', '3 agents'."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def run_summary_text(s: dict, out: Path, plots: bool = True) -> str:
    """The few lines ``run`` prints at the end: headline figures of ``summary.json`` and where the files are."""
    def pct(v) -> str:
        return "—" if v is None else f"{100 * v:.1f} %"

    def when(key: str, thr: str) -> str:
        v = s.get("time_to", {}).get(key, {}).get(thr)
        return f"{float(thr):.0%} not reached" if v is None else f"{float(thr):.0%} at {v:.0f} s"

    mpd = s.get("min_pair_distance")
    dist = ("never two agents airborne at once" if mpd is None
            else f"{mpd:.3f} m (safe distance {s['safe_distance']:g} m)")
    wb = s.get("wall_breakdown") or {}
    if "command_seconds" in wb:
        names = (("stepping", "stepping_seconds"), ("checkpoints", "checkpoint_seconds"),
                 ("results", "results_seconds"), ("figures", "figures_seconds"), ("exports", "exports_seconds"),
                 ("set-up", "setup_seconds"))
        wall = (f"{wb['command_seconds']:.1f} s of wall time (" +
                ", ".join(f"{label} {wb[k]:.1f} s" for label, k in names if k in wb) + ")")
    else:
        wall = f"{s.get('wall_seconds', 0):.1f} s of wall time"
    lines = [
        f"{s.get('scenario', '')}: {s.get('sim_seconds', 0):.0f} s simulated in {wall}, "
        f"{_count(int(s.get('n_agents', 0)), 'agent')}",
        f"  error reduction   {pct(s.get('error_reduction'))}  ({when('error_reduction', '0.5')}, "
        f"{when('error_reduction', '0.9')})",
        f"  covered (Q >= C*) {pct(s.get('covered_fraction'))}  ({when('covered_fraction', '0.5')}, "
        f"{when('covered_fraction', '0.9')})",
        f"  sensed (Q > 0)    {pct(s.get('sensed_fraction'))}  ({when('sensed_fraction', '0.5')}, "
        f"{when('sensed_fraction', '0.9')})",
        f"  safety            {_count(int(s.get('collisions', 0)), 'collision')}, "
        f"{_count(len(s.get('strandings', [])), 'stranding')}, minimum pair distance {dist}",
        f"  results in {out}/ (summary.json, timeseries.csv" + (", *.png figures" if plots else "") + "); "
        f"next: taichi-cov report {out}",
    ]
    d = s.get("disturbances")
    if d:  # issue 17: what the disturbances did, before the file line
        lost = ", ".join(f"agent {x['agent']} at {x['time']:.0f} s" for x in d["losses"]) or "none"
        lines.insert(-1, f"  disturbances      {', '.join(d['sources'])}: agents lost: {lost}; "
                         f"{_count(d['dropout_intervals'], 'sensor dropout')}, "
                         f"{_count(int(s.get('safety_interventions', 0)), 'safety intervention')}")
    return "\n".join(lines)


def _cmd_resume(args) -> int:
    from ..domain import check_memory, check_scenario_mesh
    from ..files.results import FolderLock
    from ..scenario import load_scenario

    _check_threads(args.threads)
    d = Path(args.run_dir)
    ck = d / CHECKPOINT
    if not d.is_dir():
        raise TaichiCovError(f"{d}: no such results folder to resume")
    with FolderLock(d):  # first: a folder a run is still starting in is "in use", not "empty"
        if not ck.is_file() and (d / OLD_CHECKPOINT).is_file():
            raise TaichiCovError(f"{d / OLD_CHECKPOINT}: a checkpoint in the old pickle format, which can run code "
                                 "when loaded; refused. Start the run again (`taichi-cov run ... --force`)")
        if not (d / "scenario.toml").is_file():
            raise TaichiCovError(f"{d}: no scenario.toml and {CHECKPOINT} to resume from"
                                 + (f" ({CHECKPOINT} is missing: the run stopped before its first checkpoint; start it "
                                    "again with `taichi-cov run ... --force`)" if not ck.exists() else ""))
        check_scenario_mesh(d / "scenario.toml", args.max_memory)
        sc = load_scenario(d / "scenario.toml")
        if args.t_final is not None:
            sc = sc.with_overrides(t_final=args.t_final)
        from ..files.checkpoint import check_field_format, read_checkpoint, scenario_digest

        state = read_checkpoint(ck, scenario_digest(sc)) if ck.is_file() else None  # damaged, foreign: refused
        if state is not None:  # of the previous (dense) format: refused before Taichi starts
            check_field_format(state, ck)
        t_ck = float(state["time"]) if isinstance(state, dict) and "time" in state else None
        if args.t_final is not None and t_ck is not None and args.t_final < t_ck - 1e-9:
            raise TaichiCovError(f"--t-final = {args.t_final:g}: must be >= the checkpoint's time t = {t_ck:g} s ({ck})")
        done = _finished_summary(d)
        if done is not None and abs(sc.t_final - float(done.get("sim_seconds", -1.0))) <= 1e-9:
            print(f"taichi-cov: {d}: the run is already finished at t = {done['sim_seconds']:g} s; nothing to "
                  f"resume (give --t-final above {done['sim_seconds']:g} to continue it)", file=sys.stderr)
            return 0
        if not ck.is_file():  # killed before its first checkpoint (issue 31): say which file is missing
            raise TaichiCovError(f"{ck}: checkpoint missing: the run stopped before its first checkpoint (written "
                                 "every --checkpoint-every simulated seconds); nothing to resume, start it again with "
                                 "`taichi-cov run ... --force`")
        check_memory(sc, args.max_memory, plots=not args.no_plots)
        from ..step.simulation import Simulation

        sim = Simulation(sc, arch=args.arch, threads=args.threads, allow_unsafe=args.allow_unsafe)
        sim.restore(ck)
        if sc.t_final < sim.time - 1e-9:
            raise TaichiCovError(f"--t-final = {sc.t_final:g}: must be >= the checkpoint's time t = {sim.time:g} s "
                                 f"({ck})")
        return _drive(sim, d, args)


def _finished_summary(d: Path) -> dict | None:
    """``summary.json`` of a complete run in ``d`` (not partial, no error), else None."""
    import json

    try:
        s = json.loads((d / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return s if isinstance(s, dict) and s.get("complete") is True and "error" not in s else None
