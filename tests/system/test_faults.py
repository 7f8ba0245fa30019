"""Fault injection: each fault is handled as documented — fallback counted, clear error, nothing
partial presented as complete — plus checkpoint round trips and bad scenario inputs.

What each fault does (pinned here):

* a local-law / tracker plug-in that **raises** (``SystemExit`` included): a :class:`PluginFailure`
  naming the plug-in, its role and agent, the original chained (its traceback passes through
  ``Simulation._commands`` and the plug-in's frame); ``run`` leaves the simulation at its last
  checkpoint's state, which stays loadable. A KeyboardInterrupt from inside a plug-in is not wrapped.
  (The CLI side — exit 1, partial results, the time limit, double Ctrl-C — is in test_plugin_faults.py.)
* a plug-in that **returns** NaN, inf, a wrong shape or None: :class:`PluginError` naming the plug-in.
* the MPC solver failing: the run completes, every failed solve is answered by the
  Lyapunov-barrier tracker and counted in ``summary["controllers"]["mpc_fallbacks"]``.
* a bad battery CSV trace: :class:`ScenarioError` naming ``battery.curve`` at load.
* the disk refusing a write during ``RunResult.save`` / ``Simulation.checkpoint``: the OSError
  propagates, no file with a final name is truncated or half-written, temporary files are removed.
* a NaN in an agent's state: :class:`SimulationError` naming the agent, its mode and the step.
"""
from __future__ import annotations

import signal
import copy
import errno
import gc
import json
import os
import pickle
import threading
import time
import tomllib
import traceback
from pathlib import Path

import numpy as np
import pytest

from taichi_cov.files import results as results_mod
from taichi_cov.protocol.automaton import Mode
from taichi_cov.errors import PluginError, PluginFailure, ScenarioError, SimulationError
from taichi_cov.files.results import MANIFEST_NAME
from taichi_cov.scenario import load_scenario, scenario_from_dict
from taichi_cov.step.simulation import Simulation

from small_scenarios import LOCAL_PAIR, small_dict

FAULTS_INJECTED: list[str] = []  # documentation aid: one entry per fault test (see the report)


_OPEN: list = []


def open_sim(*args, **kwargs) -> Simulation:
    """A Simulation closed after the test (Taichi allows only so many live SNode trees per process)."""
    sim = Simulation(*args, **kwargs)
    _OPEN.append(sim)
    return sim


@pytest.fixture(autouse=True)
def _close_simulations():
    yield
    while _OPEN:
        sim = _OPEN.pop()
        if hasattr(sim, "close"):
            sim.close()
    gc.collect()


def base(protocol: str = "hybrid", **over) -> dict:
    """The small scenario of the system tests (``small_scenarios.small_dict``), 80 s, seed 3."""
    agents = None
    if protocol == "local":
        agents = [LOCAL_PAIR[0], {**LOCAL_PAIR[1], "yaw_deg": 90.0}, {"position": [0.0, 2.0, 2.0]}]
    kw = {"name": f"faults-{protocol}", "seed": 3, "agents": agents,
          "time": {"dt": 0.2, "t_final": 80.0, "log_every": 1.0}, **over}
    return small_dict(protocol, **kw)


def scenario(protocol: str = "hybrid", **over):
    return scenario_from_dict(base(protocol, **over), source=f"faults-{protocol}")


WALL_CLOCK = ("wall_seconds", "real_time_factor", "wall_breakdown")


def comparable(summary: dict) -> dict:
    """The summary without wall-clock fields (seconds, real-time factor, controller timings)."""
    s = copy.deepcopy(summary)
    for k in WALL_CLOCK:
        s.pop(k)
    for k in list(s["controllers"]):
        if k.endswith("_ms"):
            s["controllers"].pop(k)
    return s


# ============================================================================ shared warm simulations
@pytest.fixture(scope="module")
def _shared(arch):
    """One simulation per protocol, stepped 30 times, and its state (restored before every use)."""
    out = {}
    for protocol in ("local", "hybrid"):
        sim = Simulation(scenario(protocol), arch=arch)
        sim.step(30)
        out[protocol] = (sim, sim.state_dict())
    yield out
    for sim, _ in out.values():
        if hasattr(sim, "close"):
            sim.close()


@pytest.fixture
def warm(_shared):
    """``warm(protocol)``: the shared simulation reset to step 30 (fresh plug-in instances included)."""
    def get(protocol: str) -> Simulation:
        sim, st = _shared[protocol]
        sim.set_state(st)
        assert sim.steps == 30
        return sim

    return get


