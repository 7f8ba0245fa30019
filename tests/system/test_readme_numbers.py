"""README's numbers are what docs/readme_numbers.py gives: its recorded outputs (fast), a fresh run (slow)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _script():
    spec = importlib.util.spec_from_file_location("readme_numbers", ROOT / "docs" / "readme_numbers.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


numbers = _script()


@pytest.mark.parametrize("section", numbers.SECTIONS)
def test_readme_shows_the_recorded_output_of_its_script(section):
    recorded = (numbers.RECORDED / f"{section}.txt").read_text(encoding="utf-8")
    assert numbers.readme_block(README, section) == recorded


def test_readme_shows_the_example_sweep_file_as_it_is():
    assert numbers.readme_block(README, "sweep-file") == \
        (ROOT / "docs" / "sweeps" / "readme-example.toml").read_text(encoding="utf-8")


def test_the_comparison_allows_wall_times_within_the_factor_and_nothing_else():
    demo = (numbers.RECORDED / "demo.txt").read_text(encoding="utf-8")
    first = demo.splitlines()[0]
    head, _, rest = first.partition(" simulated in ")
    wall = float(rest.split(" s ")[0])
    slower = demo.replace(f"in {rest.split(' s ')[0]} s", f"in {wall * 2:.1f} s", 1)
    assert numbers.differences(demo, slower, "demo") == []
    assert numbers.differences(demo, demo.replace(f"in {rest.split(' s ')[0]} s", f"in {wall * 9:.1f} s", 1), "demo")
    assert numbers.differences(demo, demo.replace("93.6 %", "93.7 %"), "demo")  # a figure, not a time
    sweep = (numbers.RECORDED / "sweep.txt").read_text(encoding="utf-8")
    lines = sweep.splitlines()
    wall_cell = lines[1].split()[-1]
    changed = "\n".join([lines[0], lines[1][: -len(wall_cell)] + f"{float(wall_cell) * 1.5:.1f}", *lines[2:]]) + "\n"
    assert numbers.differences(sweep, changed, "sweep") == []
    assert numbers.differences(sweep, sweep.replace("ok ", "no ", 1), "sweep")


@pytest.mark.slow
def test_a_fresh_run_of_the_scripts_gives_readme_s_numbers(tmp_path):
    # the demo (~10-30 s), the full 2400 s compare of experiment (~2-4 min) and the sweep (~1 min)
    for section in numbers.SECTIONS:
        text = numbers.RUNS[section](tmp_path)
        recorded = (numbers.RECORDED / f"{section}.txt").read_text(encoding="utf-8")
        assert numbers.differences(recorded, text, section) == []
