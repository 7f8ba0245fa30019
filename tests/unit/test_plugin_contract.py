"""How plug-ins are constructed: cls(spec) or cls(spec, settings); only SettingsError reads as a settings refusal."""
from __future__ import annotations

import numpy as np
import pytest

from taichi_cov.control import registry as plugins
from taichi_cov.cli import main
from taichi_cov.errors import PluginError, ScenarioError, SettingsError


class Law:
    role = "local"

    def __init__(self, spec, settings=None):
        self.spec, self.settings = spec, settings
        if settings is not None and settings.get("gain", 1) < 0:
            raise SettingsError("gain must be >= 0")

    def command(self, view):
        return np.zeros(4)


class SpecOnly(Law):
    def __init__(self, spec):
        self.spec = spec


class Buggy(Law):
    def __init__(self, spec, settings=None):
        self.gains = (settings or {})["gain"]  # a bug: KeyError without a settings table


class ValidatesWithValueError(Law):
    def __init__(self, spec, settings=None):
        raise ValueError("not a SettingsError: a bug, or an old-style refusal")


def test_without_a_table_the_plug_in_gets_spec_only_and_with_one_spec_and_the_table():
    assert plugins.construct(Law, "law", "SPEC").settings is None
    got = plugins.construct(Law, "law", "SPEC", {"gain": 2})
    assert (got.spec, got.settings) == ("SPEC", {"gain": 2})
    assert plugins.construct(SpecOnly, "law", "SPEC").spec == "SPEC"


def test_a_settings_error_is_a_scenario_error_on_the_settings_table():
    with pytest.raises(ScenarioError, match=r"s\.toml: settings\.law = \{'gain': -1\}: rejected by plug-in 'law': "
                                            "gain must be >= 0"):
        plugins.construct(Law, "law", None, {"gain": -1}, "s.toml")


def test_a_table_for_a_plug_in_without_settings_is_refused():
    with pytest.raises(ScenarioError, match=r"settings\.law .*controller 'law' takes no settings"):
        plugins.construct(SpecOnly, "law", None, {"gain": 1}, "s.toml")


@pytest.mark.parametrize("cls,cause", [(Buggy, KeyError), (ValidatesWithValueError, ValueError)])
def test_any_other_constructor_error_is_the_plug_ins_own_error_with_its_cause(cls, cause):
    with pytest.raises(PluginError, match=r"controller 'law' failed to build: .*--debug shows its traceback") as info:
        plugins.construct(cls, "law", None)
    assert not isinstance(info.value, ScenarioError) and isinstance(info.value.__cause__, cause)


def test_the_cli_names_the_plug_in_and_shows_its_traceback_under_debug(monkeypatch, tmp_path, capsys):
    real = plugins.load
    monkeypatch.setattr(plugins, "load", lambda name: Buggy if name == "buggy" else real(name))
    sc = tmp_path / "s.toml"
    sc.write_text('name = "buggy"\nprotocol = "local"\n[domain]\nkind = "cuboid"\nsize = [2.0, 2.0, 2.0]\n'
                  '[grid]\nspacing = 0.1\n[time]\nt_final = 1.0\n[controllers]\nlocal = "buggy"\n'
                  '[defaults]\nsensing_range = 0.6\nbody_radius = 0.2\n[[agents]]\nposition = [0.0, 0.0, 1.0]\n')
    assert main(["run", str(sc), "--out", str(tmp_path / "a"), "--no-progress"]) == 1  # a plug-in failure
    err = capsys.readouterr().err
    assert "controller 'buggy' failed to build: KeyError" in err and "Traceback" not in err
    assert main(["--debug", "run", str(sc), "--out", str(tmp_path / "b"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "self.gains = (settings or {})[\"gain\"]" in err