# ============================================================================ plug-in faults
@pytest.mark.parametrize("protocol", ["local", "hybrid"])
def test_a_local_law_that_raises_is_a_plugin_failure_and_run_keeps_the_last_checkpoint_state(arch, protocol,
                                                                                              tmp_path, monkeypatch):
    sim = open_sim(scenario(protocol), arch=arch)
    cls = type(sim.local_laws[0])  # patched on the class: the checkpoints hold the law instances
    calls = {"n": 0}
    real = cls.command

    def exploding(self, view):
        calls["n"] += 1
        if calls["n"] >= 40:
            raise RuntimeError("plug-in exploded (injected)")
        return real(self, view)

    monkeypatch.setattr(cls, "command", exploding)
    monkeypatch.delattr(cls, "command_batch")  # one call per agent, so the 40th call is one agent's
    ck = tmp_path / "ck.npz"
    with pytest.raises(PluginFailure, match=r"controller 'gradient' \(local law of agent \d\) raised RuntimeError: "
                                            r"plug-in exploded \(injected\) at t = [\d.]+ s \(step \d+\)") as err:
        sim.run(checkpoint_path=ck, checkpoint_every=1.0)
    assert (err.value.plugin, err.value.role, len(err.value.agents)) == ("gradient", "local", 1)
    cause = err.value.__cause__
    assert isinstance(cause, RuntimeError) and str(cause) == "plug-in exploded (injected)"
    assert "_commands" in [f.name for f in traceback.extract_tb(err.value.__traceback__)]
    assert "exploding" in [f.name for f in traceback.extract_tb(cause.__traceback__)]
    # the last periodic checkpoint is intact, and the simulation was put back to exactly its state
    restored = open_sim(sim.scenario, arch=arch)
    restored.restore(ck)
    assert 0 < restored.steps == sim.steps and np.all(np.isfinite(restored.pos))
    assert np.array_equal(restored.coverage, sim.coverage) and np.array_equal(restored.pos, sim.pos)
    assert comparable(restored.summary()) == comparable(sim.summary())
    FAULTS_INJECTED.append(f"local law raises ({protocol})")


def test_a_tracker_that_raises_is_a_plugin_failure_naming_it(warm):
    sim = warm("hybrid")

    def exploding(view):
        raise RuntimeError("tracker exploded (injected)")

    for tr in sim.trackers:  # both the one-agent and the batched entry point
        tr.command = exploding
        tr.command_batch = lambda views: exploding(views[0])
    with pytest.raises(PluginFailure, match=r"controller 'lyapunov_barrier' \(tracker of agents? [\d, ]+\) raised "
                                            r"RuntimeError: tracker exploded") as err:
        sim.step(int(60 / sim.dt))  # some agent leaves LOCAL mode well within a minute
    assert err.value.role == "tracker" and isinstance(err.value.__cause__, RuntimeError)
    FAULTS_INJECTED.append("tracker raises")


@pytest.mark.parametrize("code", [0, 3, None])
def test_a_plugin_calling_sys_exit_is_a_plugin_failure_not_an_exit(warm, code):
    sim = warm("local")
    steps = sim.steps

    def leaving(view):
        raise SystemExit(code)

    sim.local_laws[1].command = leaving
    sim.local_laws[1].command_batch = lambda views: leaving(views[0])
    with pytest.raises(PluginFailure, match=r"controller 'gradient' \(local law of agents? [\d, ]+\) raised "
                                            r"SystemExit") as err:
        sim.step(1)
    assert isinstance(err.value.__cause__, SystemExit) and sim.steps == steps


def test_a_keyboard_interrupt_inside_a_plugin_is_not_wrapped(warm):
    sim = warm("local")

    def interrupted(view):
        raise KeyboardInterrupt

    for law in sim.local_laws:
        law.command = interrupted
        law.command_batch = lambda views: interrupted(views[0])
    with pytest.raises(KeyboardInterrupt):
        sim.step(1)


def _slow_laws(sim, seconds: float) -> None:
    import time

    def slow(view):
        time.sleep(seconds)
        return [0.0, 0.0, 0.0, 0.0]

    for law in sim.local_laws:
        law.command = slow
        law.command_batch = lambda views: [slow(v) for v in views]


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(), reason="SIGALRM: main thread only")
def test_the_call_time_limit_stops_a_slow_plugin_in_the_main_thread(arch):
    from taichi_cov.errors import PluginTimeout

    import signal

    sim = open_sim(scenario("local", controllers={"call_time_limit": 0.05}), arch=arch)
    before = signal.getsignal(signal.SIGALRM)
    sim.step(2)  # fast plug-ins: the limit changes nothing
    _slow_laws(sim, 5.0)
    t0 = time.monotonic()
    with pytest.raises(PluginTimeout, match=r"controller 'gradient' \(local law of agents? [\d, ]+\) did not "
                                            r"return within controllers.call_time_limit = 0.05 s"):
        sim.step(1)
    assert time.monotonic() - t0 < 2.0
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)  # no timer left running
    assert signal.getsignal(signal.SIGALRM) is before  # the handler put back


def test_the_call_time_limit_is_off_outside_the_main_thread_with_a_warning(arch, caplog):
    sim = open_sim(scenario("local", controllers={"call_time_limit": 0.01}), arch=arch)
    _slow_laws(sim, 0.05)
    errors = []

    def body():
        try:
            sim.step(1)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    with caplog.at_level("WARNING", logger="taichi_cov"):
        t = threading.Thread(target=body)
        t.start()
        t.join(60)
    assert not errors and sim.steps == 1
    assert "call_time_limit = 0.01 s is off: it needs the main thread" in caplog.text


BAD_COMMANDS = {
    "nan": [np.nan, 0.0, 0.0, 0.0],
    "inf": [0.0, np.inf, 0.0, 0.0],
    "-inf": [0.0, 0.0, 0.0, -np.inf],
    "short": [0.1, 0.0, 0.0],
    "long": [0.1, 0.0, 0.0, 0.0, 0.0],
    "matrix": [[0.1, 0.0], [0.0, 0.0]],
    "scalar": 0.5,
    "none": None,
    "empty": [],
}


