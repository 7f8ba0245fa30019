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


def _actions(parser):
    import argparse

    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from ((f"{name} {x}", y) for x, y in _actions(sub))
        else:
            yield "/".join(a.option_strings) or a.dest, a


def test_every_option_and_argument_has_a_help_text():
    missing = [name for name, a in _actions(build_parser()) if not a.help]
    assert missing == []


def test_version_is_printed(capsys):
    from taichi_cov import __version__

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.strip() == f"taichi-cov {__version__}"


@pytest.mark.parametrize("argv", [["run"], ["run", "demo", "--t-final", "x"], ["nope"], ["compare", "demo"],
                                  ["run", "demo", "--arch", "tpu"]])
def test_a_usage_error_is_one_line(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    err = capsys.readouterr().err
    assert info.value.code == 2 and err.count("\n") == 1 and "error:" in err and "--help" in err, err


def test_help_texts_name_the_cross_section_plane_and_every_mesh_format(capsys):
    from taichi_cov.cli import MESH_FORMATS

    with pytest.raises(SystemExit):
        main(["export-domain", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert all(f in text for f in MESH_FORMATS)
    with pytest.raises(SystemExit):
        main(["animate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "plane y = 0 " not in text and "y = 0.5 m" in text


def test_a_closed_pipe_ends_quietly():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run(f"{sys.executable} -m taichi_cov.cli plan hemisphere-10 --t-final 90000 | head -n 2",
                       shell=True, capture_output=True, text=True, env=env, timeout=120, cwd=ROOT)
    assert p.stdout.count("\n") == 2 and p.stderr == "", p.stderr


def test_the_summary_gives_the_command_s_wall_time_and_its_parts(tmp_path):
    out = tmp_path / "demo"
    p = cli("run", "demo", "--out", str(out), "--t-final", "30", "--no-progress", "--checkpoint-every", "10")
    assert p.returncode == 0, p.stderr
    wb = json.loads((out / "summary.json").read_text())["wall_breakdown"]
    parts = ("stepping_seconds", "checkpoint_seconds", "results_seconds", "figures_seconds", "exports_seconds",
             "setup_seconds")
    assert all(wb[k] >= 0 for k in parts) and wb["figures_seconds"] > 0 and wb["checkpoint_seconds"] > 0
    assert abs(sum(wb[k] for k in parts) - wb["command_seconds"]) < 1e-6
    first = p.stdout.splitlines()[0]
    assert f"simulated in {wb['command_seconds']:.1f} s of wall time (stepping {wb['stepping_seconds']:.1f} s, " \
           f"checkpoints" in first and "figures" in first and "exports" in first, first
