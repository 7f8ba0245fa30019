"""The one runner of every study: each task in a fresh process of its own, local or on Ray.

Taichi's runtime is per process and its arch is fixed at start-up, and a forked child of a
process running Taichi threads can deadlock, so every task runs in a freshly *spawned* process
(``multiprocessing`` "spawn" start method; on Ray a task with ``max_calls = 1``).

Local workers die with the command: each child asks the kernel for SIGKILL when its parent dies
(``prctl(PR_SET_PDEATHSIG)`` on Linux) and checks once that the parent is still the process that
started it; on other systems a watcher thread polls the parent's pid. Children ignore SIGINT:
Ctrl-C reaches the command, which kills its children and returns at once (no waiting on them).
"""
from __future__ import annotations

import ctypes
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from multiprocessing.connection import wait
from typing import Any, Callable, Iterator, Sequence

from ..errors import TaichiCovError

BACKENDS = ("local", "ray")
_SPAWN = multiprocessing.get_context("spawn")
_PR_SET_PDEATHSIG = 1
_KILL_GRACE_S = 1.0  #: after SIGTERM, seconds before a child that is still alive gets SIGKILL
RETRIES = 2  #: a task whose process could not start a thread (a loaded machine) is run again this often
_RETRY_WAIT_S = 1.0


def out_of_resources(exc: BaseException | None) -> bool:
    """Whether a task failed only because its process could not get a thread or memory (``can't start new
    thread``, EAGAIN): the machine was loaded, not the task wrong, so it is worth running again."""
    if isinstance(exc, (MemoryError, BlockingIOError)):
        return True
    return isinstance(exc, RuntimeError) and "can't start new thread" in str(exc)


@dataclass(frozen=True)
class Finished:
    """One task's outcome: its index in the task list, its return value, or the exception it raised."""

    index: int
    value: Any = None
    error: BaseException | None = None
    traceback: str = ""


def die_with_parent(parent_pid: int) -> None:
    """Make this process end when ``parent_pid`` (the process that started it) ends."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: fall back to polling below
            _poll_parent(parent_pid)
    else:
        _poll_parent(parent_pid)
    if os.getppid() != parent_pid:  # the parent died before the death signal was armed
        os._exit(1)


def _poll_parent(parent_pid: int, every_s: float = 0.5) -> None:
    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(every_s)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _child(parent_pid: int, conn, fn: Callable, args: tuple) -> None:
    """The body of one spawned worker: run ``fn(*args)`` and send back its value or its exception."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the command's to handle
    die_with_parent(parent_pid)
    try:
        msg = ("ok", fn(*args), "")
    except BaseException as exc:  # noqa: BLE001 - the command decides what a failure means
        msg = ("error", portable(exc), traceback.format_exc())
    try:
        conn.send(msg)
    except Exception as exc:  # noqa: BLE001 - e.g. an exception or value that does not pickle
        conn.send(("error", RuntimeError(f"{type(exc).__name__}: {exc} (sending the result of "
                                         f"{getattr(fn, '__name__', fn)})"), msg[2]))
    conn.close()


def portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives a pickle round trip (what the parent will do with it), else an exception of the
    nearest class that does (a TaichiCovError stays one: the CLI's exit 2), with its type and message
    (deviation 94: a worker's failure reaches the command with its real message)."""
    try:  # what unpickling does with an exception: call its class with the args of its __reduce__ (no
        # pickle.loads here: nothing in the package unpickles, tests/unit/test_no_pickle_loads.py)
        rebuild, args = exc.__reduce_ex__(pickle.HIGHEST_PROTOCOL)[:2]
        rebuild(*args)
        pickle.dumps(exc)  # and every member pickles
        return exc
    except Exception:  # noqa: BLE001 - any class whose __init__ does not take its args back
        kind = TaichiCovError if isinstance(exc, TaichiCovError) else RuntimeError
        return kind(f"{type(exc).__name__}: {exc}")


def _stop(procs) -> None:
    """SIGTERM every live child, SIGKILL the ones still alive after a short grace, reap them all."""
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + _KILL_GRACE_S
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join()


def run_local(fn: Callable, tasks: Sequence[tuple], workers: int = 1, retries: int = RETRIES) -> Iterator[Finished]:
    """``fn(*task)`` for every task, ``workers`` fresh spawned processes at a time, yielded as they finish.

    A task that fails because its process ran out of threads or memory (:func:`out_of_resources`) is
    run again, at most ``retries`` times, after a short wait. Stopping the iteration early (an exception
    in the caller, Ctrl-C, ``close()``) kills the running children before it returns.
    """
    if workers < 1:
        raise ValueError(f"workers = {workers}: must be >= 1")
    queue = list(enumerate(tasks))[::-1]
    args_of = dict(queue)
    tries = {k: 0 for k in args_of}
    running: dict = {}  # recv connection -> (index, process)
    try:
        while queue or running:
            while queue and len(running) < workers:
                k, args = queue.pop()
                recv, send = _SPAWN.Pipe(duplex=False)
                p = _SPAWN.Process(target=_child, args=(os.getpid(), send, fn, tuple(args)), daemon=True,
                                   name=f"taichi-cov-task-{k}")
                p.start()
                send.close()
                running[recv] = (k, p)
            for conn in wait(list(running)):
                k, p = running.pop(conn)
                try:
                    status, value, tb = conn.recv()
                except (EOFError, OSError):  # the child died without a word
                    p.join()
                    err = RuntimeError(f"worker process {p.pid} died (exit code {p.exitcode})")
                    yield Finished(k, error=err)
                    continue
                except Exception as exc:  # noqa: BLE001 - what it sent does not unpickle here
                    p.join()
                    yield Finished(k, error=RuntimeError(f"the result of worker process {p.pid} could not be "
                                                         f"read: {type(exc).__name__}: {exc}"))
                    continue
                finally:
                    conn.close()
                p.join()
                if status != "ok" and out_of_resources(value) and tries[k] < retries:
                    tries[k] += 1
                    time.sleep(_RETRY_WAIT_S)
                    queue.append((k, args_of[k]))
                    continue
                yield Finished(k, value=value) if status == "ok" else Finished(k, error=value, traceback=tb)
    finally:
        _stop([p for _, p in running.values()])
        for conn in running:
            conn.close()


def require_ray():
    """The ``ray`` module, or a clear error saying how to install it."""
    try:
        import ray
    except ImportError:
        raise TaichiCovError("the Ray backend needs Ray: pip install -e '.[distributed]'") from None
    return ray


def run_ray(fn: Callable, tasks: Sequence[tuple], num_cpus: float = 1, num_gpus: float = 0,
            address: str | None = None, check_cluster: Callable[[list[dict]], None] | None = None
            ) -> Iterator[Finished]:
    """``fn(*task)`` as one Ray task each (a fresh worker process per task, ``max_calls = 1``), as they finish.

    Starts Ray (at ``address``, or a local one) unless it is already running, and shuts down what
    it started. ``check_cluster`` is called with the live nodes' resources before any task is sent.
    Tasks not finished when the iteration stops are cancelled.
    """
    ray = require_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    pending: dict = {}
    try:
        if check_cluster is not None:
            check_cluster([n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")])
        remote = ray.remote(num_cpus=num_cpus, num_gpus=num_gpus, max_calls=1)(fn)
        pending = {remote.remote(*args): k for k, args in enumerate(tasks)}
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            k = pending.pop(ref)
            try:
                yield Finished(k, value=ray.get(ref))
            except Exception as exc:  # noqa: BLE001 - e.g. the task raised or its worker died
                yield Finished(k, error=exc)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


def run_tasks(fn: Callable, tasks: Sequence[tuple], backend: str = "local", workers: int = 1,
              **ray_options) -> Iterator[Finished]:
    """Dispatch to :func:`run_local` (``workers`` at a time) or :func:`run_ray` (``ray_options``)."""
    if backend not in BACKENDS:
        raise TaichiCovError(f"--backend = {backend!r}: must be one of {', '.join(BACKENDS)}")
    if not tasks:
        return iter(())
    if backend == "ray":
        return run_ray(fn, tasks, **ray_options)
    return run_local(fn, tasks, workers)


def run_all(fn: Callable, tasks: Sequence[tuple], backend: str = "local", on_done: Callable | None = None,
            on_fail: Callable | None = None, **options) -> list:
    """Every task's value in task order; the first failure is raised as it was raised in its process.

    ``on_done(index, value)`` is called as each task finishes (progress, keeping what finished);
    ``on_fail(index, error)`` once, for the failure about to be raised."""
    out: list = [None] * len(tasks)
    it = run_tasks(fn, tasks, backend, **options)
    try:
        for fin in it:
            if fin.error is not None:
                if on_fail is not None:
                    on_fail(fin.index, fin.error)
                raise fin.error
            out[fin.index] = fin.value
            if on_done is not None:
                on_done(fin.index, fin.value)
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()
    return out
