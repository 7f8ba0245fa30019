"""The numbers README.md and docs/*.md print are what docs/readme_numbers.py gives: its recorded outputs
(fast), a fresh run (slow). Each block is found in whichever document holds it."""
from __future__ import annotations

import re

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("readme_numbers", ROOT / "docs" / "readme_numbers.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


numbers = _script()


BLOCKS = (*numbers.SECTIONS, "sweep-file")


@pytest.mark.parametrize("section", numbers.SECTIONS)
def test_the_documents_show_the_recorded_output_of_the_script(section):
    recorded = (numbers.RECORDED / f"{section}.txt").read_text(encoding="utf-8")
    assert numbers.block(section) == recorded


def test_the_documents_show_the_example_sweep_file_as_it_is():
    assert numbers.block("sweep-file") == \
        (ROOT / "docs" / "sweeps" / "readme-example.toml").read_text(encoding="utf-8")


def test_every_block_is_in_exactly_one_document_and_every_marker_is_known():
    assert (ROOT / "README.md") in numbers.documents()
    assert numbers.find_block("demo") == ROOT / "README.md"  # README's first command
    seen = []
    for doc in numbers.documents():
        text = doc.read_text(encoding="utf-8")
        seen += numbers.MARKER.findall(text)
        assert text.count("<!-- numbers: ") == text.count("<!-- /numbers -->"), doc
    assert sorted(seen) == sorted(BLOCKS)
    for section in BLOCKS:
        numbers.find_block(section)  # raises unless in exactly one


def test_write_block_replaces_only_the_body_and_keeps_the_fence(tmp_path, monkeypatch):
    doc = tmp_path / "README.md"
    doc.write_text("a\n<!-- numbers: demo (x) -->\n```text\nold\n```\n<!-- /numbers -->\nb\n"
                   "<!-- numbers: compare (x) -->\n| old |\n<!-- /numbers -->\n", encoding="utf-8")
    monkeypatch.setattr(numbers, "documents", lambda: [doc])
    assert numbers.write_block("demo", "new 1\nnew 2\n") == doc
    assert numbers.write_block("compare", "| new |\n") == doc
    assert doc.read_text(encoding="utf-8") == ("a\n<!-- numbers: demo (x) -->\n```text\nnew 1\nnew 2\n```\n"
                                              "<!-- /numbers -->\nb\n<!-- numbers: compare (x) -->\n| new |\n"
                                              "<!-- /numbers -->\n")
    assert numbers.block("demo") == "new 1\nnew 2\n"
    with pytest.raises(KeyError, match="exactly one"):
        numbers.find_block("sweep")


def test_the_comparison_allows_wall_times_within_the_factor_and_nothing_else():
    demo = (numbers.RECORDED / "demo.txt").read_text(encoding="utf-8")
    first = demo.splitlines()[0]
    head, _, rest = first.partition(" simulated in ")
    wall = float(rest.split(" s ")[0])
    slower = demo.replace(f"in {rest.split(' s ')[0]} s", f"in {wall * 2:.1f} s", 1)
    assert numbers.differences(demo, slower, "demo") == []
    assert numbers.differences(demo, demo.replace(f"in {rest.split(' s ')[0]} s", f"in {wall * 9:.1f} s", 1), "demo")
    figure = re.search(r"error reduction\s+(\d+\.\d) %", demo).group(1)  # a figure, not a time
    assert numbers.differences(demo, demo.replace(f"{figure} %", f"{float(figure) + 0.1:.1f} %", 1), "demo")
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
