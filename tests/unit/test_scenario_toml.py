"""``to_toml`` (written with tomli-w) reads back to the same scenario, field by field."""
from __future__ import annotations

import math
import tomllib
from dataclasses import fields, replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from taichi_cov.scenario.loading import _degrees
from taichi_cov.scenario import (AgentSpec, Scenario, builtin_names, load_scenario, scenario_from_dict,
                                 to_toml)


def rich() -> Scenario:
    """A scenario with every field away from its default (hybrid, cuboid, plug-in settings)."""
    agent = {"sensing_range": 1.0, "body_radius": 0.1, "mu": 50.0, "u_max": 0.3, "yaw_rate_max": 0.7,
             "k_u": 0.01, "k_v": 0.02, "k_w": 0.03, "k_s": 0.04, "half_angle_deg": 50.0, "yaw_deg": 33.3}
    data = {
        "name": "rich", "description": "every field", "seed": 7, "protocol": "hybrid", "dtype": "f64",
        "domain": {"kind": "cuboid", "size": [2.0, 3.0, 2.5]},
        "grid": {"spacing": [0.2, 0.25, 0.125]},
        "time": {"dt": 0.05, "t_final": 12.5, "log_every": 0.5, "snapshot_every": 0.0},
        "coverage": {"c_star": 4.5, "c1_units": "normalised"},
        "controllers": {"local": "gradient", "tracker": "mpc", "call_time_limit": 2.5},
        "settings": {"mpc": {"horizon": 7}},
        "battery": {"t_star": 300.0, "v0": 12.0, "v_cutoff": 9.5, "lifespans": [250.0, 290.0], "schedule": "virtual"},
        "automaton": {"eps1": 3.0, "eps2": 0.25, "eps3": 0.35, "scan_yaw_rate": 0.6, "yaw_gain": 1.2,
                      "kappa": 0.1, "watchdog_time": 20.0, "watchdog_speed": 0.002},
        "global": {"lambda0": 41.0, "lambda1": 2.5e5, "gamma": [1e-3, 2e-3, 3e-3, 4e-3], "r_z_fraction": 0.4,
                   "waypoint_cubes": "domain"},
        "agents": [{**agent, "position": [0.5, 0.5, 1.0], "lifespans": [280.0], "controller": "gradient",
                    "tracker": "lyapunov_barrier"},
                   {**agent, "position": [-0.5, -0.5, 1.0]}],
    }
    return scenario_from_dict(data, source="rich")


def _reload(sc: Scenario, tmp_path) -> Scenario:
    p = tmp_path / "scenario.toml"
    p.write_text(to_toml(sc), encoding="utf-8")
    return load_scenario(p)


def _same_fields(a: Scenario, b: Scenario) -> None:
    for f in fields(Scenario):
        if f.name not in ("source", "base_dir"):
            assert getattr(a, f.name) == getattr(b, f.name), f.name


def test_every_field_reads_back(tmp_path):
    sc = rich()
    assert sc.call_time_limit == 2.5
    _same_fields(sc, _reload(sc, tmp_path))


def test_no_call_time_limit_is_written_as_none(tmp_path):
    from dataclasses import replace

    sc = replace(rich(), call_time_limit=None)
    assert "call_time_limit" not in to_toml(sc)  # off: absent, so older scenario files hash the same
    assert _reload(sc, tmp_path).call_time_limit is None


@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_reads_back(name, tmp_path):
    sc = load_scenario(name)
    _same_fields(sc, _reload(sc, tmp_path))


RICH = rich()


@settings(max_examples=200, deadline=None)
@given(name=st.text(st.characters(blacklist_categories=("Cs",)), max_size=30),
       description=st.text(st.characters(blacklist_categories=("Cs",)), max_size=60))
def test_names_and_descriptions_with_any_character_read_back(name, description):
    doc = tomllib.loads(to_toml(replace(RICH, name=name, description=description)))
    assert doc["name"] == name and doc["description"] == description


@pytest.mark.parametrize("text", ['a\nb', 'quote " and \\ backslash', "tab\tnul\x00 bell\x07 del\x7f", "ünïcødé ✓ 🛸",
                                  "'''", '"""', "\r\n"])
def test_awkward_names_read_back(text, tmp_path):
    sc = replace(rich(), name=text, description=text)
    back = _reload(sc, tmp_path)
    assert back.name == text and back.description == text


def test_round_degrees_are_written_round():
    sc = rich()
    text = to_toml(replace(sc, agents=(replace(sc.agents[0], half_angle=math.radians(60.0)),) + sc.agents[1:]))
    assert "half_angle_deg = 60.0\n" in text and "59.99999" not in text


@settings(max_examples=300, deadline=None)
@given(st.decimals(min_value=-720, max_value=720, places=6, allow_nan=False, allow_infinity=False))
def test_degrees_read_from_a_file_are_written_back_as_given(d):
    """What a user wrote (a decimal number of degrees) is written again, and converts to the same radians."""
    rad = math.radians(float(d))
    assert _degrees(rad) == float(d) and math.radians(_degrees(rad)) == rad


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-10.0, max_value=10.0, allow_nan=False))
def test_any_radians_come_back_within_one_ulp(rad):
    assert abs(math.radians(_degrees(rad)) - rad) <= math.ulp(rad)


def test_fields_of_other_domain_kinds_are_not_written():
    cub = tomllib.loads(to_toml(rich()))["domain"]
    assert set(cub) == {"kind", "size"}
    hemi = tomllib.loads(to_toml(load_scenario("hemisphere-10")))["domain"]
    assert set(hemi) == {"kind", "radius"}


def test_agent_fields_all_present():
    row = tomllib.loads(to_toml(rich()))["agents"][0]
    want = ({f.name for f in fields(AgentSpec)} - {"yaw", "half_angle"}) | {"yaw_deg", "half_angle_deg"}
    assert set(row) == want
