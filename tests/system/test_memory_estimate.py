"""check_memory's estimate against the measured peak RSS of whole `taichi-cov run`s, one fresh process per
size (benchmarks/memory.py): the estimate's grid part is within ±25 % of the peak RSS increase over a
process that has imported taichi-cov and started Taichi. Measured on the second of two runs of the layout: the
first run of a capacity class on a machine compiles its kernels (LLVM's ~100 MiB, once: Taichi's offline cache
serves every later process), which the estimate leaves out (docs/deviations.md 126)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _measure():
    spec = importlib.util.spec_from_file_location("memory_benchmark", ROOT / "benchmarks" / "memory.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.measure


def _check(spacing: float) -> dict:
    measure = _measure()
    assert measure(40.0, spacing, t_final=0.2)["rc"] == 0  # compiles the class's kernels if no process has yet
    row = measure(40.0, spacing, t_final=1.0)
    assert row["rc"] == 0
    assert 0.75 <= row["ratio"] <= 1.25, (f"h = {spacing}: estimate {row['estimate_grid'] / 2**20:.0f} MiB, "
                                          f"measured increase {row['increase'] / 2**20:.0f} MiB")
    return row


def test_the_memory_estimate_is_within_25_percent_of_a_measured_run():
    _check(0.5)


@pytest.mark.slow
@pytest.mark.parametrize("spacing", [0.33, 0.25, 0.2])
def test_the_memory_estimate_is_within_25_percent_at_three_sizes(spacing):
    _check(spacing)
