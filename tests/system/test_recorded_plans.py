"""The waypoint plans (agent, time, cube, target, arrival yaw) of experiment and hemisphere-10 are the
recorded ones (tests/data/plans-*.npz, made with benchmarks/record_plans.py): same cubes, bitwise the
same targets and yaws.

One recording per scenario, for every machine (issue 34): the decision path computes its sin, cos, atan2,
acos, exp, log and cube roots with :mod:`geometry.portable` (in kernels ``portable_ti``), not with NumPy's
SIMD code or the platform libm, whose last bits differ between machines and which the closed loop used to
turn into other plans within minutes (there were two recordings, ``.avx512`` and ``.baseline``, before).
Recorded on the issue-34 branch; re-record (``python benchmarks/record_plans.py NAME T OUT``) when a change
of the arithmetic is meant to change the plans.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _record():
    spec = importlib.util.spec_from_file_location("record_plans", ROOT / "benchmarks" / "record_plans.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.record


def _check(name: str, data: str, t_final: float) -> None:
    want = np.load(ROOT / "tests" / "data" / f"{data}.npz")
    got = _record()(name, t_final)
    n = int(np.count_nonzero(want["time"] <= t_final + 1e-9))
    assert n > 20 and len(got["agent"]) == n
    for key in ("agent", "time", "cube", "target", "target_yaw"):
        np.testing.assert_array_equal(got[key], want[key][:n], err_msg=key)


def test_there_is_one_recording_per_scenario_for_every_machine():
    assert not list((ROOT / "tests" / "data").glob("plans-*.*.npz"))  # no per-platform pairs any more
    for data in ("plans-experiment-600s", "plans-hemisphere-10-1200s"):
        assert (ROOT / "tests" / "data" / f"{data}.npz").exists()


def test_hemisphere_10_plans_of_the_first_200_s_are_the_recorded_ones():
    _check("hemisphere-10", "plans-hemisphere-10-1200s", 200.0)


@pytest.mark.slow
@pytest.mark.parametrize("name,data,t_final", [("experiment", "plans-experiment-600s", 600.0),
                                               ("hemisphere-10", "plans-hemisphere-10-1200s", 1200.0)])
def test_whole_run_plans_are_the_recorded_ones(name, data, t_final):
    _check(name, data, t_final)
