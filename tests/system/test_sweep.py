"""`taichi-cov sweep`: a parameter grid times seeds, run through local processes or Ray, in one table."""
import csv
import json
import re

import pytest

from taichi_cov.cli import main
from taichi_cov.errors import ScenarioError
from taichi_cov.scenario import load_scenario
from taichi_cov.studies import comparable, load_sweep

from small_scenarios import small_toml

SCENARIO = small_toml("sweep-test", "hybrid", seed=None, time={"dt": 0.2, "t_final": 20.0}, agents=[{}, {}])


@pytest.fixture
def write_sweep(tmp_path):
    """Write tiny.toml and a sweep file of it (the given body after scenario/t_final lines); return its path."""
    (tmp_path / "tiny.toml").write_text(SCENARIO)

    def write(body: str, name: str = "sweep.toml", head: str = 'scenario = "tiny.toml"\nt_final = 6.0\n'):
        p = tmp_path / name
        p.write_text(head + body)
        return p
    return write


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def runs(out):
    return {r["run"]: r for r in json.loads((out / "sweep.json").read_text())["runs"]}


def test_local_and_ray_sweeps_give_identical_summaries(write_sweep, tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[distributed]')")
    sweep = write_sweep('seeds = [0, 1]\nworkers = 2\ncpus_per_task = 1\n'
                        '[parameters]\n"coverage.c_star" = [2.0, 3.0]\n')
    assert main(["sweep", str(sweep), "--backend", "local", "--out", str(tmp_path / "local")]) == 0
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)  # a local Ray, started by the test
    try:
        assert main(["sweep", str(sweep), "--backend", "ray", "--out", str(tmp_path / "ray")]) == 0
    finally:
        ray.shutdown()
    local, remote = runs(tmp_path / "local"), runs(tmp_path / "ray")
    assert sorted(local) == sorted(remote) == ["c_star=2.0,seed=0", "c_star=2.0,seed=1", "c_star=3.0,seed=0",
                                               "c_star=3.0,seed=1"]
    for name in local:
        assert local[name]["status"] == remote[name]["status"] == "ok"
        assert comparable(local[name]["summary"]) == comparable(remote[name]["summary"]), name
    assert local["c_star=2.0,seed=0"]["summary"] != local["c_star=3.0,seed=0"]["summary"]  # the parameter acts
    for rows in (local, remote):  # one fresh process per run, Taichi on the thread count it was given
        assert len({r["pid"] for r in rows.values()}) == len(rows)
        assert {(r["threads"], r["taichi_threads"]) for r in rows.values()} == {(1, 1)}


def test_the_grid_is_applied_and_a_rerun_skips_finished_runs(write_sweep, tmp_path, capsys):
    sweep = write_sweep('seeds = [4]\nworkers = 2\n[parameters]\n'
                        '"agents.sensing_range" = {start = 2.0, stop = 2.5, num = 2}\n')
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out)]) == 0
    names = ["sensing_range=2.0,seed=4", "sensing_range=2.5,seed=4"]
    for name, r_i in zip(names, (2.0, 2.5)):
        sc = load_scenario(out / name / "scenario.toml")  # the swept value reached every agent of the run
        assert [a.sensing_range for a in sc.agents] == [r_i, r_i] and sc.seed == 4 and sc.t_final == 6.0
    rows = read_csv(out / "sweep.csv")
    assert [(r["run"], r["agents.sensing_range"], r["seed"], r["status"]) for r in rows] == [
        (names[0], "2.0", "4", "ok"), (names[1], "2.5", "4", "ok")]
    assert rows[0]["error_reduction"] != rows[1]["error_reduction"]
    assert {"covered_fraction", "sensed_fraction", "collisions", "strandings", "t_error_reduction_0.5", "t_covered_0.9",
            "t_sensed_0.9", "wall_seconds"} <= set(rows[0])
    assert 0 <= float(rows[0]["covered_fraction"]) < float(rows[0]["sensed_fraction"]) <= 1
    first = runs(out)
    mtime = (out / names[0] / "summary.json").stat().st_mtime_ns
    (out / names[1] / "summary.json").unlink()  # as if that run had been killed before it finished
    capsys.readouterr()
    assert main(["sweep", str(sweep), "--out", str(out)]) == 0
    assert "2 runs: 1 ok, 1 skipped" in capsys.readouterr().out
    again = runs(out)
    assert [again[n]["status"] for n in names] == ["skipped", "ok"]
    assert (out / names[0] / "summary.json").stat().st_mtime_ns == mtime
    assert all(comparable(again[n]["summary"]) == comparable(first[n]["summary"]) for n in names)


