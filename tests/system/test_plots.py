"""Figures, report, animation and exports from one short `taichi-cov run experiment`."""
import base64
import json
import re

import numpy as np
import pytest
import scipy.io

from taichi_cov.cli import main
from taichi_cov.pictures.plots import FIGURES
from taichi_cov.files.results import RunData, load_timeseries


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, arch):
    out = tmp_path_factory.mktemp("plots") / "exp"
    assert main(["run", "experiment", "--out", str(out), "--t-final", "60", "--no-progress"]) == 0
    return out


def _is_png(path):
    data = path.read_bytes()
    return len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"


def test_run_writes_every_figure_and_the_exports(run_dir):
    for name, _ in FIGURES:
        assert _is_png(run_dir / name), name
    for name in ("trajectories.mat", "covered_points.ply", "covered_voxels.ply"):
        assert (run_dir / name).stat().st_size > 0, name


def test_plot_command_redraws_the_figures(run_dir, capsys):
    for name, _ in FIGURES:
        (run_dir / name).unlink()
    assert main(["plot", str(run_dir), "--export"]) == 0
    printed = capsys.readouterr().out.split()
    for name, _ in FIGURES:
        assert _is_png(run_dir / name)
        assert str(run_dir / name) in printed
    assert str(run_dir / "trajectories.mat") in printed


def test_plot_refuses_a_folder_that_is_not_a_run(tmp_path, capsys):
    assert main(["plot", str(tmp_path)]) == 2
    assert "not a results folder" in capsys.readouterr().err


def test_no_plots_skips_figures(tmp_path, arch):
    out = tmp_path / "np"
    assert main(["run", "experiment", "--out", str(out), "--t-final", "2", "--no-progress", "--no-plots"]) == 0
    assert (out / "summary.json").is_file()
    assert not list(out.glob("*.png")) and not (out / "trajectories.mat").exists()


