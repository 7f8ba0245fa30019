"""Issue 33, item 1: the checkpoint holds the state; what only grows is in its append-only log (deviation 100).

A run killed with SIGKILL at a chosen moment (``TAICHI_COV_KILL_AT``) — after a log chunk is appended and before
its checkpoint, while a checkpoint's temp file is written and not yet renamed, right after a checkpoint, while the
results files are written — resumes to bitwise the uninterrupted run (summary minus wall times, timeseries.csv,
coverage.npz, slices.npz). A log cut short, altered or missing is refused on resume with one line naming it.
The checkpoint's size does not grow with the run's length.
"""
from __future__ import annotations

import random
import subprocess

import numpy as np
import pytest

from hostile import cli
from small_scenarios import disturbances_toml, small_toml
from test_every_controller_resumes import _call, _run, assert_same_run

DISTURBED = disturbances_toml(dropout_rate=0.2, loss_rate=0.02, kinds=("dropout", "loss"))
#: the kill points and the n-th time each is reached, drawn once with a fixed seed (a random moment of each kind)
_R = random.Random(33)
KILLS = [f"log-appended#{_R.randint(2, 5)}", f"before-rename:checkpoint.npz#{_R.randint(2, 5)}",
         f"renamed:checkpoint.npz#{_R.randint(2, 5)}", "before-rename:timeseries.csv", "renamed:coverage.npz",
         "before-rename:summary.json"]


@pytest.fixture(scope="module")
def scenario_and_ref(tmp_path_factory):
    d = tmp_path_factory.mktemp("ck-log")
    sc = d / "s.toml"
    sc.write_text(small_toml("ck-log", "hybrid", time={"dt": 0.2, "t_final": 12.0, "snapshot_every": 3.0},
                             extra=DISTURBED))
    _run("run", str(sc), "--out", str(d / "ref"))
    return sc, d / "ref"


@pytest.mark.parametrize("point", [k if k in (KILLS[0], KILLS[1], KILLS[3]) else pytest.param(k, marks=pytest.mark.slow)
                                   for k in KILLS])  # one of each kind unmarked (about 10 s each)
def test_a_run_killed_at_any_moment_resumes_to_the_uninterrupted_run_bitwise(scenario_and_ref, tmp_path, point,
                                                                           monkeypatch):
    import os

    sc, ref = scenario_and_ref
    out = tmp_path / "killed"
    env = dict(os.environ, TAICHI_COV_KILL_AT=point)
    proc = subprocess.run(cli("run", str(sc), "--out", str(out), "--no-progress", "--no-plots",
                              "--checkpoint-every", "2"), env=env, capture_output=True, timeout=300)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]  # killed where asked
    assert not (out / "summary.json").exists()
    if point.startswith("log-appended"):
        assert (out / "checkpoint.log").stat().st_size > 0
    _run("resume", str(out), "--checkpoint-every", "2")
    assert_same_run(ref, out)
    with np.load(ref / "slices.npz") as a, np.load(out / "slices.npz") as b:
        assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)


@pytest.fixture(scope="module")
def pristine(scenario_and_ref, tmp_path_factory):
    sc, _ = scenario_and_ref
    out = tmp_path_factory.mktemp("pristine") / "out"
    _run("run", str(sc), "--out", str(out), "--t-final", "6", "--checkpoint-every", "2")
    return out


@pytest.fixture
def checkpointed(pristine, tmp_path):
    """A copy of a run's folder checkpointed at t = 6 s (its log: three chunks and the initial sample's)."""
    import shutil

    return shutil.copytree(pristine, tmp_path / "out")


def _craft_log(out, change) -> None:
    """Rewrite ``out``'s log with ``change(lists)`` applied and its checkpoint with the new mark, as an attacker
    with the project's encoder would (every hash then matches)."""
    from taichi_cov.files.checkpoint import encode_checkpoint, read_checkpoint, scenario_digest
    from taichi_cov.files.run_logs import RunLog, read_log
    from taichi_cov.scenario import load_scenario

    digest = scenario_digest(load_scenario(out / "scenario.toml"))
    ck = out / "checkpoint.npz"
    st = read_checkpoint(ck, digest)
    lists, _ = read_log(ck, st["log"], digest)
    change(lists)
    (out / "checkpoint.log").unlink()
    st["log"] = RunLog(out / "checkpoint.log", digest).append(lists, {k: len(v) for k, v in lists.items()})
    st["grown"] = {**st["grown"], **{k: len(v) for k, v in lists.items()}}
    ck.write_bytes(encode_checkpoint(st, digest))


