"""`taichi-cov scale` times a grid of short runs and fits log-log slopes."""
import json

import pytest

from taichi_cov.cli import main
from taichi_cov.errors import ScenarioError
from taichi_cov.studies import fit_slope, load_study


def _study(tmp_path, extra="", steps=3):
    p = tmp_path / "study.toml"
    p.write_text(f'base = "hemisphere-10"\nsteps = {steps}\nradius = [20.0, 30.0]\nagents = [2]\n' + extra)
    return p


def test_scale_writes_csv_json_and_plots(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["scale", str(_study(tmp_path)), "--out", str(out)]) == 0
    res = json.loads((out / "scale.json").read_text())
    assert len(res["points"]) == 2
    small, large = res["points"]
    assert large["domain_voxels"] > 3 * small["domain_voxels"]
    assert large["memory_bytes"] > 2 * small["memory_bytes"]
    assert 0.8 < res["slopes"]["radius"]["memory_bytes"] < 1.2  # memory follows the domain volume
    assert (out / "scale.csv").is_file() and (out / "scale_radius.png").stat().st_size > 0
    cap = capsys.readouterr()
    assert "slope" in cap.out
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


@pytest.mark.parametrize("extra,steps,field", [("", 0, "steps"), ('arch = ["tpu"]\n', 3, "arch"),
                                               ("bogus = 1\n", 3, "bogus"), ('executor = "mpi"\n', 3, "executor")])
def test_bad_study_values_are_refused(tmp_path, extra, steps, field):
    with pytest.raises(ScenarioError, match=field):
        load_study(_study(tmp_path, extra, steps))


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
             "step_ms": 0.1 * p["agents"] * (1 + p["radius"] / 1000), "memory_bytes": 4.5 * 2.1 * p["radius"] ** 3,
             "real_time_factor": 2000 / p["agents"]} for p in st.points]
    for axis, xkey in (("radius", "domain_voxels"), ("agents", "agents")):
        fig = scale_figure(rows, {axis: {"step_ms": 0.0, "memory_bytes": 1.0, "real_time_factor": 0.0}}, axis, xkey, st)
        fig.canvas.draw()
        for ax in fig.axes:
            assert ax.get_xticklabels() and not _overlaps(ax.get_xticklabels()), axis
            assert ax.get_yticklabels() and not _overlaps(ax.get_yticklabels()), axis
