"""The run's progress bar says "compiling" until the first step is done, then an ETA from the stepping rate."""
from __future__ import annotations

from types import SimpleNamespace

from taichi_cov.step import progress as progress_mod


def test_the_bar_says_compiling_first_and_its_eta_leaves_the_compile_out(capsys, monkeypatch):
    clock = iter([100.0, 102.0, 104.0])  # 100 s of compile before the first report, then 2 s per 10 sim s (the first step's 10 s is a test's big dt)
    monkeypatch.setattr("time.perf_counter", lambda: next(clock))
    bar, report = progress_mod.sim_bar(100.0)
    assert "compiling" in capsys.readouterr().err
    state = SimpleNamespace(time=10.0, steps=1, wall_seconds=100.0, covered_fraction=0.0, error_reduction=0.0)
    report(state)  # the first step (with the compile): no rate yet
    assert "ETA ?" in capsys.readouterr().err
    state.time, state.steps = 20.0, 101
    report(state)  # 10 sim s in 2 s: 80 sim s left take 16 s
    err = capsys.readouterr().err
    assert "ETA 00:16," in err and "compiling" not in err
    state.time = 30.0
    report(state)
    assert "ETA 00:14," in capsys.readouterr().err  # 70 sim s at 20 sim s per 4 s
    bar.close()
