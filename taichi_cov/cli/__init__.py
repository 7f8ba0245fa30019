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
            print(f"taichi-cov: error: {_one_line(exc)}", file=sys.stderr)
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


