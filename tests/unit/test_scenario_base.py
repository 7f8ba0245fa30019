"""``base = "NAME-or-path"``: a scenario starts from a built-in or another file and overrides tables and keys."""
from __future__ import annotations

import pytest

from taichi_cov.errors import ScenarioError
from taichi_cov.scenario import load_scenario, to_toml


def test_a_scenario_overrides_two_values_of_a_builtin(tmp_path):
    f = tmp_path / "small-demo.toml"
    f.write_text('base = "demo"\n[defaults]\nsensing_range = 4.0\n[time]\nt_final = 50.0\n')
    sc, demo = load_scenario(f), load_scenario("demo")
    assert sc.name == "small-demo" and sc.t_final == 50.0 and sc.dt == demo.dt  # time.dt kept from the base
    assert sc.n_agents == demo.n_agents and {a.sensing_range for a in sc.agents} == {4.0}  # [defaults] reaches agents
    assert sc.battery == demo.battery and sc.automaton == demo.automaton and sc.protocol == "hybrid"
    assert sc.with_overrides(t_final=demo.t_final, name="demo") != demo  # sensing_range differs
    resolved = to_toml(sc)  # written whole: loadable without the base
    assert "base" not in resolved.split("[")[0]
    (tmp_path / "resolved.toml").write_text(resolved)
    assert load_scenario(tmp_path / "resolved.toml") == load_scenario(tmp_path / "resolved.toml")
    again = load_scenario(tmp_path / "resolved.toml")
    assert again.agents == sc.agents and again.t_final == 50.0


def test_a_base_file_relative_to_the_file_and_arrays_replaced_whole(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "room.toml").write_text('base = "experiment"\nname = "room"\n[coverage]\nc_star = 5.0\n')
    f = tmp_path / "two.toml"
    f.write_text('base = "sub/room.toml"\nname = "two"\n[[agents]]\nposition = [0.5, 0.0, 1.0]\n'
                 '[[agents]]\nposition = [-0.5, 0.0, 1.0]\n')
    sc = load_scenario(f)
    assert sc.name == "two" and sc.c_star == 5.0 and sc.n_agents == 2
    assert load_scenario(tmp_path / "sub" / "room.toml").n_agents == load_scenario("experiment").n_agents


def test_a_domain_of_another_kind_replaces_the_base_s_domain(tmp_path):
    f = tmp_path / "box.toml"
    f.write_text('base = "demo"\n[domain]\nkind = "cuboid"\nsize = [30.0, 30.0, 15.0]\n')
    d = load_scenario(f).domain
    assert d.kind == "cuboid" and tuple(d.size) == (30.0, 30.0, 15.0)


def test_bases_that_loop_back_are_refused(tmp_path):
    (tmp_path / "a.toml").write_text('base = "b.toml"\n')
    (tmp_path / "b.toml").write_text('base = "a.toml"\n')
    with pytest.raises(ScenarioError, match=r"base.*loop back \(a.toml -> b.toml -> a.toml\)"):
        load_scenario(tmp_path / "a.toml")
    (tmp_path / "self.toml").write_text('base = "self.toml"\n')
    with pytest.raises(ScenarioError, match="loop back"):
        load_scenario(tmp_path / "self.toml")


@pytest.mark.parametrize("value,match", [('"nope"', "nope.toml|is not a file"), ("3", "built-in scenario name"),
                                         ('""', "built-in scenario name")])
def test_a_bad_base_names_the_field(tmp_path, value, match):
    f = tmp_path / "x.toml"
    f.write_text(f"base = {value}\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    assert "base" in str(info.value) and info.value.field == "base"


def test_an_unknown_key_in_the_derived_file_is_still_refused(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text('base = "demo"\n[time]\nt_fnial = 5.0\n')
    with pytest.raises(ScenarioError, match="t_fnial"):
        load_scenario(f)