@pytest.mark.parametrize("kind", list(BAD_COMMANDS))
@pytest.mark.parametrize("protocol", ["local", "hybrid"])
def test_a_local_law_returning_a_bad_command_raises_plugin_error_naming_it(warm, protocol, kind):
    sim = warm(protocol)
    bad = BAD_COMMANDS[kind]
    for law in sim.local_laws:  # both the one-agent and the batched entry point
        law.command = lambda view, bad=bad: bad
        law.command_batch = lambda views, bad=bad: [bad] * len(views)
    with pytest.raises(PluginError, match=r"controller 'gradient' \(local law of agents? [\d, ]+\) returned .*expected "
                                          r"(4 finite numbers|a \(\d+, 4\) array).* at t = [\d.]+ s \(step \d+\)$"):
        sim.step(5)
    FAULTS_INJECTED.append(f"local law returns {kind} ({protocol})")


@pytest.mark.parametrize("kind", ["nan", "inf", "short", "none"])
def test_a_tracker_returning_a_bad_command_raises_plugin_error_naming_it(warm, kind):
    sim = warm("hybrid")
    bad = BAD_COMMANDS[kind]
    for tr in sim.trackers:  # both the one-agent and the batched entry point
        tr.command = lambda view, bad=bad: bad
        tr.command_batch = lambda views, bad=bad: [bad] * len(views)
    with pytest.raises(PluginError, match=r"controller 'lyapunov_barrier' \(tracker of agents? [\d, ]+\) returned .*"
                                          r"at t = [\d.]+ s \(step \d+\)$"):
        sim.step(int(60 / sim.dt))
    FAULTS_INJECTED.append(f"tracker returns {kind}")


def test_a_tracker_without_command_batch_is_called_once_per_agent(warm):
    """command_batch is optional: a tracker plug-in with only command still drives every agent."""
    class OneAtATime:
        role = "tracker"

        def __init__(self, inner):
            self.inner, self.calls = inner, 0

        def command(self, view):
            self.calls += 1
            return self.inner.command(view)

    sim = warm("hybrid")
    sim.trackers = [OneAtATime(t) for t in sim.trackers]
    sim.step(int(60 / sim.dt))
    assert sum(t.calls for t in sim.trackers) > 0


@pytest.mark.parametrize("bad", ["fast", [0.1, 0.0, 0.0, "x"], {"u": 0.1}, object()],
                         ids=["string", "list-with-string", "dict", "object"])
def test_a_local_law_returning_non_numbers_raises_plugin_error_naming_it(warm, bad):
    sim = warm("local")
    sim.local_laws[0].command = lambda view: bad
    sim.local_laws[0].command_batch = lambda views: [bad] * len(views)
    with pytest.raises(PluginError, match=r"controller 'gradient' \(local law of agents? [\d, ]+\) returned .* "
                                          r"\(step \d+\)$"):
        sim.step(1)


# ============================================================================ MPC solver failure
def _mpc_run(arch, monkeypatch, make_failure):
    from controllers import mpc

    make_failure(monkeypatch, mpc.MPCTracker)
    sc = scenario("hybrid", controllers={"tracker": "mpc"}, time={"dt": 0.2, "t_final": 80.0, "log_every": 1.0})
    sim = open_sim(sc, arch=arch)
    res = sim.run()
    return sim, res.summary


def _solve_raises(monkeypatch, cls):
    def boom(self, view):
        raise RuntimeError("injected: OSQP crashed")

    monkeypatch.setattr(cls, "_solve", boom)


def _solver_reports_infeasible(monkeypatch, cls):
    class FakeSolver:  # stands in for the CasADi qpsol Function: returns garbage and "primal infeasible"
        def __init__(self, nx, ng):
            self.nx, self.ng = nx, ng

        def __call__(self, **args):
            return {"x": np.full(self.nx, np.nan), "lam_g": np.zeros(self.ng), "lam_x": np.zeros(self.nx)}

        def stats(self):
            return {"success": False, "return_status": "primal infeasible"}

    real_build = cls._build

    def build(self):
        real_build(self)
        self._solver = FakeSolver(self._nx, self._ng)

    monkeypatch.setattr(cls, "_build", build)


def _solve_fails_every_other_call(monkeypatch, cls):
    real = cls._solve

    def flaky(self, view):
        self._flaky = getattr(self, "_flaky", 0) + 1
        if self._flaky % 2:
            raise RuntimeError("injected: intermittent solver failure")
        return real(self, view)

    monkeypatch.setattr(cls, "_solve", flaky)


@pytest.mark.parametrize("failure", [_solve_raises, _solver_reports_infeasible, _solve_fails_every_other_call],
                         ids=["solve-raises", "solver-infeasible", "every-other-call"])
def test_mpc_solver_failure_falls_back_and_is_counted(arch, monkeypatch, failure):
    sim, s = _mpc_run(arch, monkeypatch, failure)
    ctl = s["controllers"]
    assert ctl["tracker"] == ["mpc"]
    assert ctl["tracker_calls"] > 0
    assert ctl["mpc_fallbacks"] > 0
    if failure is not _solve_fails_every_other_call:
        assert ctl["mpc_fallbacks"] == ctl["tracker_calls"]  # every call failed, every call fell back
    else:
        assert 0 < ctl["mpc_fallbacks"] < ctl["tracker_calls"]
    assert s["sim_seconds"] == pytest.approx(80.0)
    assert s["collisions"] == 0 and s["strandings"] == []
    assert len(s["landings"]) >= 1
    assert all(rec["distance_from_O"] <= sim.scenario.automaton.eps2 for rec in s["landings"])
    FAULTS_INJECTED.append(f"mpc {failure.__name__}")


