"""The ``hostile_env`` fixture of the security tests (the plug-in itself: hostile.py)."""
from __future__ import annotations

import os
import textwrap

import pytest

from hostile import HOSTILE_PLUGIN, ROOT


@pytest.fixture
def hostile_env(tmp_path, monkeypatch):
    plug = tmp_path / "plug"
    info = plug / "hostileplug-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hostileplug\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[taichi_cov.controllers]\ntest_hostile = hostileplug:HostileLaw\n")
    (plug / "hostileplug.py").write_text(textwrap.dedent(HOSTILE_PLUGIN))
    monkeypatch.syspath_prepend(str(plug))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(plug), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


