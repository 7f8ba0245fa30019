"""Issue 31, items 2 and 3: every leaf of a decoded checkpoint is checked by value, and plug-ins are the scenario's.

A checkpoint crafted with the project's own encoder (its hashes then match) holding NaN or inf coverage, times,
energy or voltages, a position of 1e30, a mode outside the automaton's, a negative step count or a string
where a count belongs is refused at load with one line naming the file and the entry (exit 2 from ``resume``);
so is a state member without a rule (a new member cannot be missed) and a plug-in object of another class than
the scenario's ``[controllers]`` name (deviations 87, 88). The state of real runs of every kind passes.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import tomllib

import numpy as np
import pytest

from hostile import LOCAL_PAIR, small_toml
from small_scenarios import disturbances_toml, small_hybrid
from taichi_cov.cli import main
from taichi_cov.files.checkpoint import CheckpointError, decode_checkpoint, encode_checkpoint, read_checkpoint
from taichi_cov.files.state_schema import check_state, layout_of
from taichi_cov.scenario import scenario_from_dict
from taichi_cov.step.simulation import Simulation

DISTURBED = disturbances_toml(dropout_rate=0.2, loss_rate=0.01)


def _call(argv) -> tuple[int, str]:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main(argv)
    return code, err.getvalue()


def _roundtrip(sim) -> dict:
    """The state as a checkpoint holds it (the log's mark: deviation 100), encoded and decoded."""
    from taichi_cov.files.run_logs import RunLog

    st = {**sim.state_dict(), "log": RunLog("unused.log", sim.scenario_digest).mark()}
    return decode_checkpoint(encode_checkpoint(st, sim.scenario_digest), sim.scenario_digest, "ck")


def _check_log(sim, tmp_path) -> int:
    """Checkpoint ``sim`` into ``tmp_path``; check its log's records by their rules; the records it holds."""
    from taichi_cov.files.run_logs import read_log
    from taichi_cov.files.state_schema import check_logged

    ck = sim.checkpoint(tmp_path / "ck.npz")
    st = read_checkpoint(ck, sim.scenario_digest)
    lists, _ = read_log(ck, st["log"], sim.scenario_digest)
    check_logged(lists, st["grown"], "ck.log", layout_of(sim))
    return sum(map(len, lists.values()))


@pytest.mark.parametrize("kind", ["local", "hybrid", "disturbed", "decaying"])
def test_the_state_of_every_kind_of_run_passes_its_schema(kind, tmp_path):
    if kind == "local":
        sc = scenario_from_dict(tomllib.loads(small_toml("s-local", "local", agents=LOCAL_PAIR)), source="s")
    elif kind == "disturbed":
        sc = scenario_from_dict(tomllib.loads(small_toml("s-dist", "hybrid") + DISTURBED), source="s")
    else:
        sc = small_hybrid()
        if kind == "decaying":
            sc = dataclasses.replace(sc, decay_rate=0.01, accumulation="continuous", protocol="local",
                                     agents=sc.agents[:2])
    with Simulation(sc) as sim:
        check_state(_roundtrip(sim), "ck", layout_of(sim))  # the initial state
        assert _check_log(sim, tmp_path) > 0  # the initial log sample (its records: deviation 100)
        sim.run(6.0)
        check_state(_roundtrip(sim), "ck", layout_of(sim))
        assert _check_log(sim, tmp_path) > 0


@pytest.fixture(scope="module")
def hybrid_run(tmp_path_factory):
    """A small hybrid run's folder with a checkpoint at t = 1 s."""
    d = tmp_path_factory.mktemp("schema")
    (d / "s.toml").write_text(small_toml("schema", "hybrid"))
    code, err = _call(["run", str(d / "s.toml"), "--out", str(d / "out"), "--t-final", "1", "--checkpoint-every",
                       "0.5", "--no-progress", "--no-plots"])
    assert code == 0, err
    return d / "out"


def _craft(out, change) -> None:
    """Re-encode ``out``'s checkpoint with ``change(state)`` applied, as an attacker with the encoder would."""
    from taichi_cov.files.checkpoint import scenario_digest
    from taichi_cov.scenario import load_scenario

    ck = out / "checkpoint.npz"
    if not (out / "original.npz").exists():
        (out / "original.npz").write_bytes(ck.read_bytes())
    digest = scenario_digest(load_scenario(out / "scenario.toml"))
    state = read_checkpoint(out / "original.npz", digest)
    change(state)
    ck.write_bytes(encode_checkpoint(state, digest))


def _set(path: tuple, value):
    def change(state):
        node = state
        for k in path[:-1]:
            node = node[k]
        if isinstance(node, np.ndarray):
            node = node  # an element of an array
        node[path[-1]] = value
    return change


@pytest.mark.parametrize("path,value,fragment", [
    (("field", "q", 0), np.nan, r"state\['field'\]\['q'\] holds nan \(at \(0,\)\): must be finite, >= 0"),
    (("field", "q", 0), np.inf, r"state\['field'\]\['q'\] holds inf"),
    (("field", "now"), math.nan, r"state\['field'\]\['now'\] = nan: must be a number|state\['field'\]\['now'\] holds nan"),
    (("E",), math.inf, r"state\['E'\] holds inf"),
    (("time",), -1.0, r"state\['time'\] holds (-1\.0: must be finite, >= 0|negative values)"),
    (("agents", "voltage", 1), np.nan, r"state\['agents'\]\['voltage'\] holds nan \(at \(1,\)\)"),
    (("agents", "position", 0), np.array([1e30, 0.0, 0.0]), r"state\['agents'\]\['position'\] holds .*1e\+30.*agent 0"),
    (("agents", "mode", 2), 99, r"state\['agents'\]\['mode'\] holds 99 \(at \(2,\)\): must be finite, an integer, one of"),
    (("collisions",), "x", r"state\['collisions'\] = 'x': must be a number"),
    (("steps",), -7, r"state\['steps'\] holds -7: must be finite, >= 0, an integer"),
    (("steps",), 2.5, r"state\['steps'\] = 2\.5: must be an integer"),
    (("rng", "bit_generator"), "MT19937", r"state\['rng'\]\['bit_generator'\] = 'MT19937': must be one of"),
    (("surprise",), 1.0, r"state\['surprise'\] is not a member of the state \(no rule for it\): refused"),
    (("team", "extra"), 1, r"state\['team'\]\['extra'\] is not a member"),
])
def test_resume_refuses_a_crafted_checkpoint_naming_file_and_entry(hybrid_run, path, value, fragment):
    import re

    _craft(hybrid_run, _set(path, value))
    code, err = _call(["resume", str(hybrid_run), "--t-final", "2", "--no-progress", "--no-plots"])
    assert code == 2, err
    line = err.strip().splitlines()
    assert len(line) == 1 and f"{hybrid_run / 'checkpoint.npz'}: refused: " in line[0], err
    assert re.search(fragment, line[0]), line[0]


def test_resume_refuses_a_missing_state_member(hybrid_run):
    _craft(hybrid_run, lambda st: st.pop("footprint_voxels"))
    code, err = _call(["resume", str(hybrid_run), "--t-final", "2", "--no-progress", "--no-plots"])
    assert code == 2 and "state['footprint_voxels'] is missing" in err, err


def test_resume_refuses_plug_ins_the_scenario_does_not_name(hybrid_run):
    """MPC trackers swapped in under a scenario whose tracker is the barrier law (deviation 88)."""
    from controllers.mpc import MPCTracker

    from taichi_cov.scenario import load_scenario

    spec = load_scenario(hybrid_run / "scenario.toml").agents[0]
    _craft(hybrid_run, lambda st: st.__setitem__("trackers", [MPCTracker(spec) for _ in st["trackers"]]))
    code, err = _call(["resume", str(hybrid_run), "--t-final", "2", "--no-progress", "--no-plots"])
    assert code == 2, err
    assert f"{hybrid_run / 'checkpoint.npz'}: refused: state['trackers'][0] is a controllers.mpc:MPCTracker, but the " \
           "scenario's tracker for agent 0 is 'lyapunov_barrier'" in err, err


def test_resume_of_the_untouched_checkpoint_is_accepted(hybrid_run):
    _craft(hybrid_run, lambda st: None)
    code, err = _call(["resume", str(hybrid_run), "--t-final", "1.4", "--no-progress", "--no-plots"])
    assert code == 0, err


def test_a_state_rule_refuses_outside_resume_too():
    with Simulation(small_hybrid()) as sim:
        st = _roundtrip(sim)
        st["field"]["q"] = st["field"]["q"].copy()
        st["field"]["q"][3] = np.float32("nan")
        with pytest.raises(CheckpointError, match=r"^ck: refused: state\['field'\]\['q'\] holds nan"):
            check_state(st, "ck", layout_of(sim))
