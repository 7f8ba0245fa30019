"""Fuzzing the CLI in-process: mutated scenario files and checkpoints give exit 0 or 2 with a message, never a traceback.

Scenario mutations (a value replaced by one of another type or range, a key deleted or added, bytes
garbled) go through ``taichi-cov plan`` (loading and every validation) and, when the mutated
scenario is valid and keeps the base's coverage-field layout (so no new Taichi field is built:
Taichi 1.7 allows only a few dozen per process), through a short ``taichi-cov run`` as well.
Checkpoint mutations (bit flips, truncation, inserted or overwritten bytes) go through
``taichi-cov resume``. The default suite runs a bounded sample; ``-m slow`` runs more than 1000
cases of each and prints the counts.

Issue 24 adds two: ``[settings.*]`` tables (plug-in settings, the MPC's CasADi ``solver_options`` drawn
from the allow-list, the refused keys and the command payload) through ``plan``, and checkpoints
crafted with the project's own encoder (a leaf of the decoded state replaced: non-finite, negative,
of another type or shape, an allow-listed object smuggling the payload; the file's hashes are then
valid) through ``resume``. Neither may run the payload's command (its marker file never appears);
``plan`` gives 0 or 2, a crafted ``resume`` 0, 1 (a plug-in failed on the crafted state, partial
results) or 2, always with a one-line message and never a traceback.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import shutil
import tempfile
import tomllib
from collections import Counter
from pathlib import Path

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taichi_cov.cli import CHECKPOINT, main

LOCAL = {
    "name": "fuzz-local", "protocol": "local", "seed": 1,
    "domain": {"kind": "hemisphere", "radius": 4.0},
    "grid": {"spacing": 0.5},
    "time": {"dt": 0.1, "t_final": 2.0, "log_every": 0.5, "snapshot_every": 1.0},
    "coverage": {"c_star": 3.0},
    "controllers": {"local": "gradient"},
    "defaults": {"sensing_range": 2.0, "body_radius": 0.3, "mu": 20.0, "u_max": 1.0},
    "agents": [{"position": [1.0, 0.0, 1.0], "yaw_deg": 10.0}, {"position": [-1.0, 0.0, 1.0]}],
}
HYBRID = {
    "name": "fuzz-hybrid", "protocol": "hybrid", "seed": 3,
    "domain": {"kind": "hemisphere", "radius": 6.0},
    "grid": {"spacing": 0.5},
    "time": {"dt": 0.2, "t_final": 20.0},
    "coverage": {"c_star": 3.0},
    "battery": {"t_star": 60.0, "lifespans": [55.0, 60.0]},
    "automaton": {"eps1": 50.0, "eps2": 0.5, "kappa": 1.5, "scan_yaw_rate": 1.0},
    "settings": {"mpc": {"horizon": 5}},
    "defaults": {"sensing_range": 2.5, "body_radius": 0.3, "mu": 20.0, "u_max": 1.0},
    "agents": [{}, {}, {"lifespans": [50.0]}],
}
BASES = {"local": LOCAL, "hybrid": HYBRID}
COUNTS: Counter = Counter()

values = st.one_of(
    st.integers(min_value=-10 ** 6, max_value=10 ** 6), st.integers(), st.booleans(),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1.0, 5e-324]),
    st.text(max_size=12), st.sampled_from(["", "hybrid", "mesh", "cuboid", "f64", "lipo", "mpc", "../x", "\x00"]),
    st.lists(st.floats(allow_nan=False, min_value=-10, max_value=10), max_size=5),
    st.lists(st.integers(-3, 3), max_size=4), st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


def _paths(d, prefix=()):
    """Every (path) to a value in the nested scenario dict (list items included)."""
    out = []
    items = d.items() if isinstance(d, dict) else enumerate(d)
    for k, v in items:
        out.append(prefix + (k,))
        if isinstance(v, (dict, list)):
            out += _paths(v, prefix + (k,))
    return out


def _parent(d, path):
    for k in path[:-1]:
        d = d[k]
    return d


@st.composite
def scenario_texts(draw) -> tuple[str, bytes]:
    base_name = draw(st.sampled_from(sorted(BASES)))
    data = tomllib.loads(tomli_w.dumps(BASES[base_name]))  # a deep copy
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["perturb", "perturb", "set", "set", "delete", "add"]))
        paths = _paths(data)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = _parent(data, path)
        old = parent[path[-1]]
        if kind == "perturb" and isinstance(old, (int, float)) and not isinstance(old, bool):
            factor = draw(st.sampled_from([0.0, 0.5, 0.9, 1.1, 2.0, 10.0, -1.0, 1e-9, 1e9]))
            parent[path[-1]] = type(old)(old * factor) if math.isfinite(old * factor) else old
        elif kind in ("set", "perturb"):
            parent[path[-1]] = draw(values)
        elif kind == "delete":
            if isinstance(parent, dict):
                del parent[path[-1]]
            elif parent:
                parent.pop(path[-1])
        else:
            target = parent if isinstance(parent, dict) else data
            target[draw(st.text(min_size=1, max_size=8))] = draw(values)
    try:
        text = tomli_w.dumps(data).encode("utf-8")
    except (TypeError, ValueError):
        text = tomli_w.dumps(BASES[base_name]).encode()
    if draw(st.integers(0, 4)) == 0:  # byte garbage
        b = bytearray(text)
        for _ in range(draw(st.integers(1, 4))):
            pos = draw(st.integers(0, len(b)))
            op = draw(st.sampled_from(["insert", "overwrite", "delete"]))
            junk = draw(st.binary(min_size=1, max_size=4))
            if op == "insert":
                b[pos:pos] = junk
            elif op == "overwrite":
                b[pos:pos + len(junk)] = junk
            else:
                del b[pos:pos + len(junk)]
        text = bytes(b)
    return base_name, text


def _call(argv) -> tuple[int, str]:
    """``main(argv)`` in-process; exit code (SystemExit included) and stderr. Any other exception escapes."""
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 2
    return code, err.getvalue()


def _check(code: int, err: str, what: str) -> None:
    COUNTS[f"{what}: exit {code}" if code in (0, 2) else f"{what}: other"] += 1
    assert code in (0, 2), (code, err)
    assert "Traceback" not in err, err
    if code == 2:
        assert "error:" in err and len(err.strip()) > 10, err


def _layout(path: Path):
    """What decides the coverage field's layout (a new layout would build a new Taichi field)."""
    from taichi_cov.scenario import load_scenario

    sc = load_scenario(path)
    return (sc.domain, sc.spacing, sc.c_star, sc.n_agents, max(a.sensing_range for a in sc.agents), sc.dtype,
            sc.c1_units, sc.protocol)


