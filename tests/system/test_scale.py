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
    cap = capsys.readouterr()
    assert "log-log slope against domain voxels (varying radius): step_ms " in cap.out  # as the figure says
    assert "taichi-cov: scale " in cap.err and "2 points of" in cap.err and "2/2" in cap.err  # start line, bar


def test_scale_takes_seed_and_arch(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["scale", str(_study(tmp_path)), "--out", str(out), "--seed", "5", "--arch", "cpu",
                 "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "arch cpu, seed 5" in err and "2/2" not in err
    assert {r["arch"] for r in json.loads((out / "scale.json").read_text())["points"]} == {"cpu"}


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


def _overlaps(labels) -> bool:
    boxes = [t.get_window_extent() for t in labels if t.get_text() and t.get_visible()]
    return any(a.overlaps(b) for k, a in enumerate(boxes) for b in boxes[k + 1:])


def test_scaling_figure_tick_labels_do_not_overlap():
    # close radii give a hemisphere's voxel counts within one decade: log axes' minor labels used to collide
    from taichi_cov.studies.scale import ScaleStudy, scale_figure

    st = ScaleStudy(radius=(20.0, 25.0, 30.0, 35.0, 40.0), agents=(1, 3))
    rows = [{"radius": p["radius"], "agents": p["agents"], "domain_voxels": int(2.1 * p["radius"] ** 3),
             "step_ms": 0.1 * p["agents"] * (1 + p["radius"] / 1000), "peak_rss": 2e8 + 4.5 * 2.1 * p["radius"] ** 3,
             "startup_s": 3.0 + 0.01 * p["radius"]} for p in st.points]
    for axis, xkey in (("radius", "domain_voxels"), ("agents", "agents")):
        fig = scale_figure(rows, {axis: {"step_ms": 0.0, "peak_rss": 1.0, "startup_s": 0.0}}, axis, xkey, st)
        fig.canvas.draw()
        for ax in fig.axes:
            assert ax.get_xticklabels() and not _overlaps(ax.get_xticklabels()), axis
            assert ax.get_yticklabels() and not _overlaps(ax.get_yticklabels()), axis


def test_the_scale_figure_and_console_name_what_the_slope_is_against_and_memory_is_in_mib():
    from taichi_cov.studies.scale import ScaleStudy, scale_figure, slope_against

    st = ScaleStudy(radius=(20.0, 30.0), agents=(2,))
    rows = [{"radius": p["radius"], "agents": 2, "domain_voxels": int(2.1 * p["radius"] ** 3), "step_ms": 1.0,
             "peak_rss": 300 * 2 ** 20 * p["radius"] / 20, "startup_s": 3.0} for p in st.points]
    fig = scale_figure(rows, {"radius": {"step_ms": 0.0, "peak_rss": 1.0, "startup_s": 0.0}}, "radius",
                       "domain_voxels", st)
    step, rss, _ = fig.axes
    assert rss.get_ylabel() == "peak RSS [MiB]" and list(rss.lines[0].get_ydata()) == [300.0, 450.0]
    assert step.get_xlabel() == "domain voxels (varying radius)"
    assert rss.get_title() == "log-log slope against domain voxels: 1.00"
    assert slope_against("spacing") == "domain voxels" and slope_against("agents") == "agents"
