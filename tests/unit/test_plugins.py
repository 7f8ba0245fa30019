"""Controller plug-ins through entry points, proven with the out-of-tree package tests/plugin_pkg.

Not installed: ``tests/conftest.py`` registers it for the suite (and its subprocesses) by itself.
"""
from __future__ import annotations

import numpy as np
import pytest


from taichi_cov.control import registry as plugins  # noqa: E402
from taichi_cov.errors import PluginError  # noqa: E402
from taichi_cov.scenario import AgentSpec, scenario_from_dict  # noqa: E402

PKG = "taichi-cov-testplugin"


def test_the_suite_registers_the_test_plug_ins_itself():
    import subprocess
    import sys
    from importlib.metadata import entry_points

    names = {ep.name for ep in entry_points(group=plugins.GROUP)}
    assert {"test_spin", "test_broken", "test_badshape"} <= names
    code = ("from importlib.metadata import entry_points; "
            "print(sorted(e.name for e in entry_points(group='taichi_cov.controllers')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60).stdout
    assert "test_spin" in out  # subprocesses see them through PYTHONPATH


def test_find_returns_the_external_class():
    from taichi_cov_testplugin.spin import SPIN_RATE, SpinLaw

    cls = plugins.find("test_spin", "local")
    assert cls is SpinLaw and cls.role == "local"
    law = cls(AgentSpec(yaw_rate_max=1.0))
    assert np.array_equal(law.command(None), [0.0, 0.0, 0.0, SPIN_RATE])
    assert cls(AgentSpec(yaw_rate_max=0.1)).command(None)[3] == pytest.approx(0.1)  # respects the limit


def test_broken_plugin_raises_plugin_error_naming_it():
    with pytest.raises(PluginError, match=r"'test_broken'.*failed to import.*deliberately broken") as info:
        plugins.find("test_broken", "local")
    assert isinstance(info.value.__cause__, ImportError)


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(PluginError, match="no_such_law") as info:
        plugins.find("no_such_law", "local")
    msg = str(info.value)
    for name in ("gradient", "lyapunov_barrier", "test_spin"):
        assert name in msg
    assert plugins.GROUP in msg


def test_available_lists_builtins_and_the_plugin_with_packages():
    info = {p.name: p for p in plugins.available()}
    for name, role in (("gradient", "local"), ("lyapunov_barrier", "tracker"), ("test_spin", "local")):
        assert name in info and info[name].role == role
    assert info["test_spin"].package == PKG
    assert info["test_spin"].target == "taichi_cov_testplugin.spin:SpinLaw"
    assert info["gradient"].package == info["lyapunov_barrier"].package == "taichi-cov"
    assert info["test_broken"].role.startswith("broken: ImportError")  # listed, not hidden
    assert {p.name for p in plugins.available(load=False)} >= {"gradient", "test_spin", "test_broken"}


def test_role_mismatch_raises():
    with pytest.raises(PluginError, match=r"'test_spin' has role 'local'.*role 'tracker'"):
        plugins.find("test_spin", "tracker")
    with pytest.raises(PluginError, match="lyapunov_barrier"):
        plugins.find("lyapunov_barrier", "local")


def test_badshape_plugin_loads_but_its_command_is_malformed():
    cls = plugins.find("test_badshape", "local")
    assert np.asarray(cls(AgentSpec()).command(None)).shape != (4,)


# ----------------------------------------------------------------------------- end to end through a scenario

def _scenario(local: str) -> dict:
    return {
        "name": f"plugin-{local}", "protocol": "local",
        "domain": {"kind": "cuboid", "size": [2.0, 2.0, 2.0]},
        "grid": {"spacing": 0.1}, "time": {"dt": 0.1, "t_final": 2.0, "log_every": 0.1},
        "controllers": {"local": local},
        "defaults": {"sensing_range": 0.6, "body_radius": 0.2, "yaw_rate_max": 1.0},
        "agents": [{"position": [-0.5, 0.0, 1.0]}, {"position": [0.5, 0.0, 1.0], "controller": "gradient"}],
    }


@pytest.fixture
def simulation(arch):
    from taichi_cov.step.simulation import Simulation

    return lambda local: Simulation(scenario_from_dict(_scenario(local)), arch=arch)


def test_scenario_selects_the_external_plugin_by_name(simulation):
    from taichi_cov_testplugin.spin import SPIN_RATE

    sim = simulation("test_spin")
    p0, yaw0 = sim.pos.copy(), sim.yaw.copy()
    sim.step(5)
    assert np.allclose(sim.pos[0], p0[0])  # test_spin hovers ...
    assert sim.yaw[0] - yaw0[0] == pytest.approx(5 * 0.1 * SPIN_RATE)  # ... and turns at SPIN_RATE
    assert type(sim.local_laws[0]).__name__ == "SpinLaw" and type(sim.local_laws[1]).__name__ == "GradientLaw"


def test_scenario_with_broken_or_malformed_plugin_fails_naming_it(simulation):
    with pytest.raises(PluginError, match="test_broken"):
        simulation("test_broken")
    sim = simulation("test_badshape")
    with pytest.raises(PluginError, match=r"'test_badshape'.*expected 4 finite numbers"):
        sim.step(1)
