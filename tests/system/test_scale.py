"""`taichi-cov scale` times a grid of short runs and fits log-log slopes."""
import json

import pytest

from taichi_cov.cli import main
from taichi_cov.errors import ScenarioError
from taichi_cov.studies import fit_slope, load_study


def _study(tmp_path, extra="", t_final=1.0, agents="agents = [2]\n"):
    p = tmp_path / "study.toml"
    p.write_text(f'base = "hemisphere-10"\nt_final = {t_final}\nradius = [20.0, 30.0]\n{agents}' + extra)
    return p


def test_scale_writes_csv_json_and_plots(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["scale", str(_study(tmp_path)), "--out", str(out)]) == 0
    res = json.loads((out / "scale.json").read_text())
    assert len(res["points"]) == 2
    small, large = res["points"]
    assert large["domain_voxels"] > 3 * small["domain_voxels"]
    assert large["memory_bytes"] > 2 * small["memory_bytes"]
    for r in (small, large):  # a whole step is the kernel, planning and the rest
        assert r["step_ms"] == pytest.approx(r["kernel_ms"] + r["planning_ms"] + r["other_ms"])
        assert r["steps"] == 4 and r["peak_rss"] > r["rss_before_grid"] > 0
        assert r["startup_s"] > 0 and r["checkpoint_bytes"] > 0 and r["checkpoint_s"] > 0
    assert 0.8 < res["slopes"]["radius"]["memory_bytes"] < 1.2  # memory follows the domain volume
    assert (out / "scale.csv").is_file() and (out / "scale_radius.png").stat().st_size > 0
    assert "slope" in capsys.readouterr().out


def test_fit_slope_recovers_a_power_law():
    assert fit_slope([1, 2, 4, 8], [3, 12, 48, 192]) == pytest.approx(2.0)


def test_a_scale_point_is_a_whole_run_with_the_protocol(tmp_path):
    """Without ``agents`` a point keeps the base's team and hybrid protocol: agents take off and plan waypoints."""
    out = tmp_path / "out"
    p = _study(tmp_path, "allow_unsafe = true\n", t_final=60.0, agents="")
    assert main(["scale", str(p), "--out", str(out)]) == 0
    pts = json.loads((out / "scale.json").read_text())["points"]
    assert [r["agents"] for r in pts] == [10, 10] and all(r["plans"] > 0 and r["planning_ms"] > 0 for r in pts)


@pytest.mark.parametrize("extra,t_final,field", [("", 0, "t_final"), ('arch = ["tpu"]\n', 1, "arch"),
                                                 ("bogus = 1\n", 1, "bogus"), ('executor = "mpi"\n', 1, "executor"),
                                                 ('allow_unsafe = "yes"\n', 1, "allow_unsafe")])
def test_bad_study_values_are_refused(tmp_path, extra, t_final, field):
    with pytest.raises(ScenarioError, match=field):
        load_study(_study(tmp_path, extra, t_final))


def test_scale_runs_on_ray_when_installed(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    assert main(["scale", str(_study(tmp_path, 'executor = "ray"\n')), "--out", str(out)]) == 0
    assert len(json.loads((out / "scale.json").read_text())["points"]) == 2