# ============================================================================ battery traces
def _trace_scenario(tmp_path: Path, rows: str, protocol: str = "hybrid") -> Path:
    (tmp_path / "trace.csv").write_text(rows)
    lines = ['name = "trace"', f'protocol = "{protocol}"', "[domain]", 'kind = "hemisphere"', "radius = 6.0",
             "[grid]", "spacing = 0.5", "[time]", "dt = 0.2", "t_final = 20.0", "[coverage]", "c_star = 3.0",
             "[battery]", "t_star = 60.0", "lifespans = [55.0]", 'curve = "trace.csv"', "[automaton]",
             "eps1 = 50.0", "eps2 = 0.5", "kappa = 1.5", "[defaults]", "sensing_range = 2.5", "body_radius = 0.3",
             "mu = 20.0", "[[agents]]", "position = [1.0, 0.0, 1.0]"]
    p = tmp_path / "trace.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


GOOD_TRACE = "time,volts\n0,12.6\n100,12.0\n200,11.2\n300,10.0\n"
BAD_TRACES = {
    "ends-before-cutoff": ("time,volts\n0,12.6\n100,12.0\n200,11.2\n", "never reaches the cutoff"),
    "non-monotone-volts": ("time,volts\n0,12.6\n100,11.0\n150,12.2\n300,10.0\n", "non-increasing"),
    "time-goes-back": ("time,volts\n0,12.6\n100,12.0\n90,11.0\n300,10.0\n", "strictly increasing"),
    "one-row": ("time,volts\n0,12.6\n", "at least 2 rows"),
    "starts-at-cutoff": ("0,10.0\n100,9.5\n", "start above"),
    "not-numbers": ("time,volts\n0,12.6\nabc,def\n", "not numbers"),
    "one-column": ("0\n1\n", "two columns"),
    "nan": ("0,12.6\n100,nan\n200,10.0\n", "finite"),
    "empty": ("", "0 data row"),
}


@pytest.mark.parametrize("kind", list(BAD_TRACES))
def test_a_bad_voltage_trace_is_refused_at_load_naming_battery_curve(tmp_path, kind):
    rows, fragment = BAD_TRACES[kind]
    p = _trace_scenario(tmp_path, rows)
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    msg = str(err.value)
    assert err.value.field == "battery.curve" and "battery.curve" in msg
    assert str(p) in msg and fragment in msg, msg
    FAULTS_INJECTED.append(f"battery trace {kind}")


def test_a_missing_voltage_trace_is_refused_at_load(tmp_path):
    p = _trace_scenario(tmp_path, GOOD_TRACE)
    (tmp_path / "trace.csv").unlink()
    with pytest.raises(ScenarioError, match="battery.curve") as err:
        load_scenario(p)
    assert "cannot read" in str(err.value)


def test_a_good_voltage_trace_loads_and_flies(arch, tmp_path):
    sc = load_scenario(_trace_scenario(tmp_path, GOOD_TRACE))
    sim = open_sim(sc, arch=arch)
    sim.step(20)
    v = sim.voltage[sim.airborne]
    assert len(v) == 1 and 10.0 < v[0] <= 12.6


# ============================================================================ disk refusing writes
@pytest.fixture(scope="module")
def small_result(arch):
    sim = Simulation(scenario("local", time={"dt": 0.2, "t_final": 4.0, "log_every": 1.0}), arch=arch)
    res = sim.run()
    yield res
    if hasattr(sim, "close"):
        sim.close()


def _no_temp_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def _fail_nth(monkeypatch, name: str, n: int):
    """Make os.<name> raise ENOSPC on its n-th call (1-based); returns the call log."""
    real = getattr(os, name)
    calls = []

    def fake(*args, **kwargs):
        calls.append(args)
        if len(calls) == n:
            raise OSError(errno.ENOSPC, "No space left on device (injected)")
        return real(*args, **kwargs)

    monkeypatch.setattr(results_mod.os, name, fake)
    return calls


def test_save_refused_on_the_second_rename_leaves_no_partial_file(small_result, tmp_path, monkeypatch):
    out = tmp_path / "run"
    _fail_nth(monkeypatch, "replace", 3)  # 1: the manifest (written first), 2: scenario.toml
    with pytest.raises(OSError, match="No space left"):
        small_result.save(out)
    monkeypatch.undo()
    names = sorted(p.name for p in out.iterdir())
    assert names == [MANIFEST_NAME, "scenario.toml"], names  # complete files only; none carries a partial one
    tomllib.loads((out / "scenario.toml").read_text())  # and it is complete
    assert _no_temp_files(out) == []
    FAULTS_INJECTED.append("save: rename refused")


def test_save_refused_on_fsync_leaves_no_partial_file(small_result, tmp_path, monkeypatch):
    out = tmp_path / "run"
    # manifest, scenario.toml, timeseries.csv ok; the next file refused (summary.json comes last, deviation 100:
    # a folder without it is an unfinished run, which resume continues)
    _fail_nth(monkeypatch, "fsync", 4)
    with pytest.raises(OSError, match="No space left"):
        small_result.save(out)
    monkeypatch.undo()
    assert sorted(p.name for p in out.iterdir()) == sorted([MANIFEST_NAME, "scenario.toml", "timeseries.csv"])
    assert (out / "timeseries.csv").read_text().count("\n") == len(small_result.series.t) + 1  # whole, not partial
    FAULTS_INJECTED.append("save: fsync refused")