def test_resume_refuses_a_crafted_log_record_naming_the_log_and_the_record(checkpointed):
    _craft_log(checkpointed, lambda lists: lists["series.E"].__setitem__(1, float("nan")))
    line = _resume_fails(checkpointed)
    assert f"{checkpointed / 'checkpoint.log'}: refused: log['series.E'][1] holds nan: must be finite, >= 0" in line


def test_resume_refuses_a_log_list_without_a_rule(checkpointed):
    _craft_log(checkpointed, lambda lists: lists.__setitem__("surprise", [1.0]))
    line = _resume_fails(checkpointed)
    assert "refused: state['grown']['surprise'] is not a growing list of the state (no rule for it)" in line


def test_resume_of_a_recrafted_but_unchanged_log_is_accepted(checkpointed):
    _craft_log(checkpointed, lambda lists: None)
    code, err = _call(["resume", str(checkpointed), "--t-final", "6.4", "--no-progress", "--no-plots"])
    assert code == 0, err


def _resume_fails(out) -> str:
    code, err = _call(["resume", str(out), "--t-final", "8", "--no-progress", "--no-plots"])
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def _flip_a_middle_bit(path) -> int:
    """Alter one bit in the middle of the file ``path`` (what a damaged disk or a hand edit leaves); its size."""
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 1
    path.write_bytes(bytes(data))
    return len(data)


def test_resume_refuses_a_log_cut_short_of_its_checkpoint(checkpointed):
    log = checkpointed / "checkpoint.log"
    log.write_bytes(log.read_bytes()[:-10])
    assert f"{log}: truncated: " in _resume_fails(checkpointed)


def test_resume_refuses_an_altered_log(checkpointed):
    log = checkpointed / "checkpoint.log"
    size = _flip_a_middle_bit(log)
    assert f"{log}: its first {size} bytes do not hash to the SHA-256" in _resume_fails(checkpointed)


def test_resume_refuses_a_missing_log(checkpointed):
    (checkpointed / "checkpoint.log").unlink()
    assert f"{checkpointed / 'checkpoint.log'}: missing" in _resume_fails(checkpointed)


def test_resume_cuts_the_log_back_to_its_checkpoint(checkpointed):
    log = checkpointed / "checkpoint.log"
    size = log.stat().st_size
    with open(log, "ab") as fh:  # what a process killed after an append, before its checkpoint, leaves
        fh.write(b"\0" * 100)
    from taichi_cov.scenario import load_scenario
    from taichi_cov.step.simulation import Simulation

    with Simulation(load_scenario(checkpointed / "scenario.toml")) as sim:
        sim.restore(checkpointed / "checkpoint.npz")
        assert log.stat().st_size == size and sim.time == pytest.approx(6.0)


def test_the_checkpoint_does_not_grow_with_the_run(scenario_and_ref, tmp_path):
    from taichi_cov.files.checkpoint import read_checkpoint
    from taichi_cov.scenario import load_scenario
    from taichi_cov.step.simulation import Simulation

    sc = load_scenario(scenario_and_ref[0])
    sizes, logs = [], []
    with Simulation(sc) as sim:
        for _ in range(3):
            sim.run(sim.time + 4.0)
            ck = sim.checkpoint(tmp_path / "ck.npz")
            sizes.append(ck.stat().st_size)
            logs.append((tmp_path / "ck.log").stat().st_size)
            st = read_checkpoint(ck, sim.scenario_digest)
            assert "series" not in st and "snapshots" not in st and st["grown"]["series.t"] == len(sim.series.t)
    assert logs[0] < logs[1] < logs[2]  # the records grow in the log...
    assert max(sizes) - min(sizes) < 0.05 * min(sizes)  # ...not in the checkpoint


def test_resume_refuses_a_checkpoint_of_the_previous_format_with_the_series_inside(checkpointed):
    from taichi_cov.files.checkpoint import encode_checkpoint, read_checkpoint, scenario_digest
    from taichi_cov.scenario import load_scenario

    digest = scenario_digest(load_scenario(checkpointed / "scenario.toml"))
    ck = checkpointed / "checkpoint.npz"
    st = read_checkpoint(ck, digest)
    for key in ("grown", "log", "open_deployments"):
        st.pop(key)
    st["series"] = []  # as taichi-cov wrote it before deviation 100
    ck.write_bytes(encode_checkpoint(st, digest))
    line = _resume_fails(checkpointed)
    assert f"{ck}: a checkpoint of the previous format (the time series and events inside it" in line


