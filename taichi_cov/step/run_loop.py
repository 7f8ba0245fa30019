"""Orchestration: the run loop around :meth:`Simulation.step` — checkpoint cadence, Ctrl-C, the last
consistent state, and the watchdog that stops a plug-in the time limit cannot (issue 24).

The functions take the :class:`~taichi_cov.step.simulation.Simulation` (``sim``) they drive; this module
is imported by it, never the other way round.
"""
from __future__ import annotations

import signal
import threading
import time as _time
from pathlib import Path
from typing import Callable

from .plugin_calls import PluginCaller, when, whose
from ..errors import counts_sigint
from ..files.results import RunResult
from .run_state import growing
from .run_summary import result_from_state

#: seconds a plug-in call may run past ``call_time_limit``, or go on after a second Ctrl-C, before the
#: watchdog ends the process (exit 1, partial results of the last checkpoint): issue 24
WATCHDOG_GRACE = 2.0


class Watchdog:
    """A daemon thread that stops a plug-in from outside its reach (issue 24).

    SIGALRM (``call_time_limit``) and the second Ctrl-C raise inside the plug-in, which can catch
    BaseException or cancel the timer. The watchdog reads only the wall clock: when one plug-in call
    of ``caller`` has run WATCHDOG_GRACE seconds past ``limit``, or is still running WATCHDOG_GRACE
    seconds after a second Ctrl-C (:attr:`forced_at`), it calls ``fire(message)`` (which writes the
    partial results of the last consistent state) and ends the process with ``os._exit(1)``.
    ``sim_time()`` gives the simulated time for the message.
    """

    def __init__(self, caller: PluginCaller, limit: float | None, sim_time: Callable[[], float],
                 fire: Callable[[str], None]) -> None:
        self.caller, self.limit, self.sim_time, self.fire = caller, limit, sim_time, fire
        self.forced_at: float | None = None  # time.monotonic() of the second Ctrl-C in run()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="taichi-cov-watchdog", daemon=True)

    def __enter__(self) -> "Watchdog":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()

    def _watch(self) -> None:
        caller, limit = self.caller, self.limit
        while not self._done.wait(0.05):
            started, forced, now = caller.call_started, self.forced_at, _time.monotonic()
            if started is None or self._done.is_set():
                continue
            call = caller.call_what
            what = f"controller {call[0]!r} ({whose(call[1], call[2])})" if call else "a controller plug-in"
            at = when(call[3], call[4]) if call else f"at t = {self.sim_time():g} s"  # as the time-out's message
            if limit is not None and now - started > limit + WATCHDOG_GRACE:
                msg = (f"{what} did not return within controllers.call_time_limit = {limit:g} s (and "
                       f"{WATCHDOG_GRACE:g} s more) {at}: it ignores the time limit; stopped")
            elif forced is not None and now - max(forced, started) > WATCHDOG_GRACE:
                msg = f"{what} did not stop within {WATCHDOG_GRACE:g} s of the second Ctrl-C {at}; stopped"
            else:
                continue
            caller.abandoned = True
            try:
                self.fire(msg)
            except BaseException as exc:  # noqa: BLE001 - the process ends either way; say what went wrong
                stderr(f"taichi-cov: error: {msg}; writing partial results failed: {type(exc).__name__}: {exc}")
            finally:
                import os
                import sys

                for stream in (sys.stdout, sys.stderr):
                    try:
                        stream.flush()
                    except Exception:  # noqa: BLE001
                        pass
                os._exit(1)


def stderr(text: str) -> None:
    """Write a line to stderr's file descriptor directly (from the watchdog thread too), never raising."""
    import os
    import sys

    try:
        os.write(sys.stderr.fileno(), (text + "\n").encode("utf-8", "replace"))
    except (OSError, ValueError, AttributeError):
        pass


def write_checkpoint(sim: "Simulation", path: str | Path) -> dict:
    """:meth:`Simulation.checkpoint`, returning the state it wrote (``run`` keeps it as its last consistent
    state); the time it took is added to ``sim.checkpoint_seconds``."""
    t0 = _time.perf_counter()
    st = sim.state_dict()
    write_state(sim, path, st)
    sim.checkpoint_seconds += _time.perf_counter() - t0
    return st


def write_state(sim: "Simulation", path: str | Path, st: dict) -> None:
    """Write the checkpoint of state ``st`` (from :meth:`Simulation.state_dict`) to ``path``: first the growing
    lists' records up to its lengths appended to the log beside it and fsynced, then the checkpoint with the
    log's mark, atomically (deviation 100: a kill between the two leaves the previous checkpoint, whose mark
    the log is cut back to on resume)."""
    from ..files.checkpoint import write_checkpoint as write
    from ..files.run_logs import RunLog, log_path

    log, where = sim._run_log, log_path(path)
    if log is None or log.path != where:
        log = sim._run_log = RunLog(where, sim.scenario_digest)
    mark, flush_log = log.prepare(growing(sim), st["grown"])
    chain = field_chain(sim, path)
    state = {**st, "log": mark}
    flushes = [flush_log]
    if chain.inline(st["field"]):
        chain.drop()
    else:  # a big field: the blocks changed since the last checkpoint, in a file of its chain (deviation 117)
        state["field"], flush_field = chain.prepare(st["field"])
        flushes.append(flush_field)
    # the log's chunk and the field's file are written and fsynced in threads beside the checkpoint's own write,
    # and joined before its rename: the fsyncs overlap, the order on disk is kept (deviation 119)
    with Beside(flushes) as beside:
        write(path, state, sim.scenario_digest, before_rename=beside.join)
    chain.commit()


