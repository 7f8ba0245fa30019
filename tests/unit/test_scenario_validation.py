"""Bad scenario values are refused before any work, naming the file, field, value and range."""
import math
import textwrap

import pytest

from taichi_cov import load_scenario
from taichi_cov.cli import main
from taichi_cov.errors import ScenarioError
from taichi_cov.scenario import builtin_names, builtin_path, scenario_from_dict, to_toml

BASE = """
name = "t"
[domain]
kind = "cuboid"
size = [2.0, 2.0, 2.0]
[grid]
spacing = 0.1
[time]
dt = 0.1
t_final = 1.0
[defaults]
sensing_range = 0.6
body_radius = 0.1
mu = 50.0
u_max = 0.1
[[agents]]
position = [0.0, 0.0, 1.0]
{extra}
"""


def _write(tmp_path, extra="", replace=None):
    text = BASE.format(extra=extra)
    if replace:
        text = text.replace(*replace)
    p = tmp_path / "bad.toml"
    p.write_text(textwrap.dedent(text))
    return p


@pytest.mark.parametrize("extra,field,fragment", [
    ("half_angle_deg = 30.0", "agents[0].half_angle_deg", "45 <= α < 90"),
    ("half_angle_deg = 90.0", "agents[0].half_angle_deg", "45 <= α < 90"),
    ("sensing_range = -1.0", "agents[0].sensing_range", "> 0"),
    ("mu = 1.0", "agents[0].mu", "1/R²"),
    ("u_max = 0.0", "agents[0].u_max", "> 0"),
    ("colour = 'red'", "agents[0].colour", "unknown key"),
    ("sensing_range = 'far'", "agents[0].sensing_range", "must be a number"),
    ("[[agents]]\nposition = [0.05, 0.0, 1.0]", "agents[1].position", "overlaps agents[0]"),
])
def test_bad_agent_values_name_file_field_and_range(tmp_path, extra, field, fragment):
    p = _write(tmp_path, extra)
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    msg = str(err.value)
    assert str(p) in msg and field in msg and fragment in msg


@pytest.mark.parametrize("replace,field", [
    (("spacing = 0.1", "spacing = 0.5"), "grid.spacing"),
    (("dt = 0.1", "dt = -0.1"), "time.dt"),
    (('kind = "cuboid"', 'kind = "sphere"'), "domain.kind"),
    (("size = [2.0, 2.0, 2.0]", "size = [2.0, 2.0]"), "domain.size"),
    (("[grid]", "[grid]\nspeed = 1"), "grid.speed"),
    (('name = "t"', 'name = "t"\nbogus = 1'), "bogus"),
    (("position = [0.0, 0.0, 1.0]", "position = [5.0, 0.0, 1.0]"), "agents[0].position"),
])
def test_bad_global_values_are_refused(tmp_path, replace, field):
    with pytest.raises(ScenarioError) as err:
        load_scenario(_write(tmp_path, replace=replace))
    assert field in str(err.value)


def test_cli_reports_a_bad_scenario_with_exit_status_2_and_no_traceback(tmp_path, capsys):
    p = _write(tmp_path, "half_angle_deg = 20.0")
    rc = main(["run", str(p), "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "half_angle_deg" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_unknown_scenario_name_lists_the_builtins(capsys):
    assert main(["run", "no-such-scenario", "--no-progress"]) == 2
    assert "experiment" in capsys.readouterr().err


def test_builtin_scenarios_load_and_round_trip_through_toml(tmp_path):
    assert {"experiment", "hemisphere-10"} <= set(builtin_names())
    for name in builtin_names():
        sc = load_scenario(name)
        p = tmp_path / f"{name}.toml"
        p.write_text(to_toml(sc))
        again = load_scenario(p)
        assert again.agents == sc.agents and again.domain == sc.domain and again.spacing == sc.spacing
        assert builtin_path(name).is_file()


def test_angles_are_read_in_degrees(tmp_path):
    sc = load_scenario(_write(tmp_path, "yaw_deg = 90.0\nhalf_angle_deg = 50.0"))
    assert sc.agents[0].yaw == pytest.approx(math.pi / 2)
    assert sc.agents[0].half_angle == pytest.approx(math.radians(50))


def test_overrides_are_validated():
    sc = load_scenario("experiment")
    with pytest.raises(ScenarioError, match="time.t_final"):
        sc.with_overrides(t_final=-5.0)


def test_scenario_from_dict_requires_agents():
    with pytest.raises(ScenarioError, match="agents"):
        scenario_from_dict({"name": "x"})


@pytest.mark.parametrize("value", ["1e300", "10000000000000000000000000000000000000000", "-1e16"])
def test_numbers_beyond_the_magnitude_limit_are_refused(tmp_path, value):
    """Found by the CLI fuzz: u_max = 1e300 overflowed Theorem 4's f^3; a huge integer overflowed float()."""
    p = _write(tmp_path, f"u_max = {value}")
    with pytest.raises(ScenarioError, match=r"agents\[0\].u_max = .*must be at most 1e\+15 in magnitude"):
        load_scenario(p)