def test_save_refused_mid_write_leaves_no_partial_file(small_result, tmp_path, monkeypatch):
    out = tmp_path / "run"
    real_fdopen = os.fdopen
    count = {"n": 0}

    class HalfWriter:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()
            return False

        def write(self, data):
            self.fh.write(data[: len(data) // 2])  # half the bytes reach the disk, then it is full
            raise OSError(errno.ENOSPC, "No space left on device (injected)")

        def __getattr__(self, name):
            return getattr(self.fh, name)

    def fdopen(fd, *a, **k):
        count["n"] += 1
        fh = real_fdopen(fd, *a, **k)
        return HalfWriter(fh) if count["n"] == 3 else fh  # 1: the manifest, 2: scenario.toml

    monkeypatch.setattr(results_mod.os, "fdopen", fdopen)
    with pytest.raises(OSError, match="No space left"):
        small_result.save(out)
    monkeypatch.undo()
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST_NAME, "scenario.toml"]
    FAULTS_INJECTED.append("save: write cut short")


def test_resave_refused_keeps_the_previous_complete_files(small_result, tmp_path, monkeypatch):
    out = tmp_path / "run"
    small_result.save(out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {"scenario.toml", "summary.json", "timeseries.csv", "coverage.npz"} <= set(before)
    changed = copy.copy(small_result)
    changed.summary = dict(small_result.summary, covered_fraction=-1.0)  # so a rewrite would differ
    _fail_nth(monkeypatch, "replace", 2)
    with pytest.raises(OSError):
        changed.save(out, force=True)
    monkeypatch.undo()
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(after) == set(before)
    for name in ("summary.json", "timeseries.csv", "coverage.npz"):
        assert after[name] == before[name], f"{name} was modified by a failed save"
    assert _no_temp_files(out) == []
    FAULTS_INJECTED.append("re-save: rename refused")


def test_checkpoint_refused_keeps_the_previous_checkpoint(arch, tmp_path, monkeypatch):
    sim = open_sim(scenario("hybrid"), arch=arch)
    sim.step(20)
    ck = tmp_path / "ck.npz"
    sim.checkpoint(ck)
    good = ck.read_bytes()
    sim.step(20)
    _fail_nth(monkeypatch, "replace", 1)
    with pytest.raises(OSError, match="No space left"):
        sim.checkpoint(ck)
    monkeypatch.undo()
    assert ck.read_bytes() == good
    assert _no_temp_files(tmp_path) == []
    again = open_sim(sim.scenario, arch=arch)
    again.restore(ck)
    assert again.steps == 20
    FAULTS_INJECTED.append("checkpoint: rename refused")


# ============================================================================ NaN in the state


@pytest.mark.parametrize("protocol", ["local", "hybrid"])
@pytest.mark.parametrize("what", ["position", "yaw"])
def test_a_nan_in_an_agents_state_names_agent_mode_and_step(warm, protocol, what):
    sim = warm(protocol)
    air = np.flatnonzero(sim.airborne)
    i = int(air[-1])
    mode = Mode(int(sim.mode[i])).name
    if what == "position":
        sim.pos[i, 1] = np.nan
    else:
        sim.yaw[i] = np.nan
    with pytest.raises(SimulationError) as err:
        sim.step(1)
    msg = str(err.value)
    assert f"non-finite {what} for agent {i}" in msg
    assert f"in mode {Mode(int(sim.mode[i])).name}" in msg and "at step 31" in msg, msg
    assert mode in ("LOCAL", "GLOBAL", "TRANSFER", "SCAN_MOVE", "SCAN_YAW")
    FAULTS_INJECTED.append(f"NaN {what} ({protocol})")


def test_a_nan_mid_run_keeps_the_last_good_checkpoint(arch, tmp_path):
    sim = open_sim(scenario("hybrid"), arch=arch)
    real = sim._move

    def poisoned(cmd):
        applied = real(cmd)
        if sim.steps == 57:  # inside step 58
            sim.pos[int(np.flatnonzero(sim.airborne)[0])] = np.nan
        return applied

    sim._move = poisoned
    ck = tmp_path / "ck.npz"
    with pytest.raises(SimulationError, match="at step 58"):
        sim.run(checkpoint_path=ck, checkpoint_every=2.0)
    good = open_sim(sim.scenario, arch=arch)
    good.restore(ck)
    assert good.steps == 50 and np.all(np.isfinite(good.pos))
    FAULTS_INJECTED.append("NaN mid-run with checkpoints")


# ============================================================================ checkpoint round trip
def _checkpoint_round_trip(sc, k: int, arch, tmp_path):
    """Run a to step 2k with a checkpoint at k; restore it into a fresh b and step b to 2k."""
    a = open_sim(sc, arch=arch)
    a.step(k)
    ck = a.checkpoint(tmp_path / "ck.npz")
    a.step(k)
    b = open_sim(sc, arch=arch)
    b.restore(ck)
    assert b.steps == k
    b.step(k)
    return a, b


@pytest.mark.parametrize("protocol", ["local", "hybrid"])
def test_checkpoint_round_trip_is_bitwise(arch, protocol, tmp_path):
    """Checkpoint at step k, continue to 2k; a fresh Simulation restored at k and stepped k more agrees bitwise."""
    k = 160  # 32 s: take-offs, mode switches and (hybrid) the first cutoffs lie on both sides
    a, b = _checkpoint_round_trip(scenario(protocol), k, arch, tmp_path)
    assert np.array_equal(a.coverage, b.coverage)
    assert np.array_equal(a.pos, b.pos) and np.array_equal(a.yaw, b.yaw)
    assert np.array_equal(a.mode, b.mode) and np.array_equal(a.airborne, b.airborne)
    assert np.array_equal(a.voltage, b.voltage, equal_nan=True)
    assert a.E == b.E and a.covered == b.covered and a.time == b.time
    assert comparable(a.summary()) == comparable(b.summary())
    ra, rb = a.result(), b.result()
    for key, val in ra.series.arrays().items():
        assert np.array_equal(val, rb.series.arrays()[key], equal_nan=True), key
    if protocol == "hybrid":
        assert a.summary()["landings"], "the window should contain a landing"


def test_checkpoint_round_trip_with_the_mpc_tracker(arch, tmp_path):
    a, b = _checkpoint_round_trip(scenario("hybrid", controllers={"tracker": "mpc"}), 100, arch, tmp_path)
    assert np.array_equal(a.coverage, b.coverage) and np.array_equal(a.pos, b.pos)
    assert comparable(a.summary()) == comparable(b.summary())


def test_a_checkpoint_of_another_scenario_is_refused(warm, tmp_path):
    from taichi_cov.files.checkpoint import CheckpointError

    sim = warm("local")
    other = Simulation(scenario("local", seed=sim.scenario.seed + 1))
    ck = other.checkpoint(tmp_path / "other.npz")
    other.close()
    with pytest.raises(CheckpointError, match="another scenario or grid"):
        sim.restore(ck)
    assert sim.steps == 30  # untouched


def test_an_old_pickle_checkpoint_is_refused_unread(warm, tmp_path):
    from taichi_cov.files.checkpoint import CheckpointError

    sim = warm("local")
    p = tmp_path / "old.pkl"
    p.write_bytes(pickle.dumps({"version": 1, "state": {}}))
    with pytest.raises(CheckpointError, match="pickle file"):
        sim.restore(p)


def test_ctrl_c_inside_a_step_checkpoints_a_resumable_state(arch, tmp_path, monkeypatch):
    sc = scenario("local", time={"dt": 0.2, "t_final": 30.0, "log_every": 1.0})
    ref = open_sim(sc, arch=arch)
    ref.run()
    sim = open_sim(sc, arch=arch)
    cls = type(sim.local_laws[0])
    real, calls = cls.command, {"n": 0}

    def interrupted(self, view):
        calls["n"] += 1
        if calls["n"] == 3 * 60 + 1:  # agent 0's law in step 61 (three agents, all in LOCAL)
            # the user's second Ctrl-C ("stop now") while the plug-in runs: a real SIGINT, counted by the run
            # loop's handler (deviation 95: a KeyboardInterrupt with no SIGINT behind it is the plug-in's failure)
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)
        return real(self, view)

    monkeypatch.setattr(cls, "command", interrupted)
    monkeypatch.delattr(cls, "command_batch")  # one call per agent: call 181 is agent 0's in step 61
    ck = tmp_path / "ck.npz"
    with pytest.raises(KeyboardInterrupt):
        sim.run(checkpoint_path=ck, checkpoint_every=5.0)
    monkeypatch.undo()
    # step 61 died half-way (Q already updated): the simulation is back at the last checkpoint, step 50,
    # exactly as a run stopped there (so the partial results are those of a completed step)
    assert sim.steps == 50
    at50 = open_sim(sc, arch=arch)
    at50.step(50)
    assert np.array_equal(at50.coverage, sim.coverage) and np.array_equal(at50.pos, sim.pos)
    assert comparable(at50.summary()) == comparable(sim.summary())
    resumed = open_sim(sc, arch=arch)
    resumed.restore(ck)
    resumed.run()
    assert np.array_equal(ref.coverage, resumed.coverage)
    assert comparable(ref.summary()) == comparable(resumed.summary())


def _can_signal_self() -> bool:
    import signal

    return threading.current_thread() is threading.main_thread() and \
        signal.getsignal(signal.SIGINT) is not signal.SIG_IGN


@pytest.mark.skipif(not _can_signal_self(), reason="needs SIGINT handled in the main thread")
def test_a_second_ctrl_c_during_a_checkpoint_write_waits_for_it(arch, tmp_path, monkeypatch):
    """Both Ctrl-Cs land while a checkpoint is written: it is completed, then the run stops at the state it holds."""
    import signal

    from taichi_cov.files import checkpoint as checkpoint_mod
    from taichi_cov.files.checkpoint import read_checkpoint, scenario_digest

    sim = open_sim(scenario("local", time={"dt": 0.2, "t_final": 30.0, "log_every": 1.0}), arch=arch)
    real = checkpoint_mod.write_checkpoint
    writes = []

    def interrupted_write(path, state, digest, **kw):
        if not writes:
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
        writes.append(state["steps"])
        return real(path, state, digest, **kw)

    monkeypatch.setattr(checkpoint_mod, "write_checkpoint", interrupted_write)
    ck = tmp_path / "ck.npz"
    with pytest.raises(KeyboardInterrupt):
        sim.run(checkpoint_path=ck, checkpoint_every=2.0)
    assert writes == [10, 10] and sim.steps == 10  # the periodic one at step 10, then the stop's own
    assert read_checkpoint(ck, scenario_digest(sim.scenario))["steps"] == 10


# ============================================================================ bad inputs
def _set(d: dict, dotted: str, value):
    keys = dotted.split(".")
    cur = d
    for k in keys[:-1]:
        if k.startswith("agents["):
            cur = cur["agents"][int(k[7:-1])]
        else:
            cur = cur.setdefault(k, {})
    last = keys[-1]
    if last.startswith("agents[") and last.endswith("]"):
        d["agents"][int(last[7:-1])] = value
    else:
        cur[last] = value


# (protocol, dotted key in the scenario table, bad value, field the message must name)
BAD_INPUTS = [
    ("hybrid", "battery.lifespans", [70.0], "battery.lifespans[0]"),
    ("hybrid", "battery.lifespans", [30.0, 60.5], "battery.lifespans[1]"),
    ("hybrid", "battery.lifespans", [0.0], "battery.lifespans[0]"),
    ("hybrid", "battery.lifespans", "long", "battery.lifespans"),
    ("hybrid", "agents[1].lifespans", [61.0], "agents[1].lifespans[0]"),
    ("hybrid", "agents[0].lifespans", [-5.0], "agents[0].lifespans[0]"),
    ("local", "seed", -1, "seed"),
    ("local", "seed", 1.5, "seed"),
    ("local", "seed", True, "seed"),
    ("local", "seed", "7", "seed"),
    ("local", "dtype", "f16", "dtype"),
    ("local", "dtype", 64, "dtype"),
    ("local", "protocol", "global", "protocol"),
    ("local", "protocol", 1, "protocol"),
    ("local", "settings", 5, "settings"),
    ("local", "settings", {"mpc": 5}, "settings"),
    ("local", "settings", {"mpc": {"horizon": 5}, "gradient": [1]}, "settings"),
    ("local", "time.log_every", 0.1, "time.log_every"),
    ("local", "time.log_every", 0.0, "time.log_every"),
    ("local", "time.dt", 0.0, "time.dt"),
    ("local", "time.t_final", -1.0, "time.t_final"),
    ("local", "time.dt", "fast", "time.dt"),
    ("local", "time", 5, "time"),
    ("hybrid", "automaton.eps1", 0.0, "automaton.eps1"),
    ("hybrid", "automaton.eps2", -0.1, "automaton.eps2"),
    ("hybrid", "automaton.eps2", 0.0, "automaton.eps2"),
    ("hybrid", "automaton.eps3", 0.0, "automaton.eps3"),
    ("hybrid", "automaton.kappa", 0.0, "automaton.kappa"),
    ("hybrid", "automaton.scan_yaw_rate", -1.0, "automaton.scan_yaw_rate"),
    ("hybrid", "automaton.yaw_gain", 0.0, "automaton.yaw_gain"),
    ("hybrid", "automaton.watchdog_time", 0.0, "automaton.watchdog_time"),
    ("hybrid", "automaton.watchdog_speed", -1e-3, "automaton.watchdog_speed"),
    ("hybrid", "automaton.eps1", "big", "automaton.eps1"),
    ("hybrid", "automaton.epsilon1", 3.0, "automaton.epsilon1"),
    ("hybrid", "global.r_z_fraction", 0.0, "global.r_z_fraction"),
    ("hybrid", "global.r_z_fraction", 1.0, "global.r_z_fraction"),
    ("hybrid", "global.r_z_fraction", 1.5, "global.r_z_fraction"),
    ("hybrid", "global.r_z_fraction", -0.25, "global.r_z_fraction"),
    ("hybrid", "global.gamma", [0.01, 0.01, 0.01], "global.gamma"),
    ("hybrid", "global.gamma", [0.01] * 5, "global.gamma"),
    ("hybrid", "global.gamma", 0.01, "global.gamma"),
    ("hybrid", "global.gamma", [0.01, 0.01, 0.01, 0.0], "global.gamma[3]"),
    ("hybrid", "global.gamma", [0.01, "x", 0.01, 0.01], "global.gamma[1]"),
    ("hybrid", "global.lambda0", 0.0, "global.lambda0"),
    ("hybrid", "global.lambda1", -1.0, "global.lambda1"),
    ("hybrid", "battery.t_star", 0.0, "battery.t_star"),
    ("hybrid", "battery.v_cutoff", 13.0, "battery.v_cutoff"),
    ("hybrid", "battery.v_cutoff", 0.0, "battery.v_cutoff"),
    ("hybrid", "battery.schedule", "asap", "battery.schedule"),
    ("hybrid", "battery.curve", 5, "battery.curve"),
    ("hybrid", "battery.curve", "no-such-trace.csv", "battery.curve"),
    ("hybrid", "battery.lifespan", [50.0], "battery.lifespan"),
    ("local", "coverage.c_star", 0.0, "coverage.c_star"),
    ("local", "domain.radius", 0.0, "domain.radius"),
    ("local", "domain.size", [4.0, -1.0, 4.0], "domain.size[1]"),
    ("local", "domain.kind", "sphere", "domain.kind"),
    ("local", "domain.path", "/no/such/mesh.stl", "domain.path"),
    ("local", "grid.spacing", [0.5, 0.5], "grid.spacing"),
    ("local", "grid.spacing", 0.0, "grid.spacing"),
    ("local", "grid.spacing", True, "grid.spacing"),
    ("local", "grid.spacing", 0.7, "grid.spacing"),  # > R/4
    ("local", "agents[0].body_radius", 0.0, "agents[0].body_radius"),
    ("local", "agents[0].yaw_rate_max", 0.0, "agents[0].yaw_rate_max"),
    ("local", "agents[2].k_u", -0.1, "agents[2].k_u"),
    ("local", "agents[0].position", [0.0, 0.0], "agents[0].position"),
    ("local", "agents[1].position", [0.0, 0.0, float("nan")], "agents[1].position[2]"),
    ("local", "agents[1].position", [0.0, 0.0, -1.0], "agents[1].position"),
    ("local", "agents[0].yaw_deg", float("inf"), "agents[0].yaw_deg"),
    ("local", "agents[0].tracker", 5, "agents[0].tracker"),
    ("local", "agents[0].controller", ["gradient"], "agents[0].controller"),
    ("local", "agents[1]", 5, "agents[1]"),
    ("local", "agents", [], "agents"),
    ("local", "defaults", 5, "defaults"),
    ("local", "defaults.speed", 1.0, "defaults.speed"),
    ("local", "controllers.local", "", "controllers.local"),
    ("local", "controllers.planner", "x", "controllers.planner"),
    ("local", "controllers.call_time_limit", 0.0, "controllers.call_time_limit"),
    ("local", "controllers.call_time_limit", -2.0, "controllers.call_time_limit"),
    ("local", "controllers.call_time_limit", 1e-300, "controllers.call_time_limit"),
    ("local", "controllers.call_time_limit", 1e6, "controllers.call_time_limit"),
    ("local", "controllers.call_time_limit", float("nan"), "controllers.call_time_limit"),
    ("local", "controllers.call_time_limit", float("inf"), "controllers.call_time_limit"),
    ("local", "controllers.call_time_limit", "2", "controllers.call_time_limit"),
    ("local", "controllers.call_time_limit", True, "controllers.call_time_limit"),
]


def _bad_id(case):
    protocol, key, value, _ = case
    return f"{key}={value!r}"[:60]


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[_bad_id(c) for c in BAD_INPUTS])
def test_bad_scenario_values_raise_scenario_error_naming_the_field(case, tmp_path):
    protocol, key, value, field = case
    d = base(protocol)
    if key == "domain.path":
        d["domain"] = {"kind": "mesh", "path": value}
    elif key == "domain.size":
        d["domain"] = {"kind": "cuboid", "size": value}
    else:
        _set(d, key, value)
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(d, source="bad.toml", base_dir=str(tmp_path))
    msg = str(err.value)
    assert msg.startswith("bad.toml: ") and field in msg, msg


