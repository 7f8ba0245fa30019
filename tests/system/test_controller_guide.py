"""docs/controllers.md's "Writing a controller": its example law other than the paper's runs as printed,
passes the checker, and flies towards the deficit the integrals a_i1..a_i3 point to."""
from __future__ import annotations

import re
import textwrap
import types
from pathlib import Path

import numpy as np

from taichi_cov.control import checker

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "controllers.md"


def _example() -> str:
    text = GUIDE.read_text(encoding="utf-8")
    section = re.split(r"^## Writing a controller\n", text, maxsplit=1, flags=re.M)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"^( *)```python\n(.*?)^\1```", section, re.S | re.M)
    assert len(blocks) == 1, "the section holds one complete Python example"
    return textwrap.dedent(blocks[0][1])


def test_the_guides_steady_law_passes_the_checker_and_flies_up_the_gradient():
    module = types.ModuleType("guide_example")
    exec(compile(_example(), str(GUIDE), "exec"), module.__dict__)  # runs check_controller: raises on a problem
    spec = checker._spec(np.random.default_rng(1))
    law = module.SteadyLaw(spec, {"speed": 0.8})
    view = checker.local_views(spec, 1)[0]
    view = type(view)(**{**vars(view), "a": np.array([1.0, 3.0, 0.0, -4.0, 9.0, 2.0])})
    u, v, w, s = law.command(view)
    assert np.allclose([u, v, w], 0.8 * spec.u_max * np.array([0.6, 0.0, -0.8]))  # along (a_i1, a_i2, a_i3)
    assert s == spec.k_s * 2.0