class Beside:
    """Run functions (file writes) in threads beside the caller's work; :meth:`join` waits for them and raises
    the first one's error. Leaving the ``with`` block joins them too (a failed caller's error is the one raised)."""

    def __init__(self, fns: list) -> None:
        self._errors: list[BaseException] = []
        self._threads = [threading.Thread(target=self._run, args=(f,), name="taichi-cov-checkpoint-io", daemon=True)
                         for f in fns]

    def _run(self, fn) -> None:
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - raised again in the caller's thread by join
            self._errors.append(exc)

    def __enter__(self) -> "Beside":
        for t in self._threads:
            t.start()
        return self

    def join(self) -> None:
        for t in self._threads:
            t.join()
        if self._errors:
            raise self._errors[0]

    def __exit__(self, kind, exc, tb) -> None:
        for t in self._threads:
            t.join()
        if kind is None and self._errors:
            raise self._errors[0]


def field_chain(sim: "Simulation", path: str | Path) -> "FieldChain":
    """The simulation's writer of the field chain beside the checkpoint ``path`` (made on first use)."""
    from ..files.field_chain import FieldChain, block_offsets

    chain = sim._field_chain
    if chain is None or chain.path != Path(path):
        chain = sim._field_chain = FieldChain(path, sim.scenario_digest, block_offsets(sim.field.layout.cells))
    return chain


def run(sim: "Simulation", t_final: float | None = None,
        progress: Callable[["Simulation"], None] | None = None,
        progress_every: float = 1.0, checkpoint_path: str | Path | None = None,
        checkpoint_every: float | None = None, on_interrupt: Callable[[], None] | None = None,
        on_abandon: Callable[[RunResult, str], None] | None = None, streamed: bool = False) -> RunResult:
    """:meth:`Simulation.run` (its docstring says what each argument does)."""
    t_end = sim.scenario.t_final if t_final is None else float(t_final)
    n_total = int(round((t_end - sim.time) / sim.dt))
    ck_steps = None
    if checkpoint_path is not None and checkpoint_every:
        ck_steps = max(1, int(round(checkpoint_every / sim.dt)))
    last_progress = _time.perf_counter()
    stop = {"now": False, "defer": False}
    last = {"state": None, "on_disk": False}  # the last consistent state and whether it is on disk, for the watchdog

    def abandon(message: str) -> None:  # in the watchdog thread; the main thread is inside a plug-in
        st = last["state"]
        if st is None:
            stderr(f"taichi-cov: error: {message}")
            return
        if checkpoint_path is not None and not last["on_disk"]:
            write_state(sim, checkpoint_path, st)
        result = result_from_state(sim, st, message)
        if on_abandon is not None:
            on_abandon(result, message)
        else:
            stderr(f"taichi-cov: error: {message}")

    watchdog = Watchdog(sim.plugins, sim.scenario.call_time_limit, lambda: sim.time, abandon)

    def on_sigint(signum, frame) -> None:  # first: stop between steps; second: stop now
        if stop["now"] and not stop["defer"]:
            watchdog.forced_at = _time.monotonic()  # the watchdog ends a plug-in that swallows this
            raise KeyboardInterrupt
        if stop["now"]:  # writing a checkpoint or putting the last one back: not to be torn itself
            return
        stop["now"] = True
        if on_interrupt is not None:
            on_interrupt()

    previous = None
    main = threading.current_thread() is threading.main_thread()
    if main and signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:  # one ignoring it (a worker) still does
        previous = signal.signal(signal.SIGINT, counts_sigint(on_sigint))  # deviation 95: a counted Ctrl-C
    consistent, on_disk = None, False  # the last consistent state; whether checkpoint_path holds it
    try:
        with sim.plugins.time_limit(), watchdog:
            consistent = sim.state_dict()
            last["state"] = consistent
            for _ in range(max(0, n_total)):
                if stop["now"]:
                    if checkpoint_path is not None:
                        stop["defer"] = True
                        sim.checkpoint(checkpoint_path)
                    raise KeyboardInterrupt
                try:
                    sim.step(1)
                except BaseException:
                    stop["defer"] = True
                    sim.set_state(consistent)
                    if checkpoint_path is not None and not on_disk:
                        sim.checkpoint(checkpoint_path)
                    raise
                if ck_steps is not None and sim.steps % ck_steps == 0:
                    stop["defer"] = True  # a second Ctrl-C meanwhile stops right after it
                    consistent, on_disk = write_checkpoint(sim, checkpoint_path), True
                    last.update(state=consistent, on_disk=True)
                    stop["defer"] = False
                if progress is not None and _time.perf_counter() - last_progress >= progress_every:
                    progress(sim)
                    last_progress = _time.perf_counter()
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    if progress is not None:
        progress(sim)
    # the last consistent state (a copy of the field's words) is not needed past the loop: let it go before
    # the result reads Q, so the end of a run holds the field and one chunk only (deviation 126)
    consistent = None
    last["state"] = None
    return sim.result(streamed=streamed)
