"""Issue 24, case 1: neither a scenario nor a checkpoint can make CasADi run a command.

The payload (``jit = true, compiler = "shell", jit_options = {compiler = "touch MARKER;"}``) is first
shown to be live: handed to CasADi directly it creates the marker. Through taichi-cov every way in
(``plan``, ``run``, ``check-controller --scenario``, ``resume`` of a folder whose scenario.toml carries
it, a checkpoint crafted with the project's own encoder whose MPC settings carry it) is refused with
exit 2 and one line naming the key, and the marker never appears. Every key a scenario can send to
CasADi (the allow-list, both solvers) is walked: each builds, each wrong-typed value is refused.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
from pathlib import Path

import pytest

from controllers.mpc import MPCSettings, MPCTracker, _freeze
from controllers.solver_options import ALLOWED, REFUSED, _risky, check_solver_options
from hostile import jit_payload, local_scenario, toml_table
from taichi_cov.files.checkpoint import CheckpointError, decode_checkpoint, encode_checkpoint, scenario_digest
from taichi_cov.cli import CHECKPOINT, main
from taichi_cov.errors import SettingsError
from taichi_cov.scenario import load_scenario, to_toml


def _call(argv) -> tuple[int, str]:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main(argv)
    return code, err.getvalue()


def _assert_refused_one_line(code: int, err: str, key: str) -> None:
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in err, err


def test_the_payload_is_live_when_it_reaches_casadi(tmp_path):
    """Without the allow-list the payload runs its command: the tests below would catch a regression."""
    import casadi as ca

    marker = tmp_path / "ran"
    x = ca.SX.sym("x")
    opts = {**jit_payload(marker), "print_time": False, "ipopt": {"print_level": 0, "sb": "yes"}}
    with contextlib.suppress(RuntimeError):  # "compilation failed": the command ran all the same
        ca.nlpsol("s", "ipopt", {"x": x, "f": x ** 2}, opts)
    assert marker.exists()


def _evil_scenario(tmp_path: Path, solver: str = "ipopt") -> tuple[Path, Path]:
    marker = tmp_path / "ran"
    p = tmp_path / "evil.toml"
    p.write_text(local_scenario(settings=toml_table("mpc", {"solver": solver, "solver_options": jit_payload(marker)})))
    return p, marker


@pytest.mark.parametrize("solver", ["ipopt", "osqp"])
def test_plan_and_run_refuse_a_scenario_whose_mpc_options_run_a_command(tmp_path, solver):
    sc, marker = _evil_scenario(tmp_path, solver)
    _assert_refused_one_line(*_call(["plan", str(sc)]), "settings.mpc")
    code, err = _call(["run", str(sc), "--out", str(tmp_path / "out"), "--no-progress", "--no-plots"])
    _assert_refused_one_line(code, err, "mpc.solver_options.jit: refused")
    assert not marker.exists() and not (tmp_path / "out").exists()


def test_check_controller_refuses_the_scenario_before_any_plug_in_runs(tmp_path):
    sc, marker = _evil_scenario(tmp_path)
    for name in ("lyapunov_barrier", "mpc"):
        _assert_refused_one_line(*_call(["check-controller", name, "--scenario", str(sc)]), "solver_options.jit")
    assert not marker.exists()


def test_resume_refuses_a_folder_whose_scenario_carries_the_payload_even_with_an_empty_checkpoint(tmp_path):
    sc, marker = _evil_scenario(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "scenario.toml").write_text(sc.read_text())
    (run / CHECKPOINT).write_bytes(b"")
    _assert_refused_one_line(*_call(["resume", str(run), "--no-progress", "--no-plots"]), "solver_options.jit")
    assert not marker.exists()


def _smuggled_settings(marker: Path) -> MPCSettings:
    """MPCSettings carrying the payload, built past its validation (as a crafted file would describe it)."""
    good = MPCSettings()
    evil = object.__new__(MPCSettings)
    for f in dataclasses.fields(MPCSettings):
        object.__setattr__(evil, f.name, getattr(good, f.name))
    object.__setattr__(evil, "solver", "ipopt")
    object.__setattr__(evil, "solver_options", _freeze(jit_payload(marker)))
    return evil


def test_a_checkpoint_crafted_with_the_projects_encoder_cannot_smuggle_the_payload(tmp_path):
    """The allow-listed MPCSettings object goes through the scenario's validation when it is rebuilt."""
    marker = tmp_path / "ran"
    sc_path = tmp_path / "run" / "scenario.toml"
    sc_path.parent.mkdir()
    sc_path.write_text(local_scenario())
    sc = load_scenario(sc_path)
    sc_path.write_text(to_toml(sc))  # as `run` writes it
    digest = scenario_digest(load_scenario(sc_path))
    data = encode_checkpoint({"time": 0.0, "smuggled": _smuggled_settings(marker)}, digest)
    with pytest.raises(CheckpointError, match=r"refused: its controllers\.mpc:MPCSettings fails validation: "
                                              r"mpc\.solver_options\.jit: refused"):
        decode_checkpoint(data, digest, "ck.npz")
    (sc_path.parent / CHECKPOINT).write_bytes(data)
    _assert_refused_one_line(*_call(["resume", str(sc_path.parent), "--no-progress", "--no-plots"]),
                             "solver_options.jit")
    assert not marker.exists()


