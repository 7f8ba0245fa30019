"""Progress bars (tqdm) on stderr for a run's simulated time and for a study's runs: one look for every command."""
from __future__ import annotations

import sys
from typing import Callable

RUN_FORMAT = "{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}{postfix}]"


def sim_bar(t_final: float, t_now: float = 0.0, desc: str | None = None):
    """A bar over simulated seconds and the ``progress`` callback ``Simulation.run`` takes; call ``bar.close()``.

    It says "compiling" until the first step is done (Taichi compiles its kernels there: seconds), then the
    time left from the rate since that first report, not since the start (which counted the compile and
    showed an ETA of hours at first)."""
    import time as _time

    from tqdm import tqdm

    bar = tqdm(total=round(t_final, 3), initial=round(t_now, 3), unit="sim s", file=sys.stderr, desc=desc,
               dynamic_ncols=True, bar_format=RUN_FORMAT, postfix="compiling")
    first: list[float] = []  # (wall clock, simulated time) at the first report: after the first step

    def progress(s) -> None:
        now = _time.perf_counter()
        bar.n = round(s.time, 3)
        sps = s.steps / s.wall_seconds if s.wall_seconds > 0 else 0.0
        if not first:
            first[:] = [now, s.time]
        done = s.time - first[1]
        left = "?" if done <= 0 else tqdm.format_interval(max(0.0, t_final - s.time) * (now - first[0]) / done)
        bar.set_postfix_str(f"ETA {left}, covered {s.covered_fraction:.1%}, E red. {s.error_reduction:.1%}, "
                            f"{sps:.0f} steps/s", refresh=True)

    return bar, progress


def task_bar(total: int, unit: str, desc: str | None = None, enabled: bool = True):
    """A bar over a study's runs (or points) and a callback ``done(label)`` that ticks it; ``bar.close()``."""
    if not enabled:
        class _Off:
            def close(self) -> None:
                pass

        return _Off(), lambda label="": None
    from tqdm import tqdm

    bar = tqdm(total=total, unit=unit, file=sys.stderr, desc=desc, dynamic_ncols=True)

    def done(label: str = "") -> None:
        if label:
            bar.set_postfix_str(label[:60], refresh=False)
        bar.update(1)

    return bar, done


def say(msg: str) -> None:
    """One ``taichi-cov:`` line on stderr (start lines, notices)."""
    print(f"taichi-cov: {msg}", file=sys.stderr, flush=True)


Callback = Callable[[str], None]