CORRUPT_TOML = {
    "unterminated-string": 'name = "x\n',
    "duplicate-key": "seed = 1\nseed = 2\n",
    "bad-table-header": "[domain\nkind = 'cuboid'\n",
    "bare-words": "this is not toml\n",
    "truncated-array": "[grid]\nspacing = [0.5, 0.5\n",
}


@pytest.mark.parametrize("kind", list(CORRUPT_TOML))
def test_corrupt_toml_is_refused_naming_the_file(tmp_path, kind):
    p = tmp_path / "corrupt.toml"
    p.write_text(CORRUPT_TOML[kind])
    with pytest.raises(ScenarioError, match="is not valid TOML") as err:
        load_scenario(p)
    assert str(p) in str(err.value)


def test_a_binary_scenario_file_is_refused_naming_the_file(tmp_path):
    p = tmp_path / "binary.toml"
    p.write_bytes(b"\xff\xfe\x00\x81 not text")
    with pytest.raises(ScenarioError) as err:
        load_scenario(p)
    assert str(p) in str(err.value)


def test_a_mesh_that_is_not_a_closed_volume_is_refused(tmp_path):
    (tmp_path / "open.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "garbage.stl").write_text("solid nothing\nthis is not an stl\n")
    for name in ("open.obj", "garbage.stl"):
        d = base("local", domain={"kind": "mesh", "path": name})
        with pytest.raises(ScenarioError, match="domain.path"):
            scenario_from_dict(d, source="bad.toml", base_dir=str(tmp_path))


def test_unknown_plugin_settings_for_a_used_plugin_are_refused(arch):
    with pytest.raises(ScenarioError, match=r"settings\.mpc.*horizn"):  # at load now, before any Simulation
        scenario("hybrid", controllers={"tracker": "mpc"}, settings={"mpc": {"horizn": 5}})


@pytest.mark.parametrize("key", ["local", "tracker"])
def test_a_non_string_controller_name_is_refused_at_load(key):
    with pytest.raises(ScenarioError, match=f"controllers.{key}"):
        scenario("hybrid", controllers={key: 5})


def test_an_empty_battery_pack_is_refused_at_load(arch):
    with pytest.raises(ScenarioError, match="battery.lifespans"):
        sc = scenario("hybrid", battery={"t_star": 60.0, "lifespans": []})
        open_sim(sc, arch=arch)


def test_settings_for_an_uninstalled_controller_are_refused(arch):
    with pytest.raises(ScenarioError, match="settings.mcp"):
        sc = scenario("hybrid", controllers={"tracker": "mpc"}, settings={"mcp": {"horizon": 5}})
        open_sim(sc, arch=arch)


def test_bad_input_count():
    """Keeps the number of bad inputs tried visible (reported in the closing note)."""
    assert len(BAD_INPUTS) >= 70 and len(CORRUPT_TOML) == 5 and len(BAD_TRACES) == 9


def test_run_calls_the_progress_callback_between_steps(arch):
    """A progress callback is called during ``run`` (progress_every = 0: after every step) and once at the end."""
    calls = []
    sim = open_sim(scenario("local", time={"dt": 0.1, "t_final": 0.5, "log_every": 0.1}), arch=arch)
    sim.run(0.5, progress=lambda s: calls.append(s.time), progress_every=0.0)
    assert len(calls) == sim.steps + 1 and calls[-1] == pytest.approx(0.5)
