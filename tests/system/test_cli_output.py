"""What the command line prints: quiet by default, one-line errors, a summary at the end of a run."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from taichi_cov.cli import build_parser, main, run_summary_text

ROOT = Path(__file__).resolve().parents[2]


def cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    """The CLI in a fresh process (Taichi's banner is printed at its first import in a process)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("ENABLE_TAICHI_HEADER_PRINT", None)
    return subprocess.run([sys.executable, "-m", "taichi_cov.cli", *args], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=ROOT)


def test_scenarios_plan_and_controllers_print_no_banner_and_need_no_taichi():
    code = ("import sys, io, contextlib\nfrom taichi_cov.cli import main\n"
            "for argv in (['scenarios'], ['plan', 'demo'], ['controllers'], ['bound', '--u-max', '1', '--t-star', "
            "'100', '--radius', '20']):\n"
            "    with contextlib.redirect_stdout(io.StringIO()):\n"
            "        assert main(argv) == 0, argv\n"
            "print('taichi' in sys.modules)\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "False" and p.stderr == ""
    plan = cli("plan", "demo")
    assert plan.returncode == 0 and plan.stdout.startswith("demo: N = 6") and plan.stderr == ""


def test_a_run_is_quiet_and_ends_with_a_summary(tmp_path):
    out = tmp_path / "demo"
    p = cli("run", "demo", "--out", str(out), "--t-final", "30", "--no-plots", "--no-progress")
    assert p.returncode == 0, p.stderr
    both = p.stdout + p.stderr
    assert "[Taichi]" not in both and "Warning" not in both
    s = json.loads((out / "summary.json").read_text())
    assert p.stdout.splitlines()[0].startswith("demo: 30 s simulated in")
    assert f"error reduction   {100 * s['error_reduction']:.1f} %" in p.stdout
    assert f"results in {out}/" in p.stdout
    assert p.stderr.count("\n") == 1  # the one start line: scenario, agents, voxels, arch


def test_verbose_after_the_subcommand_shows_taichi_and_a_missing_gpu_is_one_notice(tmp_path):
    p = cli("run", "demo", "--out", str(tmp_path / "v"), "--t-final", "2", "--no-plots", "--no-progress",
            "--arch", "cuda", "--verbose")
    assert p.returncode == 0, p.stderr
    assert "[Taichi] version" in p.stdout
    arch = json.loads((tmp_path / "v" / "summary.json").read_text())["arch"]
    if arch == "cuda":
        pytest.skip("this machine has CUDA: no fallback to see")
    q = cli("run", "demo", "--out", str(tmp_path / "q"), "--t-final", "2", "--no-plots", "--no-progress",
            "--arch", "cuda")
    assert q.returncode == 0, q.stderr
    notices = [ln for ln in q.stderr.splitlines() if "notice" in ln]
    assert notices == ["taichi-cov: notice: --arch cuda requested but no cuda device is available here; "
                       "running on the CPU"]
    assert "Warning" not in q.stderr and "[Taichi]" not in q.stdout + q.stderr


@pytest.mark.parametrize("argv", [["--debug", "plan", "no-such"], ["plan", "no-such", "--debug"]],
                         ids=["before", "after"])
def test_debug_is_accepted_before_and_after_the_subcommand(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.rstrip().splitlines()[-1].startswith("taichi-cov: error: no-such")


def test_without_debug_an_error_is_one_line(capsys):
    assert main(["plan", "no-such"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_export_domain_refuses_an_unknown_format_and_an_existing_file(tmp_path, capsys):
    assert main(["export-domain", "experiment", str(tmp_path / "x.xyz")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ".stl" in err and "Traceback" not in err
    stl = tmp_path / "x.stl"
    assert main(["export-domain", "experiment", str(stl)]) == 0
    capsys.readouterr()
    assert main(["export-domain", "experiment", str(stl)]) == 2
    assert capsys.readouterr().err == f"taichi-cov: error: {stl}: exists (use --force to overwrite)\n"
    assert main(["export-domain", "experiment", str(stl), "--force"]) == 0


def test_help_has_no_rst_markup(capsys):
    parser = build_parser()
    texts = [parser.format_help()]
    for action in parser._subparsers._group_actions:
        texts += [sp.format_help() for sp in action.choices.values()]
    for t in texts:
        assert "``" not in t and "`" not in t and ":func:" not in t


def test_the_controllers_table_is_aligned(capsys):
    assert main(["controllers"]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = lines[0]
    starts = [header.index(h) for h in ("role", "package", "entry point")]
    for ln in lines[1:]:
        for c in starts:  # every column starts where its header does, after a gap
            assert ln[c - 2:c] == "  " and ln[c] != " ", ln


def test_summary_text_counts_in_the_singular_and_says_what_was_never_reached():
    s = {"scenario": "solo", "sim_seconds": 10.0, "wall_seconds": 1.0, "n_agents": 1, "error_reduction": 0.1,
         "covered_fraction": 0.0, "time_to": {"error_reduction": {"0.5": None, "0.9": None},
                                              "covered_fraction": {"0.5": None, "0.9": None}},
         "collisions": 1, "strandings": [], "min_pair_distance": None, "safe_distance": float("nan")}
    text = run_summary_text(s, Path("runs/solo"))
    assert "1 agent\n" in text and "1 collision," in text and "0 strandings" in text
    assert "50% not reached" in text and "never two agents airborne at once" in text
