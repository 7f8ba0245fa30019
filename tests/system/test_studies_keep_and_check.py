"""Issue 31 item 8 (deviation 94): a study checks every point before the first runs, and keeps what finished.

``scale`` with ``radius = [20, 40, 80]`` on hemisphere-10 ran two points and then crashed on the third
(10 agents exceed Theorem 4's bound at R_D = 80 m) with an unpicklable error and nothing written. Now the
bound (and the memory estimate) of every point is checked when the study is read, as the sweep's and
compare's runs are; and a point that fails at run time still leaves the finished points' tables.
"""
from __future__ import annotations

import csv
import json

import pytest

from taichi_cov.cli import main
from taichi_cov.errors import ScenarioError
from taichi_cov.studies import load_study, load_sweep


def _study(tmp_path, radius: str, extra: str = "") -> str:
    p = tmp_path / "study.toml"
    p.write_text(f'base = "hemisphere-10"\nt_final = 1.0\nradius = {radius}\n{extra}')
    return str(p)


def test_a_scale_point_beyond_theorem_4_is_refused_before_the_first_point_runs(tmp_path, capsys):
    path = _study(tmp_path, "[20, 40, 80]")
    with pytest.raises(ScenarioError) as info:
        load_study(path)
    assert info.value.source == path and info.value.field == "points"
    assert info.value.value == {"radius": 80, "arch": "cpu"}
    assert "point 3 of 3" in str(info.value) and "Theorem 4" in str(info.value)
    assert "allow_unsafe = true" in str(info.value)
    out = tmp_path / "out"
    assert main(["scale", path, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "points = {'radius': 80, 'arch': 'cpu'}" in err and not out.exists()


def test_allow_unsafe_lets_such_a_point_through_the_check(tmp_path):
    assert len(load_study(_study(tmp_path, "[20, 80]", "allow_unsafe = true\n")).points) == 2


def test_a_sweep_run_beyond_theorem_4_is_refused_naming_the_parameter(tmp_path):
    p = tmp_path / "sweep.toml"
    p.write_text('scenario = "hemisphere-10"\nt_final = 1.0\n[parameters]\n"domain.radius" = [20.0, 80.0]\n')
    with pytest.raises(ScenarioError) as info:
        load_sweep(p)
    assert info.value.field == 'parameters."domain.radius"' and info.value.value == 80.0
    assert "Theorem 4" in str(info.value)


def test_a_scale_point_that_fails_at_run_time_leaves_the_finished_points_written(tmp_path, monkeypatch, capsys):
    """The worker's real failure (a run-time state, not a study value) after one finished point."""
    import taichi_cov.studies.scale as scale

    row = {"radius": 20.0, "spacing": 1.0, "agents": 10, "arch": "cpu", "step_ms": 1.0}

    def one_then_fail(fn, tasks, backend, on_done=None, on_fail=None, **kw):
        on_done(0, row)
        err = ScenarioError("hemisphere-10", "agents", "10 agents", "failed in the worker")
        on_fail(1, err)
        raise err

    monkeypatch.setattr(scale, "run_all", one_then_fail)
    out = tmp_path / "out"
    with pytest.raises(ScenarioError, match="failed in the worker"):
        scale.run_study(load_study(_study(tmp_path, "[20, 40]")), out, log=print)
    assert [r["radius"] for r in csv.DictReader(open(out / "scale.csv"))] == ["20.0"]
    doc = json.loads((out / "scale.json").read_text())
    assert doc["complete"] is False and doc["points"] == [row]
    assert doc["failed"] == {"index": 1, "point": {"radius": 40, "arch": "cpu"},
                             "error": "ScenarioError: hemisphere-10: agents = '10 agents': failed in the worker"}
    said = capsys.readouterr().out
    assert "point 2 of 2 ({'radius': 40, 'arch': 'cpu'}) failed; the 1 finished point(s) are in" in said


def test_a_compare_run_that_fails_leaves_the_finished_controllers_table(tmp_path, monkeypatch, capsys):
    import taichi_cov.studies.compare as compare

    row = {"controller": "gradient", "role": "local", "t_error_reduction_0.5": None,
           "t_error_reduction_0.8": None, "t_error_reduction_0.9": None, "t_error_reduction_0.95": None,
           "error_reduction": 0.1, "covered_fraction": 0.2, "sensed_fraction": 0.3, "min_pair_distance": 1.0,
           "collisions": 0, "strandings": 0, "energy_used": 0.5, "mean_controller_ms": 0.1, "mpc_fallbacks": None,
           "_t": [0.0], "_er": [0.0]}

    def one_then_fail(fn, tasks, backend, on_done=None, on_fail=None, **kw):
        on_done(0, row)
        err = RuntimeError("the second controller's run broke")
        on_fail(1, err)
        raise err

    monkeypatch.setattr(compare, "run_all", one_then_fail)
    out = tmp_path / "cmp"
    with pytest.raises(RuntimeError, match="broke"):
        compare.compare_controllers("demo", ["gradient", "policy"], out, t_final=1.0, log=print)
    assert [r["controller"] for r in csv.DictReader(open(out / "compare.csv"))] == ["gradient"]
    assert "| gradient |" in (out / "compare.md").read_text()
    assert "controller 'policy' (2 of 2) failed; the 1 finished run(s) are in" in capsys.readouterr().out
