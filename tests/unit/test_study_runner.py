"""The studies' one runner (a fresh spawned process per task) and one table writer (CSV / Markdown / JSON)."""
from __future__ import annotations

import csv
import io
import json
import os

import pytest

from taichi_cov.studies.runner import run_all, run_local
from taichi_cov.studies.tables import to_markdown, write_table


def _pid_and_square(x: int) -> tuple[int, int]:
    return os.getpid(), x * x


def _fail(x: int) -> None:
    raise KeyError(f"bad point {x}")


def _die(code: int) -> None:
    os._exit(code)


def test_every_task_runs_in_a_fresh_process_and_results_come_back_in_task_order():
    out = run_all(_pid_and_square, [(k,) for k in range(4)], "local", workers=2)
    assert [sq for _, sq in out] == [0, 1, 4, 9]
    pids = {pid for pid, _ in out}
    assert len(pids) == 4 and os.getpid() not in pids


def test_a_task_s_exception_is_raised_as_it_was_raised():
    with pytest.raises(KeyError, match="bad point 3"):
        run_all(_fail, [(3,)], "local")


def test_a_worker_that_dies_is_reported_with_its_exit_code():
    (fin,) = list(run_local(_die, [(7,)]))
    assert fin.index == 0 and "died (exit code 7)" in str(fin.error)


def _no_thread_the_first_time(marker: str) -> str:
    from pathlib import Path

    if not Path(marker).exists():
        Path(marker).write_text("tried")
        raise RuntimeError("can't start new thread")  # what a sweep worker died of on a loaded machine
    return "ran"


def test_a_task_that_could_not_start_a_thread_is_run_again(tmp_path):
    assert run_all(_no_thread_the_first_time, [(str(tmp_path / "m"),)], "local") == ["ran"]


def test_a_task_s_own_runtime_error_is_not_retried(tmp_path):
    with pytest.raises(KeyError):
        run_all(_fail, [(1,)], "local")
    (fin,) = list(run_local(_no_thread_the_first_time, [(str(tmp_path / "m"),)], retries=0))
    assert "can't start new thread" in str(fin.error)


def test_without_ray_the_ray_backend_says_how_to_install_it():
    from taichi_cov.errors import TaichiCovError

    try:
        import ray  # noqa: F401
    except ImportError:
        with pytest.raises(TaichiCovError, match=r"pip install -e '\.\[distributed\]'"):
            run_all(_pid_and_square, [(1,)], "ray")
    else:
        pytest.skip("Ray is installed (test_sweep.py runs the Ray backend)")


ROWS = [{"name": "a", "x": 1.23456789, "y": None, "_hidden": [1, 2]}, {"name": "b", "x": 2, "y": "z", "_hidden": []}]


def test_one_table_writer_for_csv_markdown_and_json(tmp_path):
    cols = ["name", "x", "y"]
    write_table(tmp_path / "t.csv", ROWS, cols=cols)
    write_table(tmp_path / "t.md", ROWS, cols=cols)
    write_table(tmp_path / "t.json", ROWS, doc={"rows": ROWS})
    got = list(csv.DictReader(io.StringIO((tmp_path / "t.csv").read_text())))
    assert got == [{"name": "a", "x": "1.23456789", "y": ""}, {"name": "b", "x": "2", "y": "z"}]
    assert (tmp_path / "t.md").read_text() == "| name | x | y |\n|---|---|---|\n| a | 1.235 | — |\n| b | 2 | z |\n"
    assert json.loads((tmp_path / "t.json").read_text()) == {"rows": ROWS}
    assert to_markdown(ROWS).startswith("| name | x | y |\n")  # "_" columns are left out by default
    with pytest.raises(ValueError, match="table format 'txt'"):
        write_table(tmp_path / "t.txt", ROWS)
