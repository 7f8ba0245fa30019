"""Shared pieces of the security tests (issue 24): a hostile plug-in, the CasADi command payload, small scenarios.

``hostile_env`` (conftest.py): an environment for ``taichi-cov`` subprocesses that sees this worktree and
the plug-in ``test_hostile`` (a ``*.dist-info`` with an entry point on PYTHONPATH; this test process sees it
too). Its ``[settings.test_hostile]`` say what it does after ``after`` calls: ``swallow`` (sleeps in a loop
that catches every BaseException: the time limit's SIGALRM and Ctrl-C's KeyboardInterrupt too),
``cancel_alarm`` (switches the SIGALRM timer off, then sleeps), ``exit`` (``sys.exit(0)``), ``exit_msg``
(``SystemExit("bye")``), ``custom`` (a custom BaseException), ``interrupt`` (its own KeyboardInterrupt),
``ctor_exit`` (``sys.exit(3)`` in the constructor), ``ctor_interrupt`` (KeyboardInterrupt in the constructor),
``ctor_sleep`` (writes ``marker`` and sleeps 120 s in the constructor), ``ctor_thread`` (a non-daemon thread
started in the constructor); first it writes ``marker``.
"""
from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "system"))

from small_scenarios import LOCAL_PAIR, small_toml  # noqa: E402

HOSTILE_PLUGIN = '''
"""test_hostile: hovers and turns, then misbehaves after `after` calls."""
import signal
import sys
import time
from pathlib import Path

import numpy as np


class Custom(BaseException):
    """Not an Exception: a plug-in's own BaseException."""


class HostileLaw:
    role = "local"

    def __init__(self, spec, settings=None):
        s = dict(settings or {})
        self.action = str(s.get("action", "none"))
        self.after = int(s.get("after", 0))
        self.marker = str(s.get("marker", ""))
        self.calls = 0
        if self.action == "ctor_exit":
            sys.exit(3)
        if self.action == "ctor_thread":  # a non-daemon thread that outlives the run
            import threading

            threading.Thread(target=time.sleep, args=(3600,), name="hostile-sleeper").start()
        if self.action == "ctor_interrupt":
            raise KeyboardInterrupt("the plug-in's own")
        if self.action == "ctor_sleep":
            if self.marker:
                Path(self.marker).write_text("constructing")
            time.sleep(120)

    def command(self, view):
        self.calls += 1
        if self.action != "none" and self.calls > self.after:
            if self.marker:
                Path(self.marker).write_text(str(getattr(view, "agent", 0)))
            if self.action == "swallow":
                while True:
                    try:
                        time.sleep(0.05)
                    except BaseException:  # noqa: BLE001 - hostile on purpose
                        pass
            if self.action == "cancel_alarm":
                signal.setitimer(signal.ITIMER_REAL, 0)
                while True:
                    time.sleep(0.05)
            if self.action == "exit":
                sys.exit(0)
            if self.action == "exit_msg":
                raise SystemExit("bye")
            if self.action == "custom":
                raise Custom("custom base exception")
            if self.action == "interrupt":
                raise KeyboardInterrupt("the plug-in's own")
        return np.array([0.0, 0.0, 0.0, 0.2])
'''

def local_scenario(local: str = "gradient", limit: float | None = None, settings: str = "") -> str:
    """A small local-protocol scenario text (2 agents, 6 m hemisphere, 0.5 m voxels)."""
    controllers = f'[controllers]\nlocal = "{local}"\n' + ("" if limit is None else f"call_time_limit = {limit}\n")
    return small_toml("hostile", "local", agents=LOCAL_PAIR, extra=controllers + settings)


def jit_payload(marker: Path) -> dict:
    """CasADi options that run a shell command (here: one that only creates ``marker``) when they reach it."""
    return {"jit": True, "compiler": "shell", "jit_options": {"compiler": f"touch {marker};", "verbose": False}}


def toml_table(name: str, table: dict) -> str:
    import tomli_w

    return tomli_w.dumps({"settings": {name: table}})


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "taichi_cov.cli", *args]
