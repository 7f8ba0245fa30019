"""The waypoint plans (agent, time, cube, target, arrival yaw) of experiment and hemisphere-10 are the
ones recorded on the code before planning read per-cube sums by block (tests/data/plans-*.npz, made
with benchmarks/record_plans.py on main at 43b3f80): same cubes, bitwise the same targets and yaws.

The closed loop amplifies a last-bit difference into other plans within a few minutes of flight, and
NumPy's float64 sin/cos/exp/log differ in the last bit between its AVX-512 code and glibc's libm (its
code elsewhere): so the old code's plans are recorded once per floating-point platform
(:func:`float_platform`), each on a machine of that platform, and a machine compares with its own.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def float_platform() -> str:
    """'avx512' where NumPy runs its AVX-512 (SKX) code for float64 transcendentals, else 'baseline'."""
    from numpy._core._multiarray_umath import __cpu_features__

    return "avx512" if __cpu_features__.get("AVX512_SKX") else "baseline"


def _record():
    spec = importlib.util.spec_from_file_location("record_plans", ROOT / "benchmarks" / "record_plans.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.record


def _check(name: str, data: str, t_final: float) -> None:
    path = ROOT / "tests" / "data" / f"{data}.{float_platform()}.npz"
    if not path.exists():
        pytest.skip(f"no plans of the old code recorded on this floating-point platform ({float_platform()}): "
                    f"record them with benchmarks/record_plans.py on 43b3f80 into {path.name}")
    want = np.load(path)
    got = _record()(name, t_final)
    n = int(np.count_nonzero(want["time"] <= t_final + 1e-9))
    assert n > 20 and len(got["agent"]) == n
    for key in ("agent", "time", "cube", "target", "target_yaw"):
        np.testing.assert_array_equal(got[key], want[key][:n], err_msg=key)


def test_the_recordings_of_the_two_platforms_differ_where_the_loop_amplifies_the_last_bit():
    """Why there are two recordings: the same old code gives other plans from some point on (not at once:
    both start with the same plans, so neither is broken)."""
    a, b = (np.load(ROOT / "tests" / "data" / f"plans-hemisphere-10-1200s.{p}.npz") for p in ("avx512", "baseline"))
    n = min(len(a["time"]), len(b["time"]))
    same = (a["agent"][:n] == b["agent"][:n]) & (a["time"][:n] == b["time"][:n]) & (a["cube"][:n] == b["cube"][:n])
    first = int(np.argmin(same)) if not same.all() else n
    assert 50 < first < n


def test_hemisphere_10_plans_of_the_first_200_s_are_the_recorded_ones():
    _check("hemisphere-10", "plans-hemisphere-10-1200s", 200.0)


@pytest.mark.slow
@pytest.mark.parametrize("name,data,t_final", [("experiment", "plans-experiment-600s", 600.0),
                                               ("hemisphere-10", "plans-hemisphere-10-1200s", 1200.0)])
def test_whole_run_plans_are_the_recorded_ones(name, data, t_final):
    _check(name, data, t_final)
