"""The ``taichi-cov`` command line: a thin layer over the Python API."""
from __future__ import annotations

import argparse
import logging
import os
import sys
import traceback
import warnings
from pathlib import Path

from .arch import ARCHS
from .errors import PluginBuildError, PluginFailure, TaichiCovError

CHECKPOINT = "checkpoint.npz"
OLD_CHECKPOINT = "checkpoint.pkl"  #: the pickle format of taichi-cov 0.1, refused (it can run code)
_UNITS = {"": 1, "b": 1, "k": 1024, "kb": 1000, "kib": 1024, "m": 1024 ** 2, "mb": 1000 ** 2, "mib": 1024 ** 2,
          "g": 1024 ** 3, "gb": 1000 ** 3, "gib": 1024 ** 3, "t": 1024 ** 4, "tb": 1000 ** 4, "tib": 1024 ** 4}
DESCRIPTION = ("Simulate battery-limited quadrotor teams covering a 3-D volume (Bentz, Hoang & Panagou). "
               "Start with: taichi-cov run demo")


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


def _int_at_least(name: str, low: int):
    """An argparse type: an integer >= ``low``, else a message naming the flag and the range."""
    def conv(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            v = None
        if v is None or v < low:
            raise argparse.ArgumentTypeError(f"{name} = {s!r}: must be an integer >= {low}")
        return v
    return conv


_threads = _int_at_least("--threads", 1)


def _check_threads(threads: int | None) -> None:
    """``--threads`` at most a small multiple of the CPU count (taichi_cov.arch.check_threads), before any work."""
    from .arch import check_threads

    check_threads(threads)


_seed = _int_at_least("--seed", 0)


def _memory(s: str) -> float:
    """``2GiB``, ``512MB``, ``1.5G``, ``100000000`` (bytes): binary units for K/M/G/T and KiB..., decimal for KB..."""
    import re

    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", s)
    unit = m.group(2).lower() if m else None
    if m is None or unit not in _UNITS or not float(m.group(1)) > 0:
        raise argparse.ArgumentTypeError(f"--max-memory = {s!r}: must be a size > 0 such as 2GiB, 512MB or 1.5G")
    return float(m.group(1)) * _UNITS[unit]


def _common(defaults: bool) -> argparse.ArgumentParser:
    """``--debug`` and ``--verbose``, accepted before and after the subcommand.

    The subcommands' copies default to SUPPRESS so they do not reset a flag given before them.
    """
    c = argparse.ArgumentParser(add_help=False)
    kw = {} if defaults else {"default": argparse.SUPPRESS}
    c.add_argument("--debug", action="store_true", help="show tracebacks for errors (implies --verbose)", **kw)
    c.add_argument("--verbose", action="store_true", help="show Taichi's banner and log, and Python warnings", **kw)
    return c


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``taichi-cov run: error: ... (taichi-cov run --help)``, exit 2."""

    def error(self, message: str):  # noqa: ANN201 - argparse's signature
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see: {self.prog} --help)\n")


class _SubParsers(argparse._SubParsersAction):
    """Every subcommand parser gets the common flags."""

    def add_parser(self, name, **kwargs):  # noqa: ANN001, ANN201 - argparse's signature
        kwargs.setdefault("parents", [_common(defaults=False)])
        if "help" in kwargs:
            kwargs.setdefault("description", kwargs["help"])
        return super().add_parser(name, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = _Parser(prog="taichi-cov", description=DESCRIPTION, parents=[_common(defaults=True)])
    p.add_argument("--version", action="version", version=f"taichi-cov {__version__}")
    p.register("action", "parsers", _SubParsers)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run a scenario and write a results folder")
    r.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    r.add_argument("--out", default=None, help="results folder (default: runs/<scenario>)")
    _run_options(r, resume=False)

    rs = sub.add_parser("resume", help="continue a run from its last checkpoint")
    rs.add_argument("run_dir", help="the results folder of the run (holds scenario.toml and checkpoint.npz)")
    _run_options(rs, resume=True)

    cp = sub.add_parser("compare", help="run one scenario with each controller and tabulate the results")
    cp.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    cp.add_argument("--controllers", required=True,
                    help="comma-separated controller names, each replacing the scenario's law of its role, "
                         "e.g. lyapunov_barrier,mpc (see: taichi-cov controllers)")
    cp.add_argument("--out", required=True, help="folder for compare.csv, compare.md, compare.png and one "
                    "results folder per controller")
    cp.add_argument("--t-final", type=_positive_float("--t-final"), default=None,
                    help="simulated seconds of every run (default: the scenario's t_final)")
    cp.add_argument("--seed", type=_seed, default=None, help="seed of every run (default: the scenario's)")
    cp.add_argument("--arch", default="cpu", choices=ARCHS, help="Taichi backend of every run (default cpu)")
    cp.add_argument("--no-progress", action="store_true", help="no progress bars")
    cp.add_argument("--force", action="store_true", help="reuse a non-empty --out folder")

    sw = sub.add_parser("sweep", help="parameter sweep: every combination of a sweep file's parameter values "
                        "times its seeds, in local processes or as Ray tasks, gathered into one table")
    sw.add_argument("sweep", help="sweep TOML (scenario, seeds, t_final, arch, workers, cpus_per_task, [parameters])")
    sw.add_argument("--backend", default="local", choices=["local", "ray"],
                    help="local: the sweep file's workers processes on this machine (default); ray: one Ray task per run")
    sw.add_argument("--address", default=None,
                    help="Ray cluster address for ray.init(address=...); default: start a local Ray")
    sw.add_argument("--out", default=None, help="sweep folder (default runs/<sweep file name>); "
                    "re-running into it skips the runs already done")
    sw.add_argument("--seed", type=_seed, default=None, help="run this one seed instead of the file's seeds")
    sw.add_argument("--arch", default=None, choices=ARCHS, help="Taichi backend instead of the file's arch")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    sw.add_argument("--force", action="store_true", help="start over: run every point again, overwrite the tables")

    sc_ = sub.add_parser("scale", help="scaling study: step time, memory, real-time factor over a grid")
    sc_.add_argument("study", help="study TOML (base, t_final, radius, spacing, agents, arch, allow_unsafe, executor)")
    sc_.add_argument("--out", required=True, help="folder for scale.csv, scale.json and scale_<axis>.png")
    sc_.add_argument("--seed", type=_seed, default=None, help="seed of every point (default: the base scenario's)")
    sc_.add_argument("--arch", default=None, choices=ARCHS, help="time only this backend instead of the study's arch list")
    sc_.add_argument("--no-progress", action="store_true", help="no progress bar")
    sc_.add_argument("--force", action="store_true", help="reuse a non-empty --out folder")

    pn = sub.add_parser("plan", help="print a scenario's deployment schedule (Remark 3, Theorem 3)")
    pn.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    pn.add_argument("--t-final", type=_positive_float("--t-final"), default=None,
                    help="list the sorties up to this time [s] (default: the scenario's t_final)")

    bd = sub.add_parser("bound", help="largest team the station can serve (Theorem 4, eq. 40); with --persistent, "
                        "the smallest team that can hold a level against information decay")
    bd.add_argument("--u-max", type=_positive_float("--u-max"), default=None, help="slowest agent's U_max [m/s]")
    bd.add_argument("--t-star", type=_positive_float("--t-star"), default=None, help="T* [s]")
    bd.add_argument("--radius", type=_positive_float("--radius"), default=None, help="domain radius R_D [m]")
    bd.add_argument("--persistent", metavar="SCENARIO", default=None,
                    help="persistent coverage: N >= δ q V / (duty · ∫S dV) for this scenario's domain, sensors and "
                         "battery schedule (instead of Theorem 4's three numbers)")
    bd.add_argument("--decay-rate", type=_positive_float("--decay-rate"), default=None,
                    help="with --persistent: δ [1/s] (default: the scenario's coverage.decay_rate)")
    bd.add_argument("--level", type=_positive_float("--level"), default=None,
                    help="with --persistent: the level q to hold everywhere (default: C*)")

    sub.add_parser("scenarios", help="list the built-in scenarios")
    sub.add_parser("controllers", help="list installed controllers (entry points)")

    ck = sub.add_parser("check-controller", help="check a controller plug-in on generated views "
                        "(taichi_cov.check_controller); exit 1 listing every problem")
    ck.add_argument("name", help="entry-point name of the plug-in (see: taichi-cov controllers)")
    ck.add_argument("--role", default=None, choices=["local", "tracker"], help="the role it must fill "
                    "(default: the one it declares)")
    ck.add_argument("--scenario", default=None,
                    help="take the plug-in's settings from this scenario's [settings.NAME] table")
    ck.add_argument("--call-time-limit", type=_positive_float("--call-time-limit"), default=None, metavar="SECONDS",
                    help="seconds each call of the plug-in may take (default 10; a call past it is a problem)")

    pl = sub.add_parser("plot", help="(re)draw the figures of a results folder")
    pl.add_argument("run_dir", help="a results folder (holds summary.json)")
    pl.add_argument("--export", action="store_true",
                    help="also (re)write trajectories.mat, covered_points.ply and covered_voxels.ply")

    rp = sub.add_parser("report", help="write RUN_DIR/report.html: scenario, summary, deployments, figures")
    rp.add_argument("run_dir", help="a results folder (holds summary.json and timeseries.csv)")
    rp.add_argument("--force", action="store_true", help="overwrite an existing report.html")

    an = sub.add_parser("animate", help="GIF of the agents over time (top and side view), or of Q on the "
                        "cross-section plane (the voxel layer containing y = 0, e.g. y = 0.5 m on a 1 m grid)")
    an.add_argument("run_dir", help="a results folder (holds summary.json and timeseries.csv)")
    an.add_argument("--cross-section", action="store_true",
                    help="animate Q on the cross-section plane from slices.npz instead (its voxel centres' y, as "
                         "in cross_section.png; default out: cross_section.gif)")
    an.add_argument("--out", default=None, help="GIF file (default: RUN_DIR/agents.gif)")
    an.add_argument("--frames", type=int, default=150, help="at most this many frames (default 150)")
    an.add_argument("--force", action="store_true", help="overwrite an existing GIF")

    ex = sub.add_parser("export-domain", help="write a scenario's domain as a mesh file ("
                        + "/".join(f[1:].upper() for f in MESH_FORMATS) + ")")
    ex.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    ex.add_argument("path", help="the mesh file; its suffix picks the format: " + ", ".join(MESH_FORMATS))
    ex.add_argument("--force", action="store_true", help="overwrite an existing file")
    return p


def _run_options(r: argparse.ArgumentParser, resume: bool) -> None:
    """The options ``run`` and ``resume`` share (``resume`` takes the seed from the run's scenario.toml)."""
    r.add_argument("--arch", default="cpu", choices=ARCHS,
                   help="Taichi backend (default cpu; cuda/vulkan fall back to the CPU with a notice; auto: the "
                        "first available of cuda, vulkan, cpu)")
    r.add_argument("--t-final", type=_positive_float("--t-final"), default=None,
                   help="simulated seconds to run to" + (" (default and lower bound: the checkpoint's scenario "
                                                         "t_final / time)" if resume else " (default: the scenario's)"))
    if not resume:
        r.add_argument("--seed", type=_seed, default=None,
                       help="the scenario's seed (feeds the disturbance models; default: the scenario's)")
    r.add_argument("--threads", type=_threads, default=None, help="CPU threads for Taichi (default: all cores)")
    if not resume:
        r.add_argument("--force", action="store_true",
                       help="reuse a results folder: delete the files an earlier run wrote there (its manifest), "
                            "never other files")
    r.add_argument("--max-memory", type=_memory, default=None,
                   help="refuse a run whose estimated peak memory exceeds this (e.g. 2GiB; default and upper "
                        "bound: the machine's available memory)")
    r.add_argument("--no-plots", action="store_true",
                   help="skip the figures and the exports (trajectories.mat, covered_*.ply)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--allow-unsafe", action="store_true",
                   help="run even if the team exceeds Theorem 4's bound (the summary says so)")
    r.add_argument("--checkpoint-every", type=_positive_float("--checkpoint-every"), default=60.0,
                   help="simulated seconds between checkpoints (default 60)")


def _cmd_run(args) -> int:
    from .domain import check_memory, check_scenario_mesh
    from .results import FolderLock, check_out_dir, default_out_dir, prepare_out_dir, record_files, \
        remove_previous_run
    from .scenario import load_scenario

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
    """Run to the scenario's t_final with checkpoints; write results (partial ones on Ctrl-C or a plug-in's
    failure: exit 130 / 1, the last checkpoint kept)."""
    from .errors import PluginError

    sc = sim.scenario
    print(f"taichi-cov: {sc.name}: {_count(sc.n_agents, 'agent')}, {sim.n_domain} domain voxels {sim.grid.shape}, "
          f"arch = {sim.arch}, t = {sim.time:g} -> {sc.t_final:g} s", file=sys.stderr)
    progress = None
    bar = None
    if not args.no_progress:
        from .progress import sim_bar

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
                             on_abandon=on_abandon)
        except KeyboardInterrupt:
            interrupted = True
            result = sim.result(complete=False)
        except PluginError as exc:  # a plug-in raised, exited, hung past the limit or returned garbage
            failure = exc
            result = sim.result(complete=False)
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
            from .export import MAT_NAME, POINTS_NAME, VOXELS_NAME, export_all
            from .plots import plot_run
            from .results import record_files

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

    from .results import atomic_write_bytes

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
    from .domain import check_memory, check_scenario_mesh
    from .results import FolderLock
    from .scenario import load_scenario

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
            raise TaichiCovError(f"{d}: no scenario.toml and {CHECKPOINT} to resume from")
        check_scenario_mesh(d / "scenario.toml", args.max_memory)
        sc = load_scenario(d / "scenario.toml")
        if args.t_final is not None:
            sc = sc.with_overrides(t_final=args.t_final)
        from .checkpoint import check_field_format, read_checkpoint, scenario_digest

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
        if not ck.is_file():
            raise TaichiCovError(f"{d}: no scenario.toml and {CHECKPOINT} to resume from")
        check_memory(sc, args.max_memory)
        from .simulation import Simulation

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


def _cmd_compare(args) -> int:
    from .studies import compare_controllers

    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    if not names:
        raise TaichiCovError("--controllers: give at least one controller name")
    from .results import FolderLock, check_out_dir

    check_out_dir(args.out)
    from .progress import say

    with FolderLock(args.out):
        compare_controllers(args.scenario, names, args.out, t_final=args.t_final, force=args.force, seed=args.seed,
                            arch=args.arch, progress=not args.no_progress, log=say)
    print(Path(args.out, "compare.md").read_text(), end="")
    return 0


def _cmd_sweep(args) -> int:
    from .results import FolderLock, check_out_dir, default_out_dir
    from .studies import SweepInterrupted, format_sweep_table, load_sweep, run_sweep

    from dataclasses import replace

    from .progress import say, task_bar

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
                             log=log, on_start=on_start, on_done=lambda line: bar["done"](line))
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

    from .progress import say, task_bar
    from .results import FolderLock, check_out_dir
    from .studies import load_study, run_study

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
            res = run_study(study, args.out, force=args.force, seed=args.seed,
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
        print(f"log-log slope along {axis}: " + ", ".join(f"{k} {v:.2f}" for k, v in sl.items()))
    print(f"wrote {args.out}")
    return 0


def _cmd_plan(args) -> int:
    from .deployment import schedule_for
    from .scenario import load_scenario, team_size_check

    sc = load_scenario(args.scenario)
    t_end = args.t_final or sc.t_final
    b = sc.battery
    print(f"{sc.name}: N = {sc.n_agents}, T* = {b.t_star:g} s, virtual deployment points every T*/N = "
          f"{b.t_star / sc.n_agents:g} s, schedule = {b.schedule}")
    print(team_size_check(sc).message)
    if sc.decay_rate or sc.decay_map:
        from .persistent import scenario_bound

        print(scenario_bound(sc).message)
    print(f"{'agent':>5s} {'battery':>7s} {'virtual':>9s} {'T_w':>7s} {'take-off':>9s} {'T_i':>7s} {'cutoff':>9s}")
    for s in schedule_for(sc, t_end):
        print(f"{s.agent:5d} {s.battery_index:7d} {s.nominal:9.1f} {s.takeoff - s.nominal:7.1f} {s.takeoff:9.1f} "
              f"{s.lifespan:7.1f} {s.cutoff:9.1f}")
    return 0


def _cmd_bound(args) -> int:
    from .bounds import bound_for

    if args.persistent is not None:
        return _cmd_bound_persistent(args)
    only = [flag for flag, v in (("--decay-rate", args.decay_rate), ("--level", args.level)) if v is not None]
    if only:
        raise ValueError(f"bound: {' and '.join(only)} appl{'y' if len(only) > 1 else 'ies'} only with "
                         "--persistent SCENARIO")
    missing = [flag for flag, v in (("--u-max", args.u_max), ("--t-star", args.t_star), ("--radius", args.radius))
               if v is None]
    if missing:
        raise ValueError(f"bound: {', '.join(missing)} required (or --persistent SCENARIO)")
    r = bound_for(args.u_max, args.t_star, args.radius)
    print(f"f = U_max T*/R_D = {r.f:.6g}")
    print(r.message)
    return 0 if r.feasible else 1


def _cmd_bound_persistent(args) -> int:
    from .persistent import scenario_bound
    from .scenario import load_scenario

    given = [flag for flag, v in (("--u-max", args.u_max), ("--t-star", args.t_star), ("--radius", args.radius))
             if v is not None]
    if given:
        raise ValueError(f"bound: {', '.join(given)} do not apply with --persistent (the scenario gives them)")
    sc = load_scenario(args.persistent)
    b = scenario_bound(sc, level=args.level, decay_rate=args.decay_rate)
    print(b.message)
    print(f"{sc.name}: N = {sc.n_agents} " + ("meets" if sc.n_agents >= b.n_min else "is below") +
          f" the persistent bound N >= {b.n_min} (necessary, not sufficient: overlap and travel raise it)")
    return 0 if sc.n_agents >= b.n_min else 1


def _cmd_scenarios(args) -> int:
    from .scenario import builtin_names, load_scenario

    rows = []
    for name in builtin_names():
        sc = load_scenario(name)
        rows.append((name, _count(sc.n_agents, "agent"), sc.domain.kind, sc.description))
    print(_aligned(("name", "team", "domain", "description"), rows))
    return 0


def _cmd_controllers(args) -> int:
    from .plugins import available

    rows = []
    for info in available():
        role, _, why = str(info.role).partition(": ")  # a plug-in that fails to load: "broken: <error>"
        rows.append((info.name, role, info.package, info.target + (f"  ({why})" if why else "")))
    print(_aligned(("name", "role", "package", "entry point"), rows))
    return 0


def _cmd_check_controller(args) -> int:
    from .checker import PluginCheckError, check_controller

    settings = None
    if args.scenario is not None:
        from .scenario import load_scenario

        settings = load_scenario(args.scenario).plugin_settings.get(args.name)
    from .checker import CALL_TIME_LIMIT

    limit = CALL_TIME_LIMIT if args.call_time_limit is None else args.call_time_limit
    try:
        check_controller(args.name, settings=settings, role=args.role, call_time_limit=limit)
    except PluginCheckError as exc:
        print(f"taichi-cov: {exc}", file=sys.stderr, flush=True)
        if exc.hung:  # a plug-in call still runs in a daemon thread: end without waiting for it
            sys.stdout.flush()
            os._exit(1)
        return 1
    print(f"controller {args.name!r}: every check passed (construction, settings, command"
          f"{', command_batch' if _has_batch(args.name) else ''} on generated views)")
    return 0


def _has_batch(name: str) -> bool:
    from .plugins import load

    return callable(getattr(load(name), "command_batch", None))


def _aligned(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    """A plain-text table: columns padded to their widest cell, the last one left free."""
    widths = [max(len(r[k]) for r in [header, *rows]) for k in range(len(header) - 1)]
    lines = ["  ".join([c.ljust(w) for c, w in zip(r[:-1], widths)] + [r[-1]]).rstrip() for r in [header, *rows]]
    return "\n".join(lines)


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
    from .animate import animate_cross_section, animate_run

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


#: mesh formats trimesh writes for a solid (its "xyz", "dict", ... are for point clouds or Python)
MESH_FORMATS = (".stl", ".obj", ".ply", ".off", ".glb", ".gltf", ".3mf", ".dae")


def _cmd_export(args) -> int:
    from .domain import build_domain
    from .scenario import load_scenario

    path = Path(args.path)
    if path.suffix.lower() not in MESH_FORMATS:
        raise TaichiCovError(f"{path}: the file name must end in one of {', '.join(MESH_FORMATS)}")
    if path.exists() and not args.force:
        raise FileExistsError(f"{path}: exists (use --force to overwrite)")
    dom = build_domain(load_scenario(args.scenario))
    dom.export(path, overwrite=args.force)
    print(args.path)
    return 0


COMMANDS = {"run": _cmd_run, "resume": _cmd_resume, "scale": _cmd_scale, "compare": _cmd_compare, "sweep": _cmd_sweep, "plan": _cmd_plan, "bound": _cmd_bound, "scenarios": _cmd_scenarios, "controllers": _cmd_controllers,
            "check-controller": _cmd_check_controller, "plot": _cmd_plot,
            "export-domain": _cmd_export, "report": _cmd_report, "animate": _cmd_animate}


def main(argv: list[str] | None = None) -> int:
    """Run one command; errors are one line on stderr and exit status 2 (``--debug``: with a traceback)."""
    import time as _time

    started = _time.perf_counter()
    args = build_parser().parse_args(argv)
    args.started = started
    verbose = args.verbose or args.debug
    log = logging.getLogger("taichi_cov")
    if verbose:
        os.environ["ENABLE_TAICHI_HEADER_PRINT"] = "1"  # read at `import taichi`, which comes later
        if not log.handlers:
            h = logging.StreamHandler(sys.stderr)
            h.setFormatter(logging.Formatter("%(message)s"))
            log.addHandler(h)
        log.setLevel(logging.DEBUG if args.debug else logging.INFO)
    with warnings.catch_warnings():
        if not verbose:
            warnings.simplefilter("ignore")
        try:
            rc = COMMANDS[args.command](args)
            sys.stdout.flush()  # here, so that a closed pipe is the BrokenPipeError below, not a message at exit
            return rc
        except KeyboardInterrupt:
            print("taichi-cov: interrupted", file=sys.stderr)
            return 130
        except BrokenPipeError:  # `taichi-cov plan | head`: the reader left; no message, no traceback at exit
            _quiet_stdout()
            return 141
        except (PluginBuildError, PluginFailure) as exc:  # a plug-in's own failure, not the user's input: exit 1
            if args.debug:
                traceback.print_exc()
            print(f"taichi-cov: error: {_one_line(exc)}", file=sys.stderr)
            return 1
        except (TaichiCovError, OSError, ValueError) as exc:
            if args.debug:
                traceback.print_exc()
            print(f"taichi-cov: error: {_one_line(exc)}", file=sys.stderr)
            return 2
        except Exception as exc:  # noqa: BLE001 - a bug: still one line, the traceback with --debug
            if args.debug:
                traceback.print_exc()
            print(f"taichi-cov: internal error: {type(exc).__name__}: {_one_line(exc)} "
                  "(run with --debug for the traceback)", file=sys.stderr)
            return 2


def _quiet_stdout() -> None:
    """Point stdout at /dev/null so that Python's flush at exit does not fail on the closed pipe again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # no real stdout (captured): nothing to quiet
        pass


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line (OSError: 'file: reason')."""
    if isinstance(exc, OSError) and exc.filename and not isinstance(exc, FileExistsError):
        msg = f"{exc.filename}: {exc.strerror or exc}"
    else:
        msg = str(exc) or type(exc).__name__
    return " ".join(msg.split())


if __name__ == "__main__":
    sys.exit(main())