def test_report_embeds_every_figure_and_refuses_to_overwrite(run_dir, capsys):
    assert main(["report", str(run_dir)]) == 0
    html = (run_dir / "report.html").read_text()
    imgs = re.findall(r'<img alt="[^"]*" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert len(imgs) == len(FIGURES)
    assert all(base64.b64decode(b)[:4] == b"\x89PNG" for b in imgs)
    assert "Deployments" in html and "nominal launch" in html and "true launch" in html
    assert 'name = "experiment"' in html.replace("&quot;", '"')  # the scenario TOML
    # self-contained: no tag loads anything from outside (the inlined plotly.js mentions URLs in its code)
    assert not re.findall(r'<(?:script|link|img|iframe)\b[^>]*\b(?:src|href)="(?!data:)', html)
    capsys.readouterr()
    assert main(["report", str(run_dir)]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["report", str(run_dir), "--force"]) == 0


def test_animate_writes_a_gif(run_dir):
    out = run_dir / "small.gif"
    assert main(["animate", str(run_dir), "--out", str(out), "--frames", "8"]) == 0
    from PIL import Image

    with Image.open(out) as im:
        assert im.format == "GIF"
        assert im.n_frames == 8
    assert main(["animate", str(run_dir), "--out", str(out), "--frames", "8"]) == 2  # exists, no --force


def test_cross_section_animation_has_one_frame_per_snapshot(run_dir, tmp_path, capsys):
    from PIL import Image

    snaps = np.load(run_dir / "slices.npz")
    n = len(snaps["t"])
    assert n >= 2 and np.any(snaps["Q"][-1] > snaps["Q"][0])
    assert main(["animate", str(run_dir), "--cross-section", "--frames", "150"]) == 0
    out = run_dir / "cross_section.gif"
    with Image.open(out) as im:
        assert im.format == "GIF" and im.n_frames == n
        im.seek(0)
        first = np.asarray(im.convert("RGB"), dtype=int)
        im.seek(n - 1)
        last = np.asarray(im.convert("RGB"), dtype=int)
    assert np.abs(first - last).sum() > 0  # Q grew between the first and the last snapshot
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("summary.json", "timeseries.csv", "scenario.toml"):
        (bare / name).write_bytes((run_dir / name).read_bytes())
    capsys.readouterr()
    assert main(["animate", str(bare), "--cross-section"]) == 2
    assert "slices.npz" in capsys.readouterr().err


def test_mat_export_matches_the_timeseries(run_dir):
    m = scipy.io.loadmat(run_dir / "trajectories.mat")
    ts = load_timeseries(run_dir / "timeseries.csv")
    names = [str(c[0]) for c in m["mode_names"].ravel()]
    for key in ("t", "E", "covered_fraction", "error_reduction"):
        np.testing.assert_array_equal(m[key].ravel(), ts[key])
    n = m["pos"].shape[1]
    assert n == 3 and m["pos"].shape == (len(ts["t"]), 3, 3)
    for i in range(n):
        np.testing.assert_array_equal(m["pos"][:, i], np.stack([ts[f"x{i}"], ts[f"y{i}"], ts[f"z{i}"]], axis=1))
        np.testing.assert_array_equal(m["yaw"][:, i], ts[f"psi{i}"])
        np.testing.assert_array_equal(m["voltage"][:, i], ts[f"voltage{i}"])
        assert [names[c] for c in m["mode"][:, i]] == list(ts[f"mode{i}"])


def test_point_cloud_has_as_many_points_as_covered_voxels(run_dir):
    import tomllib

    import trimesh

    data = RunData(run_dir)
    Q, mask = data.Q, data.mask
    with open(run_dir / "scenario.toml", "rb") as fh:
        c_star = tomllib.load(fh)["coverage"]["c_star"]
    n_covered = int((mask & (Q >= c_star)).sum())
    loaded = trimesh.load(run_dir / "covered_points.ply")
    if n_covered:
        assert isinstance(loaded, trimesh.PointCloud) and len(loaded.vertices) == n_covered
    else:  # a 60 s run may cover no voxel fully: a valid empty PLY
        assert b"element vertex 0" in (run_dir / "covered_points.ply").read_bytes()


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory, arch):
    out = tmp_path_factory.mktemp("plots") / "demo"
    assert main(["run", "demo", "--out", str(out), "--t-final", "60", "--no-progress"]) == 0
    return out


def _figures_drawn(monkeypatch):
    """Record every figure plots.py saves (its axes stay readable after the file is written)."""
    import taichi_cov.pictures.plots as P

    drawn = {}

    def keep(fig, path):
        drawn[path.name] = fig
        fig.savefig(path, dpi=40)
        return path

    monkeypatch.setattr(P, "_save", keep)
    monkeypatch.setattr(P.plt, "close", lambda *a, **k: None)
    return drawn


def test_distances_without_two_agents_airborne_says_so_and_has_no_pair_legend(run_dir, monkeypatch):
    from taichi_cov.pictures.plots import RunData, plot_distances

    data = RunData(run_dir)
    assert data.airborne.sum(axis=1).max() < 2  # experiment, 60 s: only the first agent has taken off
    drawn = _figures_drawn(monkeypatch)
    plot_distances(data)
    ax = drawn["distances.png"].axes[0]
    assert ax.get_legend() is None and not ax.get_lines()
    assert [t.get_text() for t in ax.texts] == ["never two agents airborne at once: no distances to show"]


def test_distances_title_gives_the_every_step_minimum_and_says_the_lines_are_sampled(demo_dir, monkeypatch):
    import json

    from taichi_cov.pictures.plots import RunData, plot_distances

    s = json.loads((demo_dir / "summary.json").read_text())
    drawn = _figures_drawn(monkeypatch)
    plot_distances(RunData(demo_dir))
    title = drawn["distances.png"].axes[0].get_title()
    assert f"minimum {s['min_pair_distance']:.3f} m over every step" in title
    assert "sampled every 1 s" in title


