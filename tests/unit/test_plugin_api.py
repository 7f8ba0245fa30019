"""The plug-in API the controller guide promises (docs/controllers.md, "What a plug-in may import"): every
name of its table imports from the module it is listed under, so that moving a module cannot break a
third-party plug-in silently."""
from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "controllers.md"


def guide_table() -> list[tuple[str, str]]:
    text = GUIDE.read_text(encoding="utf-8")
    block = text.split("<!-- plugin-api -->", 1)[1].split("<!-- /plugin-api -->", 1)[0]
    pairs = []
    for line in block.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 2 or not cells[0].startswith("`"):
            continue
        module = cells[0].strip("`")
        pairs += [(module, name) for name in re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", cells[1])]
    return pairs


def test_the_guide_lists_the_plug_in_api():
    modules = {m for m, _ in guide_table()}
    assert {"taichi_cov", "taichi_cov.control", "taichi_cov.scenario"} <= modules
    assert len(guide_table()) >= 15


@pytest.mark.parametrize("module,name", guide_table(), ids=lambda x: str(x))
def test_every_name_the_guide_gives_plug_in_authors_imports(module, name):
    assert getattr(importlib.import_module(module), name) is not None


def test_the_shipped_controllers_use_only_the_plug_in_api():
    """The built-in laws are written as a third party would write them: what they import of the core is
    in the guide's table (private helpers of the same package aside)."""
    allowed = set(guide_table())
    root = Path(__file__).resolve().parents[2] / "controllers"
    used = set()
    for path in root.glob("*.py"):
        for m in re.finditer(r"^\s*from (taichi_cov[\w.]*) import ([^\n(]+|\([^)]*\))", path.read_text(), re.M):
            names = re.findall(r"([A-Za-z_]\w*)(?: as \w+)?", m.group(2).split("#")[0].strip("()"))
            used |= {(m.group(1), n) for n in names if n != "as"}
    extra = sorted(u for u in used if u not in allowed and not u[1].startswith("_"))
    assert extra == []