@pytest.fixture(scope="module")
def work():
    root = Path(tempfile.mkdtemp(prefix="taichi-cov-fuzz-"))
    layouts = {}
    for name, data in BASES.items():
        p = root / f"{name}.toml"
        p.write_text(tomli_w.dumps(data))
        layouts[_layout(p)] = name
    yield root, layouts
    shutil.rmtree(root, ignore_errors=True)


def fuzz_scenario(work, case) -> None:
    root, layouts = work
    base_name, text = case
    d = Path(tempfile.mkdtemp(dir=root))
    try:
        p = d / "scenario.toml"
        p.write_bytes(text)
        code, err = _call(["plan", str(p), "--t-final", "30"])
        _check(code, err, "scenario plan")
        if code != 0:
            return
        try:
            same_layout = _layout(p) in layouts
        except Exception:  # noqa: BLE001 - plan accepted it, so loading cannot fail here
            pytest.fail(f"plan accepted a scenario that does not load: {text!r}")
        if not same_layout:
            COUNTS["scenario run: skipped (new field layout)"] += 1
            return
        from taichi_cov.scenario import load_scenario

        dt = load_scenario(p).dt
        code, err = _call(["run", str(p), "--out", str(d / "out"), "--no-progress", "--no-plots",
                           "--t-final", repr(3 * dt), "--checkpoint-every", repr(dt)])
        _check(code, err, "scenario run")
    finally:
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def finished(work):
    """A finished local run with its checkpoint: the checkpoint fuzz's base."""
    root, _ = work
    out = root / "done"
    code, err = _call(["run", str(root / "local.toml"), "--out", str(out), "--no-progress", "--no-plots",
                       "--checkpoint-every", "1"])
    assert code == 0, err
    return out


@st.composite
def checkpoint_damage(draw, size: int) -> list[tuple]:
    ops = []
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["flip", "flip", "truncate", "insert", "overwrite"]))
        pos = draw(st.integers(0, size - 1))
        ops.append((op, pos, draw(st.integers(0, 7)), draw(st.binary(min_size=1, max_size=8))))
    return ops


def _damage(data: bytes, ops) -> bytes:
    b = bytearray(data)
    for op, pos, bit, junk in ops:
        pos = min(pos, max(len(b) - 1, 0))
        if op == "flip" and b:
            b[pos] ^= 1 << bit
        elif op == "truncate":
            del b[pos:]
        elif op == "insert":
            b[pos:pos] = junk
        else:
            b[pos:pos + len(junk)] = junk
    return bytes(b)