# ----------------------------------------------------------------------------- a big field's chain (deviation 117)
#: the chain on the small scenario: every field is "big" (TAICHI_COV_DELTA_FROM=0), a full file after two deltas
CHAIN_ENV = {"TAICHI_COV_DELTA_FROM": "0", "TAICHI_COV_FULL_EVERY": "2"}
#: kill points in the chain's writes: halfway through a delta, right after one, before and after the old chain's
#: files are deleted (the full file after two deltas: checkpoint 4, at t = 8 s)
CHAIN_KILLS = ["field-half:checkpoint.field-2.npz", "field-written:checkpoint.field-1.npz", "field-before-prune",
               "field-pruned"]


def _chain_kinds(out) -> list[str]:
    from taichi_cov.files.checkpoint import read_checkpoint

    st = read_checkpoint(out / "checkpoint.npz", None)
    return [read_checkpoint(out / name, None)["kind"] for name, _ in st["field"]["chain"]]


@pytest.mark.parametrize("point", [k if k in (CHAIN_KILLS[0], CHAIN_KILLS[2])
                                   else pytest.param(k, marks=pytest.mark.slow) for k in CHAIN_KILLS])
def test_a_run_killed_in_its_field_chain_writes_resumes_to_the_uninterrupted_run_bitwise(scenario_and_ref, tmp_path,
                                                                                        point, monkeypatch):
    import os

    sc, ref = scenario_and_ref
    out = tmp_path / "killed"
    env = dict(os.environ, TAICHI_COV_KILL_AT=point, **CHAIN_ENV)
    proc = subprocess.run(cli("run", str(sc), "--out", str(out), "--no-progress", "--no-plots",
                              "--checkpoint-every", "2"), env=env, capture_output=True, timeout=300)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]  # killed where asked
    assert not (out / "summary.json").exists()
    for k, v in CHAIN_ENV.items():
        monkeypatch.setenv(k, v)
    _run("resume", str(out), "--checkpoint-every", "2")
    assert_same_run(ref, out)


@pytest.fixture(scope="module")
def chained(scenario_and_ref, tmp_path_factory):
    """A run's folder checkpointed every 2 s to t = 6 s with its field as a chain (a full file and two deltas)."""
    import os

    sc, _ = scenario_and_ref
    out = tmp_path_factory.mktemp("chained") / "out"
    env = dict(os.environ, **CHAIN_ENV)
    proc = subprocess.run(cli("run", str(sc), "--out", str(out), "--no-progress", "--no-plots", "--t-final", "6",
                              "--checkpoint-every", "2"), env=env, capture_output=True, timeout=300)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    return out


@pytest.fixture
def chain_copy(chained, tmp_path):
    import shutil

    return shutil.copytree(chained, tmp_path / "out")


def test_resume_from_a_chain_of_deltas_is_the_uninterrupted_run_bitwise(scenario_and_ref, chain_copy, monkeypatch):
    assert _chain_kinds(chain_copy) == ["full", "delta", "delta"]
    for k, v in CHAIN_ENV.items():
        monkeypatch.setenv(k, v)
    _run("resume", str(chain_copy), "--checkpoint-every", "2", "--t-final", "12")
    assert_same_run(scenario_and_ref[1], chain_copy)
    names = sorted(p.name for p in chain_copy.glob("checkpoint.field-*.npz"))
    # the full file after two deltas, then two more: the old chain is deleted
    assert names == ["checkpoint.field-3.npz", "checkpoint.field-4.npz", "checkpoint.field-5.npz"]