def test_an_existing_folder_is_reused_only_for_the_same_sweep(write_sweep, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    sweep = write_sweep("seeds = [0]\n")
    assert main(["sweep", str(sweep), "--out", str(out)]) == 2
    assert "not a sweep folder" in capsys.readouterr().err and not (out / "sweep.toml").exists()
    (out / "notes.txt").unlink()
    assert main(["sweep", str(sweep), "--out", str(out)]) == 0
    other = write_sweep("seeds = [0, 1]\n", name="other.toml")
    assert main(["sweep", str(other), "--out", str(out)]) == 2
    assert "holds another sweep (seeds = [0] there, [0, 1] here)" in capsys.readouterr().err
    capsys.readouterr()
    assert main(["sweep", str(other), "--out", str(out), "--force"]) == 0
    assert "2 runs: 2 ok, 0 skipped" in capsys.readouterr().out


def test_a_failed_run_is_reported_and_does_not_stop_the_others(write_sweep, tmp_path, capsys):
    pytest.importorskip("taichi_cov_testplugin", reason="needs the test plug-ins: pip install -e tests/plugin_pkg")
    sweep = write_sweep('seeds = [0]\nworkers = 2\n[parameters]\n"controllers.local" = ["test_badshape", "gradient"]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out)]) == 1
    text = capsys.readouterr().out
    assert "2 runs: 1 ok, 0 skipped" in text and "1 failed" in text
    assert "failed: local=test_badshape,seed=0: PluginError: controller 'test_badshape' (local law of agent 0) returned" in text
    bad, good = read_csv(out / "sweep.csv")
    assert (bad["status"], good["status"]) == ("failed", "ok")
    assert "expected 4 finite numbers" in bad["error"] and bad["error_reduction"] == "" and good["error"] == ""
    assert float(good["error_reduction"]) > 0 and (out / good["run"] / "summary.json").is_file()
    assert not (out / bad["run"]).exists()
    assert main(["sweep", str(sweep), "--out", str(out)]) == 1  # the failed run is tried again, the other kept
    assert [r["status"] for r in read_csv(out / "sweep.csv")] == ["failed", "skipped"]


def test_ranges_expand_as_documented(write_sweep):
    spec = load_sweep(write_sweep('seeds = {start = 0, stop = 4}\n[parameters]\n'
                                  '"coverage.c_star" = {start = 0.1, stop = 0.4, step = 0.1}\n'
                                  '"settings.mpc.horizon" = {start = 5, stop = 15, num = 3}\n'
                                  '"agents[1].u_max" = [0.5, 1.0]\n'))
    assert spec.seeds == (0, 1, 2, 3)
    assert dict(spec.parameters) == {"coverage.c_star": (0.1, 0.2, 0.3), "settings.mpc.horizon": (5, 10, 15),
                                     "agents[1].u_max": (0.5, 1.0)}
    assert len(spec.points) == 3 * 3 * 2 * 4


BAD = [
    ('seeds = [0]\nbogus = 1\n', "bogus", "unknown key; allowed keys: scenario, seeds"),
    ('seeds = [0, -1]\n', r"seeds\[1\]", "must be an integer >= 0"),
    ('seeds = [1, 1]\n', "seeds", "must not repeat a seed"),
    ('seeds = {start = 3, stop = 3}\n', "seeds", "between 1 and"),
    ('workers = 0\n', "workers", r"must be an integer in \[1, 1024\]"),
    ('cpus_per_task = 1.5\n', "cpus_per_task", r"must be an integer in \[1, 1024\]"),
    ('arch = "tpu"\n', "arch", "must be one of cpu, cuda, vulkan, auto"),
    ('[parameters]\n"coverage.c_star" = [3.0, -1.0]\n', r'parameters\."coverage\.c_star" = -1\.0', "must be > 0"),
    ('[parameters]\n"coverage.c_star" = [3.0, 3.0]\n', r'parameters\."coverage\.c_star"', "must not repeat"),
    ('[parameters]\n"coverage.nope" = [1]\n', r'parameters\."coverage\.nope" = 1',
     "unknown key; allowed keys: accumulation, c1_units"),
    ('[parameters]\n"agents.sensing_range" = {start = 2.0, stop = 2.5}\n', r'parameters\."agents\.sensing_range"',
     r"is not a range: a range is \{start, stop, num\}"),
    ('[parameters]\n"agents.sensing_range" = {start = 2.0, stop = 1.0, step = 0.5}\n',
     r'parameters\."agents\.sensing_range"', "gives 0 values"),
    ('[parameters]\n"agents.sensing_range" = {start = 1.0, stop = 3.0, num = 3}\n',
     r'parameters\."agents\.sensing_range" = 1\.0', r"gives an invalid scenario: grid\.spacing = 0\.5: must be <= R/4"),
    ('[parameters]\n"agents[5].u_max" = [1.0]\n', r'parameters\."agents\[5\]\.u_max"', r"agents\[5\] does not exist"),
    ('[parameters]\n"coverage.c_star.x" = [1.0]\n', r'parameters\."coverage\.c_star\.x"',
     "c_star is a value, not a table"),
    ('[parameters]\nseed = [1, 2]\n', r'parameters\."seed"', "sweep seeds with the top-level seeds key"),
    ('[parameters]\n"defaults.mu" = [1.0]\n', r'parameters\."defaults\.mu"', "use agents.mu"),
    ('[parameters]\n"controllers.local" = ["gradient", "no_such_law"]\n', r'parameters\."controllers\.local" = '
     "'no_such_law'", "controller 'no_such_law' is not installed"),
    ('[parameters]\n"time.t_final" = [1.0]\n', "t_final", r'either t_final or parameters\."time\.t_final"'),
]


@pytest.mark.parametrize("body, field, allowed", BAD, ids=[b[1] for b in BAD])
def test_a_bad_sweep_file_is_refused_naming_the_field(write_sweep, body, field, allowed):
    path = write_sweep(body)
    with pytest.raises(ScenarioError) as info:
        load_sweep(path)
    assert re.search(rf"^{re.escape(str(path))}: {field}", str(info.value)), str(info.value)
    assert re.search(allowed, str(info.value)), str(info.value)


@pytest.mark.parametrize("head, field, allowed", [
    ("t_final = 5.0\n", "scenario", "is required"),
    ('scenario = "missing.toml"\n', "scenario", "no such file"),
    ('scenario = "tiny.toml"\nt_final = -1.0\n', "t_final", "must be > 0 s"),
])
def test_a_bad_scenario_or_run_length_is_refused(write_sweep, head, field, allowed):
    path = write_sweep("seeds = [0]\n", head=head)
    with pytest.raises(ScenarioError, match=rf"{re.escape(str(path))}: {field} = .*{allowed}"):
        load_sweep(path)


def test_the_cli_refuses_a_bad_sweep_before_any_work(write_sweep, tmp_path, capsys):
    path = write_sweep('[parameters]\n"coverage.c_star" = [3.0, 0.0]\n')
    out = tmp_path / "never"
    assert main(["sweep", str(path), "--out", str(out)]) == 2
    assert 'parameters."coverage.c_star" = 0.0: must be > 0' in capsys.readouterr().err and not out.exists()
    good = write_sweep("seeds = [0]\n", name="good.toml")
    assert main(["sweep", str(good), "--address", "ray://x:10001", "--out", str(out)]) == 2
    assert "--address = 'ray://x:10001': only with --backend ray" in capsys.readouterr().err and not out.exists()


def test_a_sweep_says_what_it_runs_shows_progress_and_takes_seed_and_arch(write_sweep, tmp_path, capsys):
    sweep = write_sweep('seeds = [0, 1]\n[parameters]\n"coverage.c_star" = [5.0, 10.0]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out), "--seed", "3", "--arch", "cpu"]) == 0
    cap = capsys.readouterr()
    assert "taichi-cov: sweep sweep.toml: 2 runs (2 parameter points x seeds 3)" in cap.err
    assert "arch = cpu" in cap.err and "2/2" in cap.err  # the start line and the bar over the runs
    assert sorted(r["seed"] for r in read_csv(out / "sweep.csv")) == ["3", "3"]
