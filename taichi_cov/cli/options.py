"""The command line's parser: every subcommand, its options and their types (each bad value one line
naming the flag and its range, before any work)."""
from __future__ import annotations

import argparse

from ..scenario.schema import CALL_TIME_LIMIT_RANGE
from ..step.arch import ARCHS


_UNITS = {"": 1, "b": 1, "k": 1024, "kb": 1000, "kib": 1024, "m": 1024 ** 2, "mb": 1000 ** 2, "mib": 1024 ** 2,
          "g": 1024 ** 3, "gb": 1000 ** 3, "gib": 1024 ** 3, "t": 1024 ** 4, "tb": 1000 ** 4, "tib": 1024 ** 4}
DESCRIPTION = ("Simulate battery-limited quadrotor teams covering a 3-D volume (Bentz, Hoang & Panagou). "
               "Start with: taichi-cov run demo")


def _batch(s: str) -> int | None:
    """``sweep --batch``: auto (None), off (1: a process per run) or the most runs a batch holds (deviation 103)."""
    if s == "auto":
        return None
    if s == "off":
        return 1
    if s.isdigit() and 1 <= int(s) <= 10_000:
        return int(s)
    raise argparse.ArgumentTypeError(f"--batch = {s!r}: must be auto, off or an integer from 1 to 10000 "
                                     "(the most runs one batch holds)")


def _positive_float(name: str, most: float | None = None, low: float = 0.0):
    """An argparse type: a finite number > ``low`` (>= it when ``low`` > 0) and, with ``most``, at most it."""
    def conv(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {s!r}: must be a number > 0") from None
        if not v > 0 or v != v or v == float("inf"):
            raise argparse.ArgumentTypeError(f"{name} = {s!r}: must be a finite number > 0")
        if most is not None and not low <= v <= most:
            raise argparse.ArgumentTypeError(f"{name} = {s!r}: must be in [{low:g}, {most:g}]")
        return v
    return conv


#: largest --checkpoint-every [s] (docs/deviations.md 92): a century of simulated time, past any run's t_final
MAX_CHECKPOINT_EVERY = 3.2e9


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
    """``--threads`` at most a small multiple of the CPU count (taichi_cov.step.arch.check_threads), before any work."""
    from ..step.arch import check_threads

    check_threads(threads)


_seed = _int_at_least("--seed", 0)


def _memory(s: str) -> float:
    """``2GiB``, ``512MB``, ``1.5G``, ``100000000`` (bytes): binary units for K/M/G/T and KiB..., decimal for KB..."""
    import re

    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", s)
    unit = m.group(2).lower() if m else None
    import math

    v = float(m.group(1)) * _UNITS[unit] if m is not None and unit in _UNITS else math.nan
    if not (v > 0 and math.isfinite(v)):  # 1e400GiB is inf, refused like inf
        raise argparse.ArgumentTypeError(f"--max-memory = {s!r}: must be a finite size > 0 such as 2GiB, 512MB "
                                         "or 1.5G")
    return v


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
    from .. import __version__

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
    sw.add_argument("--batch", type=_batch, default=None, metavar="auto|off|N",
                    help="local backend: runs that differ only in seed (or disturbances) run as one batch in one "
                    "process, each bitwise its run alone; auto (default): up to 32 a batch, split over the "
                    "workers; off: a process per run; N: at most N a batch")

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
    ck.add_argument("--call-time-limit", type=_positive_float("--call-time-limit", CALL_TIME_LIMIT_RANGE[1],
                                                              CALL_TIME_LIMIT_RANGE[0]), default=None, metavar="SECONDS",
                    help="seconds each call of the plug-in may take (default 10; a call past it is a problem)")

    pl = sub.add_parser("plot", help="(re)draw the figures of a results folder")
    pl.add_argument("run_dir", help="a results folder (holds summary.json)")
    _reader_memory(pl)
    pl.add_argument("--export", action="store_true",
                    help="also (re)write trajectories.mat, covered_points.ply and covered_voxels.ply")

    rp = sub.add_parser("report", help="write RUN_DIR/report.html: scenario, summary, deployments, figures")
    rp.add_argument("run_dir", help="a results folder (holds summary.json and timeseries.csv)")
    rp.add_argument("--force", action="store_true", help="overwrite an existing report.html")
    _reader_memory(rp)

    an = sub.add_parser("animate", help="GIF of the agents over time (top and side view), or of Q on the "
                        "cross-section plane (the voxel layer containing y = 0, e.g. y = 0.5 m on a 1 m grid)")
    an.add_argument("run_dir", help="a results folder (holds summary.json and timeseries.csv)")
    an.add_argument("--cross-section", action="store_true",
                    help="animate Q on the cross-section plane from slices.npz instead (its voxel centres' y, as "
                         "in cross_section.png; default out: cross_section.gif)")
    an.add_argument("--out", default=None, help="GIF file (default: RUN_DIR/agents.gif)")
    an.add_argument("--frames", type=int, default=150, help="at most this many frames (default 150)")
    an.add_argument("--force", action="store_true", help="overwrite an existing GIF")
    _reader_memory(an)

    ex = sub.add_parser("export-domain", help="write a scenario's domain as a mesh file ("
                        + "/".join(f[1:].upper() for f in MESH_FORMATS) + ")")
    ex.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    ex.add_argument("path", help="the mesh file; its suffix picks the format: " + ", ".join(MESH_FORMATS))
    ex.add_argument("--force", action="store_true", help="overwrite an existing file")
    return p


def _reader_memory(p: argparse.ArgumentParser) -> None:
    """``--max-memory`` of a command that reads a results folder: what its files may take once read."""
    p.add_argument("--max-memory", type=_memory, default=None,
                   help="refuse files that would take more than this once read (from their headers; e.g. 2GiB; "
                        "default and upper bound: the machine's available memory)")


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
    r.add_argument("--checkpoint-every", type=_positive_float("--checkpoint-every", MAX_CHECKPOINT_EVERY),
                   default=60.0,
                   help="simulated seconds between checkpoints (default 60)")

MESH_FORMATS = (".stl", ".obj", ".ply", ".off", ".glb", ".gltf", ".3mf", ".dae")

def _one_line(exc: BaseException) -> str:
    """An exception's message on one line (OSError: 'file: reason')."""
    if isinstance(exc, OSError) and exc.filename and not isinstance(exc, FileExistsError):
        msg = f"{exc.filename}: {exc.strerror or exc}"
    else:
        msg = str(exc) or type(exc).__name__
    return " ".join(msg.split())
