"""`taichi-cov compare` runs one scenario per controller and writes one table and one plot."""
import csv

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
    assert "mpc" in capsys.readouterr().out


def test_controller_variant_replaces_the_right_role():
    base = load_scenario("experiment")
    assert controller_variant(base, "mpc").tracker == "mpc"
    assert controller_variant(base, "gradient").local_controller == "gradient"
    with pytest.raises(PluginError, match="not installed"):
        controller_variant(base, "no-such-law")
