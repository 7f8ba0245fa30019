"""The ``taichi-cov`` command line: a thin layer over the Python API.

One module per command group (:mod:`.run`, :mod:`.studies`, :mod:`.inspect`, :mod:`.figures`) over one parser
(:mod:`.options`); :func:`main` dispatches and turns every error into one line. The top room: it may import
everything, and nothing imports it.
"""
from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import traceback
import warnings

from ..errors import PluginBuildError, PluginFailure, TaichiCovError, counts_sigint
from .figures import _cmd_animate, _cmd_export, _cmd_plot, _cmd_report
from .inspect import _cmd_bound, _cmd_check_controller, _cmd_controllers, _cmd_plan, _cmd_scenarios
from .options import _one_line, build_parser
from .run import _cmd_resume, _cmd_run
from .studies import _cmd_compare, _cmd_scale, _cmd_sweep

#: what the suite and scripts import from the command line (the rest lives in its command group's module)
from .options import MESH_FORMATS  # noqa: E402
from .run import CHECKPOINT, OLD_CHECKPOINT, run_summary_text  # noqa: E402

__all__ = ["CHECKPOINT", "MESH_FORMATS", "OLD_CHECKPOINT", "build_parser", "main", "run_summary_text"]

COMMANDS = {"run": _cmd_run, "resume": _cmd_resume, "scale": _cmd_scale, "compare": _cmd_compare, "sweep": _cmd_sweep, "plan": _cmd_plan, "bound": _cmd_bound, "scenarios": _cmd_scenarios, "controllers": _cmd_controllers,
            "check-controller": _cmd_check_controller, "plot": _cmd_plot,
            "export-domain": _cmd_export, "report": _cmd_report, "animate": _cmd_animate}


def main(argv: list[str] | None = None) -> int:
    """Run one command; errors are one line on stderr and exit status 2 (``--debug``: with a traceback).

    As the ``taichi-cov`` command (``argv`` None: the console script, ``python -m taichi_cov.cli``) the
    process ends after its results even where a plug-in left threads running (:func:`_end_despite_threads`)."""
    from ..files.guards import set_memory_limit

    args_given = argv is not None
    try:
        rc = _main(argv)
    finally:
        set_memory_limit(None)  # the process's read limit is one command's (in-process callers run many)
    if not args_given:
        _end_despite_threads(rc)
    return rc


def _end_despite_threads(rc: int) -> None:
    """Exit now, after flushing, when threads other than the main one that are not daemons are still
    alive (a plug-in's constructor may start one: the interpreter would wait for it forever after the
    results are written); one line on stderr names them (issue 31, docs/deviations.md 93)."""
    import threading

    left = [t for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive() and not t.daemon]
    if not left:
        return
    names = ", ".join(sorted(t.name for t in left))
    print(f"taichi-cov: note: ending the process after its results; a plug-in left {len(left)} non-daemon "
          f"thread(s) running: {names}", file=sys.stderr)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    logging.shutdown()
    os._exit(rc)


def _main(argv: list[str] | None) -> int:
    import time as _time

    from ..files.guards import set_memory_limit

    started = _time.perf_counter()
    args = build_parser().parse_args(argv)
    set_memory_limit(getattr(args, "max_memory", None))  # every file this command reads is held to it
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
    with warnings.catch_warnings(), _counted_ctrl_c():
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
            where = ""
            if isinstance(exc, OSError) and not exc.filename:  # e.g. [Errno 28] from a write: say which folder
                folder = getattr(args, "out", None) or getattr(args, "run_dir", None)
                where = f" (writing into {folder})" if folder else ""
            print(f"taichi-cov: error: {_one_line(exc)}{where}", file=sys.stderr)
            return 2
        except Exception as exc:  # noqa: BLE001 - a bug: still one line, the traceback with --debug
            if args.debug:
                traceback.print_exc()
            print(f"taichi-cov: internal error: {type(exc).__name__}: {_one_line(exc)} "
                  "(run with --debug for the traceback)", file=sys.stderr)
            return 2


@contextlib.contextmanager
def _counted_ctrl_c():
    """While inside: Ctrl-C's default handler, counting (deviation 95), so that a KeyboardInterrupt a plug-in
    raises itself is told from the user's Ctrl-C; left alone where SIGINT has another handler or is ignored."""
    previous = None
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        previous = signal.signal(signal.SIGINT, counts_sigint(signal.default_int_handler))
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


def _quiet_stdout() -> None:
    """Point stdout at /dev/null so that Python's flush at exit does not fail on the closed pipe again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # no real stdout (captured): nothing to quiet
        pass