def test_one_cross_section_plane_named_by_its_true_y_everywhere(demo_dir, monkeypatch):
    from taichi_cov.pictures.plots import RunData, cross_section_index, plot_cross_section, plot_sensing

    z = np.load(demo_dir / "slices.npz")
    data = RunData(demo_dir)
    j = int(z["j"])
    # the demo's 1 m grid has a layer boundary at y = 0: the plane is the layer above it, as the simulation keeps
    assert float(z["y"]) == pytest.approx(data.origin[1] + (j + 0.5) * data.spacing[1]) == pytest.approx(0.5)
    assert cross_section_index(data) == j
    assert np.allclose(z["Q"][-1], data.Q[:, j, :], atol=1e-4)  # the last snapshot is the final field's plane
    drawn = _figures_drawn(monkeypatch)
    plot_cross_section(data)
    plot_sensing(data)
    assert "plane y = 0.5 m" in drawn["cross_section.png"].axes[0].get_title()
    assert "plane y = 0.5 m" in drawn["sensing.png"]._suptitle.get_text()
    (demo_dir / "slices.npz").rename(demo_dir / "slices.bak")
    try:  # without snapshots the same rule picks the same layer
        assert cross_section_index(RunData(demo_dir)) == j
    finally:
        (demo_dir / "slices.bak").rename(demo_dir / "slices.npz")


def test_the_seed_band_legend_covers_no_curve(tmp_path, monkeypatch):
    # curves that fill every corner of both panels (up to 100 % early): no place inside an axes is free
    import numpy as np

    from taichi_cov.pictures import plots

    t = np.linspace(0, 300, 301)
    rise = np.clip(t / 60, 0, 1)
    bands = []
    for k in range(3):
        d = {"curves": np.array([rise, rise * 0.9]), "p5": rise * 0.9, "p50": rise * 0.95, "p95": rise}
        bands.append({"parameters": {"agents.sensing_range": 4.0 + k}, "seeds": [0, 1], "t": t,
                      "covered_fraction": d, "error_reduction": d})
    figs = []
    real_save = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path: (figs.append(fig), fig.canvas.draw(),
                                                           real_save(fig, path))[-1])
    plots.plot_seed_band(tmp_path / "band.png", bands, "band")
    (fig,) = figs
    legends = fig.legends + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    assert len(legends) == 1 and len(legends[0].get_texts()) == 6
    box = legends[0].get_window_extent()
    for ax in fig.axes:
        assert not box.overlaps(ax.get_window_extent()), "the legend lies on a panel"
    assert (tmp_path / "band.png").is_file()


def test_agents_count_from_0_in_figures_and_the_report_as_in_plan_and_summary():
    from taichi_cov.pictures.plots import _agent_label
    from taichi_cov.pictures.report import deployment_rows

    assert _agent_label(0) == "agent 0"
    rows = deployment_rows({"deployments": [{"agent": 0, "sortie": 0, "battery": 0, "nominal_takeoff": 0.0},
                                            {"agent": 2, "sortie": 1, "battery": 3, "nominal_takeoff": 5.0}]})
    assert [r[:3] for r in rows] == [["0", "1", "0"], ["2", "2", "3"]]


def test_the_report_says_agents_count_from_0_as_its_tables_and_legends_number_them(run_dir):
    from taichi_cov.pictures.report import build_report

    html = build_report(run_dir)
    assert "Agents (and batteries) count from 0" in html and "numbered from 1" not in html
    n = json.loads((run_dir / "summary.json").read_text())["n_agents"]
    mode_rows = re.findall(r"<tr><td[^>]*>(\d+)</td>", html.split("Time per automaton mode", 1)[1].split("</table>")[0])
    assert mode_rows == [str(i) for i in range(n)]  # the mode table: agent 0 .. N-1, as summary.json
