"""`taichi-cov compare` runs one scenario per controller and writes one table and one plot."""
import csv
import json

import pytest

from taichi_cov.cli import main
from taichi_cov.errors import PluginError
from taichi_cov.scenario import load_scenario
from taichi_cov.studies import controller_variant


def test_compare_writes_table_and_plot(tmp_path, capsys):
    out = tmp_path / "cmp"
    rc = main(["compare", "experiment", "--controllers", "lyapunov_barrier,mpc", "--out", str(out),
               "--t-final", "120"])
    assert rc == 0
    rows = list(csv.DictReader(open(out / "compare.csv")))
    assert [r["controller"] for r in rows] == ["lyapunov_barrier", "mpc"]
    for r in rows:
        assert r["role"] == "tracker" and r["collisions"] == "0" and r["strandings"] == "0"
        assert float(r["mean_controller_ms"]) > 0
    assert (out / "compare.png").stat().st_size > 0 and (out / "compare.md").is_file()
    printed = capsys.readouterr().out
    assert "| mpc |" in printed and "final error reduction" in printed and "t_error_reduction" not in printed


def test_controller_variant_replaces_the_right_role():
    base = load_scenario("experiment")
    assert controller_variant(base, "mpc").tracker == "mpc"
    assert controller_variant(base, "gradient").local_controller == "gradient"
    with pytest.raises(PluginError, match="not installed"):
        controller_variant(base, "no-such-law")


def test_the_printed_comparison_has_readable_headers_times_and_percentages():
    from taichi_cov.studies import format_compare_table

    row = {"controller": "paper", "role": "tracker", "t_error_reduction_0.5": 1473.2, "t_error_reduction_0.8": None,
           "t_error_reduction_0.9": None, "t_error_reduction_0.95": None, "error_reduction": 0.589,
           "covered_fraction": 0.181, "sensed_fraction": 0.905, "min_pair_distance": 0.8114, "collisions": 0, "strandings": 0,
           "energy_used": 9.921, "mean_controller_ms": 0.0912, "mpc_fallbacks": None}
    lines = format_compare_table([row]).splitlines()
    assert lines[0] == ("| controller | 50 % error reduction | 80 % error reduction | 90 % error reduction "
                        "| 95 % error reduction | final error reduction | covered fraction | sensed fraction | min pair distance [m] "
                        "| collisions | strandings | energy Γ | tracker ms/call | MPC fallbacks |")
    assert lines[2] == "| paper | 1473 s | — | — | — | 58.9 % | 18.1 % | 90.5 % | 0.811 | 0 | 0 | 9.92 | 0.09 | — |"


def test_compare_refuses_a_local_law_and_a_tracker_that_give_the_same_set_up(tmp_path, capsys):
    from taichi_cov.cli import main

    # experiment's own local law and its own tracker: both runs would be experiment as it is
    assert main(["compare", "experiment", "--controllers", "gradient,lyapunov_barrier", "--out",
                 str(tmp_path / "c"), "--t-final", "1"]) == 2
    err = capsys.readouterr().err
    assert "give the same set-up" in err and "'gradient'" in err and "'lyapunov_barrier'" in err
    assert not (tmp_path / "c" / "gradient").exists()
    assert main(["compare", "experiment", "--controllers", "mpc,mpc", "--out", str(tmp_path / "d")]) == 2
    assert "mpc given twice" in capsys.readouterr().err


def test_compare_takes_seed_and_arch_and_says_what_it_runs(tmp_path, capsys):
    from taichi_cov.cli import main

    out = tmp_path / "c"
    assert main(["compare", "demo", "--controllers", "paper,lyapunov_barrier", "--out", str(out)]) == 2  # the same law
    capsys.readouterr()
    assert main(["compare", "experiment-hardware", "--controllers", "paper,mpc", "--out", str(out), "--t-final", "2",
                 "--seed", "7", "--arch", "cpu"]) == 0
    err = capsys.readouterr().err
    assert "compare experiment-hardware: 2 controllers (paper, mpc), seed 7, arch = cpu, t = 0 -> 2 s" in err
    for name in ("paper", "mpc"):
        s = json.loads((out / name / "summary.json").read_text())
        assert s["seed"] == 7 if "seed" in s else True
        assert "seed = 7" in (out / name / "scenario.toml").read_text()


def test_compare_refuses_laws_of_two_roles_naming_each_role(tmp_path, capsys):
    # 'paper' is the paper's tracker, not its local law: flown against a local law it would compare nothing
    assert main(["compare", "demo", "--controllers", "policy,paper", "--out", str(tmp_path / "c"), "--t-final", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith(
        "--controllers: 'paper' is a tracker and 'policy' a local law: compare laws of one role (the paper's local law "
        "is 'gradient', its tracker 'paper'; `taichi-cov controllers` lists each law's role)")
    assert not (tmp_path / "c").exists()


def test_compare_plots_the_covered_fraction_and_says_how_to_draw_each_run(tmp_path, capsys, monkeypatch):
    from taichi_cov.studies import compare as cmp

    drawn = {}
    real = cmp._plot
    monkeypatch.setattr(cmp, "_plot", lambda rows, base, path: (drawn.update(rows=rows), real(rows, base, path)))
    out = tmp_path / "c"
    assert main(["compare", "demo", "--controllers", "paper,mpc", "--out", str(out), "--t-final", "2",
                 "--no-progress"]) == 0
    assert all(len(r["_cf"]) == len(r["_t"]) > 1 for r in drawn["rows"]) and (out / "compare.png").stat().st_size > 0
    printed = capsys.readouterr().out
    assert f"draw them with `taichi-cov plot {out / 'paper'}` or `taichi-cov report {out / 'paper'}`" in printed
    assert main(["plot", str(out / "paper")]) == 0  # the line's command works
