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


def test_the_views_carry_each_rows_team_as_the_guide_says():
    """Batched plug-ins (deviation 123): ``team`` is a field of both batch views, all 0 unless given, so a plug-in
    written before it is unchanged; a call for several teams stacks the local views' ``positions`` by team."""
    from dataclasses import fields

    import numpy as np

    from taichi_cov.control import LocalViews, TrackerView, TrackerViews, concatenate_local_views, concatenate_tracker_views

    text = GUIDE.read_text(encoding="utf-8")
    assert "`pure_batch = True`" in text and "`views.team[k]`" in text and "(T, N, 3)" in text
    assert "team" in {f.name for f in fields(LocalViews)} and "team" in {f.name for f in fields(TrackerViews)}
    z = np.zeros
    local = LocalViews(agent=np.arange(2), time=0.0, position=z((2, 3)), yaw=z(2), a=z((2, 6)), e_hat=z(2),
                       e_hat_aug=z(2), positions=z((2, 3)), voltages=z(2), specs=(None, None))
    assert local.team.tolist() == [0, 0]
    joint = concatenate_local_views([local, local])
    assert joint.team.tolist() == [0, 0, 1, 1] and joint.positions.shape == (2, 2, 3)
    assert joint[3].positions.shape == (2, 3)
    view = TrackerView(position=z(3), yaw=0.0, target=z(3), target_yaw=None, others=z((0, 3)), r_self=0.1,
                       r_others=z(0), sensing_range=1.0, u_max=1.0, yaw_rate_max=1.0, yaw_gain=1.0, r_z_fraction=0.5,
                       slow_radius=0.0)
    one = TrackerViews.of([view, view])
    assert one.team.tolist() == [0, 0]
    assert concatenate_tracker_views([one, one], teams=True).team.tolist() == [0, 0, 1, 1]