def test_a_delta_holds_only_the_blocks_whose_words_changed(scenario_and_ref, tmp_path):
    from taichi_cov.files.checkpoint import read_checkpoint
    from taichi_cov.files.field_chain import FieldChain, block_offsets
    from taichi_cov.scenario import load_scenario
    from taichi_cov.step.simulation import Simulation

    with Simulation(load_scenario(scenario_and_ref[0])) as sim:
        cells = sim.field.layout.cells
        chain = FieldChain(tmp_path / "ck.npz", sim.scenario_digest, block_offsets(cells), delta_from=0)
        before = sim.field.raw_state()
        chain.write(before)
        chain.commit()
        chain.write(sim.field.raw_state())  # nothing changed: an empty delta
        chain.commit()
        sim.run(1.0)
        after = sim.field.raw_state()
        rec = chain.write(after)
    empty = read_checkpoint(tmp_path / rec["chain"][1][0], None)
    assert empty["kind"] == "delta" and empty["blocks"].size == 0 and empty["q"].size == 0
    q0, q1 = (np.zeros(cells.shape, np.float32) for _ in range(2))
    q0[cells], q1[cells] = before["q"], after["q"]
    want = np.flatnonzero(np.any(q0.view(np.uint32) != q1.view(np.uint32), axis=1))
    delta = read_checkpoint(tmp_path / rec["chain"][2][0], None)
    assert 0 < len(want) < len(cells) // 2 and np.array_equal(delta["blocks"], want)
    assert np.array_equal(delta["q"].view(np.uint32), q1[want][cells[want]].view(np.uint32))


def test_resume_refuses_an_altered_field_base_naming_it(chain_copy):
    base = chain_copy / "checkpoint.field-0.npz"
    _flip_a_middle_bit(base)
    assert f"{base}: damaged checkpoint: the SHA-256 over its bytes does not match" in _resume_fails(chain_copy)


def test_resume_refuses_a_replaced_field_file_naming_it(chain_copy):
    delta = chain_copy / "checkpoint.field-1.npz"
    delta.write_bytes((chain_copy / "checkpoint.field-2.npz").read_bytes())  # a sound file, not the one named
    assert f"{delta}: its SHA-256 is not the one its checkpoint {chain_copy / 'checkpoint.npz'} records" \
        in _resume_fails(chain_copy)


def test_resume_refuses_a_missing_field_base_naming_it(chain_copy):
    (chain_copy / "checkpoint.field-0.npz").unlink()
    line = _resume_fails(chain_copy)
    assert f"{chain_copy / 'checkpoint.field-0.npz'}: missing: the checkpoint {chain_copy / 'checkpoint.npz'} needs it" \
        in line


def test_resume_refuses_a_delta_naming_another_base(chain_copy):
    from taichi_cov.files.checkpoint import encode_checkpoint, read_checkpoint, scenario_digest
    from taichi_cov.scenario import load_scenario

    digest = scenario_digest(load_scenario(chain_copy / "scenario.toml"))
    ck = chain_copy / "checkpoint.npz"
    st = read_checkpoint(ck, digest)
    delta = chain_copy / "checkpoint.field-2.npz"
    body = read_checkpoint(delta, digest)
    body["base"] = "checkpoint.field-0.npz"  # skips the delta before it
    data = encode_checkpoint(body, digest)
    delta.write_bytes(data)
    st["field"]["chain"][2][1] = data[-64:].decode()
    ck.write_bytes(encode_checkpoint(st, digest))
    assert f"{delta}: refused: a delta must name its base checkpoint.field-1.npz" in _resume_fails(chain_copy)


def test_a_decaying_field_resumes_from_its_chain_bitwise(tmp_path, monkeypatch):
    """With decay a delta carries the changed blocks' update times too; a chain restored in a fresh simulation
    goes on to the uninterrupted run's state, field words and update times bitwise."""
    import dataclasses

    from small_scenarios import small_hybrid
    from taichi_cov.step.simulation import Simulation

    for k, v in CHAIN_ENV.items():
        monkeypatch.setenv(k, v)
    sc = small_hybrid()
    sc = dataclasses.replace(sc, decay_rate=0.01, accumulation="continuous", protocol="local", agents=sc.agents[:2])
    ck = tmp_path / "checkpoint.npz"
    with Simulation(sc) as sim:
        for _ in range(3):
            sim.run(sim.time + 1.0)
            sim.checkpoint(ck)
        kinds = _chain_kinds(tmp_path)
        sim.run(sim.time + 2.0)
        want = sim.state_dict()
    with Simulation(sc) as again:
        again.restore(ck)
        again.run(again.time + 2.0)
        got = again.state_dict()
    assert kinds == ["full", "delta", "delta"]
    for key in ("q", "updated"):
        assert want["field"][key].tobytes() == got["field"][key].tobytes(), key
    assert (want["time"], want["E"], want["covered"]) == (got["time"], got["E"], got["covered"])