def fuzz_checkpoint(work, finished, ops) -> None:
    root, _ = work
    d = Path(tempfile.mkdtemp(dir=root))
    try:
        run = d / "run"
        shutil.copytree(finished, run)
        ck = run / CHECKPOINT
        good = ck.read_bytes()
        bad = _damage(good, ops)
        ck.write_bytes(bad)
        code, err = _call(["resume", str(run), "--no-progress", "--no-plots"])
        _check(code, err, "checkpoint resume")
        if bad != good:
            assert code == 2 and str(ck) in err, err  # every change is detected
    finally:
        shutil.rmtree(d, ignore_errors=True)


_FAST = settings(max_examples=150, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                        HealthCheck.data_too_large])
#: cases per slow fuzz test (at least 1000; more with TAICHI_COV_FUZZ_EXAMPLES=N)
SLOW_EXAMPLES = max(1100, int(os.environ.get("TAICHI_COV_FUZZ_EXAMPLES", "1100")))
_SLOW = settings(max_examples=SLOW_EXAMPLES, deadline=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                        HealthCheck.data_too_large])


@_FAST
@given(case=scenario_texts())
def test_mutated_scenarios_exit_0_or_2_with_a_message(work, case):
    fuzz_scenario(work, case)


@settings(_FAST, max_examples=40)
@given(data=st.data())
def test_damaged_checkpoints_are_refused_with_a_message(work, finished, data):
    fuzz_checkpoint(work, finished, data.draw(checkpoint_damage((finished / CHECKPOINT).stat().st_size)))


@pytest.mark.slow
@_SLOW
@given(case=scenario_texts())
def test_many_mutated_scenarios_exit_0_or_2_with_a_message(work, case):
    fuzz_scenario(work, case)


@pytest.mark.slow
@_SLOW
@given(data=st.data())
def test_many_damaged_checkpoints_are_refused_with_a_message(work, finished, data):
    fuzz_checkpoint(work, finished, data.draw(checkpoint_damage((finished / CHECKPOINT).stat().st_size)))


def teardown_module(module) -> None:
    if COUNTS:
        print("\nfuzz outcomes: " + ", ".join(f"{k} = {v}" for k, v in sorted(COUNTS.items())))


# ----------------------------------------------------------------------------- issue 24: settings and crafted checkpoints

def _settings_keys() -> list[str]:
    from controllers.solver_options import ALLOWED, REFUSED

    keys = set(REFUSED)
    for table in ALLOWED.values():
        for k, v in table.items():
            keys.add(k)
            if isinstance(v, dict):
                keys.update(v)
    return sorted(keys) + ["expand", "x", "max_iter"]


def _payload(root: Path) -> dict:
    return {"jit": True, "compiler": "shell", "jit_options": {"compiler": f"touch {root / 'payload-ran'};"}}


@st.composite
def settings_tables(draw, root: Path) -> dict:
    """A ``[settings]`` table: random plug-in settings, for the MPC random CasADi options (payload included)."""
    keys = _settings_keys()
    out = {}
    for name in draw(st.lists(st.sampled_from(["mpc", "lyapunov_barrier", "paper", "gradient"]), min_size=1,
                              max_size=2, unique=True)):
        table = {}
        if name == "mpc":
            table["solver"] = draw(st.sampled_from(["osqp", "ipopt", "osqp", "qpoases", 3]))
            opts: dict = {}
            for _ in range(draw(st.integers(0, 4))):
                key = draw(st.sampled_from(keys))
                where = opts if draw(st.booleans()) else opts.setdefault(draw(st.sampled_from(["osqp", "ipopt"])), {})
                if not isinstance(where, dict):
                    continue
                where[key] = draw(st.one_of(values, st.sampled_from(["yes", "no", "mumps", "ma27", "/tmp/x"])))
            if draw(st.integers(0, 2)) == 0:
                part = dict(list(_payload(root).items())[:draw(st.integers(1, 3))])
                if draw(st.booleans()):
                    opts.update(part)
                else:
                    opts.setdefault("ipopt" if table["solver"] == "ipopt" else "osqp", {})
                    if isinstance(opts[list(opts)[-1]], dict):
                        opts[list(opts)[-1]].update(part)
            table["solver_options"] = opts
            if draw(st.booleans()):
                table["horizon"] = draw(st.sampled_from([1, 3, 0, -1, 2.5, "5"]))
        for _ in range(draw(st.integers(0, 2))):
            table[draw(st.sampled_from(["gain", "k", "horizon", "margin", "x"]))] = draw(values)
        out[name] = table
    return out