def test_a_tracker_rebuilt_from_state_revalidates_its_settings_and_its_build_checks_again(tmp_path):
    marker = tmp_path / "ran"
    tr = MPCTracker(mpc={"horizon": 3, "max_neighbours": 1})
    state = tr.__getstate__()
    state["settings"] = _smuggled_settings(marker)
    with pytest.raises(SettingsError, match="solver_options.jit"):
        MPCTracker.__new__(MPCTracker).__setstate__(state)
    object.__setattr__(tr, "settings", _smuggled_settings(marker))  # past every gate: _build still refuses
    with pytest.raises(SettingsError, match="solver_options.jit"):
        tr._build()
    assert not marker.exists()


@pytest.mark.parametrize("solver", sorted(ALLOWED))
def test_every_refused_key_is_refused_at_every_level_naming_it(solver):
    nested = next(k for k, v in ALLOWED[solver].items() if isinstance(v, dict))
    for key in REFUSED:
        for options, where in (({key: 1}, f"mpc.solver_options.{key}"),
                               ({nested: {key: 1}}, f"mpc.solver_options.{nested}.{key}")):
            with pytest.raises(SettingsError, match=rf"^{where.replace('.', '[.]')}: refused"):
                MPCSettings.from_mapping({"solver": solver, "solver_options": options})
    for key in ("linear_solver_lib", "custom_file", "my_plugin", "iteration_callback_x", "jit_foo"):
        with pytest.raises(SettingsError, match="refused"):
            check_solver_options(solver, {nested: {key: "x"}})


def _walk(table: dict, prefix: tuple = ()):
    for key, spec in table.items():
        if isinstance(spec, dict):
            yield from _walk(spec, prefix + (key,))
        else:
            yield prefix + (key,), spec


def _nest(path: tuple, value) -> dict:
    out = value
    for key in reversed(path):
        out = {key: out}
    return out


@pytest.mark.parametrize("solver", sorted(ALLOWED))
def test_every_key_a_scenario_can_send_to_casadi_builds_and_checks_its_type(solver):
    """The walk over the allow-list: no allowed key is a risky name, each builds a real solver with an
    allowed value, and a value of the wrong type is refused before CasADi sees it."""
    keys = list(_walk(ALLOWED[solver]))
    assert len(keys) >= 10
    for path, spec in keys:
        assert _risky(path[-1]) is None and path[-1] not in REFUSED, path
        tr = MPCTracker(mpc={"solver": solver, "horizon": 3, "max_neighbours": 1,
                             "solver_options": _nest(path, spec.example())})
        assert tr._solver is not None, path
        for wrong in ("yes please", [1], {"a": 1}, float("nan")):
            if spec.check(wrong) is None:
                continue
            with pytest.raises(SettingsError, match=r"mpc\.solver_options\." + r"\.".join(path)):
                MPCSettings.from_mapping({"solver": solver, "solver_options": _nest(path, wrong)})
    with pytest.raises(SettingsError, match="not an allowed"):
        MPCSettings.from_mapping({"solver": solver, "solver_options": {"expand": True}})


def test_the_default_options_lie_inside_the_allow_list():
    from controllers.mpc import _DEFAULT_OPTIONS

    for solver, opts in _DEFAULT_OPTIONS.items():
        assert check_solver_options(solver, opts) == opts