def fuzz_settings(work, base_name: str, table: dict) -> None:
    root, _ = work
    d = Path(tempfile.mkdtemp(dir=root))
    try:
        data = tomllib.loads(tomli_w.dumps(BASES[base_name]))
        data["settings"] = table
        p = d / "scenario.toml"
        try:
            p.write_text(tomli_w.dumps(data))
        except (TypeError, ValueError):
            return
        code, err = _call(["plan", str(p), "--t-final", "30"])
        _check(code, err, "settings plan")
        if code == 2:
            assert len(err.strip().splitlines()) == 1, err
        assert not (root / "payload-ran").exists(), table
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _leaves(tree, prefix=()):
    out = [prefix] if prefix else []
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += _leaves(v, prefix + (k,))
    elif isinstance(tree, (list, tuple)):
        for k, v in enumerate(tree):
            out += _leaves(v, prefix + (k,))
    return out


def _replaced(tree, path, value):
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(tree, dict):
        return {**tree, head: _replaced(tree[head], rest, value)}
    items = list(tree)
    items[head] = _replaced(items[head], rest, value)
    return type(tree)(items) if isinstance(tree, tuple) else items


def _smuggled(root: Path):
    import dataclasses

    from controllers.mpc import MPCSettings, _freeze

    evil = object.__new__(MPCSettings)
    for f in dataclasses.fields(MPCSettings):
        object.__setattr__(evil, f.name, getattr(MPCSettings(), f.name))
    object.__setattr__(evil, "solver_options", _freeze(_payload(root)))
    return evil


@st.composite
def crafted_leaves(draw, root: Path):
    import numpy as np

    return draw(st.one_of(
        values,
        st.sampled_from([math.inf, -math.inf, math.nan, -1.0, -1e300, 1e300, 0, None, "", "x", True]),
        st.sampled_from([np.array([math.inf]), np.full((2, 2), math.nan), -np.ones(3), np.zeros((0,)),
                         np.zeros((3, 3, 3), dtype=np.float32), np.array([1, 2], dtype=np.uint8), np.array(True),
                         np.float64(math.inf), np.int64(-5)]),
        st.just(_smuggled(root)),
        st.lists(st.floats(allow_nan=True), max_size=3),
        st.dictionaries(st.sampled_from(["a", "q", "now", "settings"]), st.floats(), max_size=2),
    ))


def fuzz_crafted_checkpoint(work, finished, choose) -> None:
    from taichi_cov.files.checkpoint import encode_checkpoint, read_checkpoint, scenario_digest
    from taichi_cov.scenario import load_scenario

    root, _ = work
    d = Path(tempfile.mkdtemp(dir=root))
    try:
        run = d / "run"
        shutil.copytree(finished, run)
        digest = scenario_digest(load_scenario(run / "scenario.toml"))
        state = read_checkpoint(run / CHECKPOINT, digest)
        for _ in range(choose(st.integers(1, 2))):
            path = choose(st.sampled_from(_leaves(state)))
            state = _replaced(state, path, choose(crafted_leaves(root)))
        try:
            data = encode_checkpoint(state, digest)
        except Exception:  # noqa: BLE001 - a value the encoder itself refuses: nothing to craft
            COUNTS["crafted checkpoint: not encodable"] += 1
            return
        (run / CHECKPOINT).write_bytes(data)
        code, err = _call(["resume", str(run), "--no-progress", "--no-plots"])
        COUNTS[f"crafted checkpoint resume: exit {code}"] += 1
        assert code in (0, 1, 2), (code, err)
        assert "Traceback" not in err, err
        if code:
            assert "error:" in err, err
        assert not (root / "payload-ran").exists()
    finally:
        shutil.rmtree(d, ignore_errors=True)


@settings(_FAST, max_examples=60)
@given(data=st.data())
def test_mutated_settings_tables_exit_0_or_2_and_never_run_a_command(work, data):
    fuzz_settings(work, data.draw(st.sampled_from(sorted(BASES))), data.draw(settings_tables(work[0])))


@settings(_FAST, max_examples=40)
@given(data=st.data())
def test_checkpoints_crafted_with_our_encoder_are_refused_or_run_never_running_a_command(work, finished, data):
    fuzz_crafted_checkpoint(work, finished, data.draw)


@pytest.mark.slow
@_SLOW
@given(data=st.data())
def test_many_mutated_settings_tables_never_run_a_command(work, data):
    fuzz_settings(work, data.draw(st.sampled_from(sorted(BASES))), data.draw(settings_tables(work[0])))


@pytest.mark.slow
@_SLOW
@given(data=st.data())
def test_many_crafted_checkpoints_never_run_a_command(work, finished, data):
    fuzz_crafted_checkpoint(work, finished, data.draw)
