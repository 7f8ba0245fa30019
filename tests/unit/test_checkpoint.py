"""The code-free checkpoint format: exact round trips, and one CheckpointError for every damage."""
from __future__ import annotations

import json
import math
import pickle  # only to build hostile test files; nothing unpickles what a user hands us
import struct
import zipfile
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from taichi_cov.files import checkpoint as C
from taichi_cov.protocol.automaton import Mode, Watchdog
from taichi_cov.files.checkpoint import CheckpointError, read_checkpoint, scenario_digest, write_checkpoint
from taichi_cov.errors import TaichiCovError
from taichi_cov.files.results import TimeSeries
from taichi_cov.scenario import load_scenario

DIGEST = "d" * 64


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def _same(a, b) -> bool:
    """Structural, bitwise equality (types included; floats by their IEEE bits)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, np.generic):
        return a.dtype == b.dtype and a.tobytes() == b.tobytes()
    if isinstance(a, float):
        return _bits(a) == _bits(b)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if hasattr(a, "__dict__") or hasattr(type(a), "__slots__"):
        return _same(C._Encoder().node(a, "a"), C._Encoder().node(b, "b"))
    return a == b


def sample_state() -> dict:
    ts = TimeSeries(2)
    ts.append(0.0, 1.5, 0.1, 0.2, np.zeros((2, 3)), [0.0, 1.0], [0, 1], [12.6, math.nan])
    return {
        "Q": np.arange(24, dtype=np.float32).reshape(2, 3, 4),
        "mask": np.array([[True, False]]),
        "empty": np.zeros((0, 5), dtype=np.int16),
        "u8": np.array([255], dtype=np.uint8),
        "floats": [math.inf, -math.inf, math.nan, -0.0, 0.0, 5e-324, 1.7976931348623157e308],
        "ints": (0, -1, 2 ** 127 + 3, -(2 ** 70)),
        "flags": [True, False, None],
        "text": "name with \n newline, \"quotes\", \x00 and ünïcødé ✓",
        "scalars": (np.float64(-0.0), np.int64(7), np.bool_(True)),
        "int_keys": {3: "three", (1, 2): [1]},
        "series": ts,
        "mode": Mode.GLOBAL,
        "watchdog": Watchdog(30.0, 1e-3),
        "nested": {"a": [{"b": ({"c": np.ones(2)},)}]},
    }


def test_round_trip_is_bitwise_for_every_leaf_kind(tmp_path):
    state = sample_state()
    p = write_checkpoint(tmp_path / "ck.npz", state, DIGEST)
    back = read_checkpoint(p, DIGEST)
    assert _same(state, back)
    assert back["series"].n_agents == 2 and isinstance(back["series"], TimeSeries)
    assert back["mode"] is Mode.GLOBAL
    assert math.copysign(1.0, back["floats"][3]) == -1.0 and math.isnan(back["floats"][2])


def test_nan_payload_bits_survive(tmp_path):
    odd_nan = struct.unpack("<d", bytes.fromhex("0100000000f8ff7f"))[0]
    back = read_checkpoint(write_checkpoint(tmp_path / "ck.npz", [odd_nan], DIGEST), DIGEST)
    assert _bits(back[0]).hex() == "0100000000f8ff7f"


leaves = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True), st.text(),
                   st.builds(np.array, st.lists(st.floats(width=32), max_size=5)).map(lambda a: a.astype(np.float32)),
                   st.builds(np.array, st.lists(st.integers(-2 ** 63, 2 ** 63 - 1), max_size=5)).map(
                       lambda a: a.astype(np.int64)))
trees = st.recursive(leaves, lambda kids: st.one_of(st.lists(kids, max_size=4), st.tuples(kids, kids),
                                                     st.dictionaries(st.text(max_size=5), kids, max_size=4)),
                     max_leaves=20)


@settings(max_examples=60, deadline=None)
@given(trees)
def test_any_tree_of_allowed_leaves_round_trips(tree):
    data = C.encode_checkpoint(tree, DIGEST)
    assert _same(C.decode_checkpoint(data, DIGEST), tree)


def test_the_file_is_a_plain_npz_readable_without_pickle(tmp_path):
    p = write_checkpoint(tmp_path / "ck.npz", sample_state(), DIGEST)
    with np.load(p, allow_pickle=False) as npz:
        meta = json.loads(npz["meta"].tobytes())
        assert meta["version"] == C.VERSION and meta["scenario_digest"] == DIGEST
        assert len(meta["content_sha256"]) == 64
        assert npz["a0"].shape == (2, 3, 4)


def test_objects_outside_the_allow_list_are_refused_at_write_time(tmp_path):
    class Foreign:
        pass

    with pytest.raises(CheckpointError, match=r"state\['x'\]\[1\].*cannot be checkpointed"):
        write_checkpoint(tmp_path / "ck.npz", {"x": [1, Foreign()]}, DIGEST)
    with pytest.raises(CheckpointError, match="dtype object"):
        write_checkpoint(tmp_path / "ck.npz", {"x": np.array([None])}, DIGEST)
    assert not (tmp_path / "ck.npz").exists()


# ----------------------------------------------------------------------------- damage
@pytest.fixture(scope="module")
def good_bytes() -> bytes:
    return C.encode_checkpoint(sample_state(), DIGEST)


def _refused(tmp_path, data: bytes, match: str, digest: str | None = DIGEST) -> CheckpointError:
    p = tmp_path / "ck.npz"
    p.write_bytes(data)
    with pytest.raises(CheckpointError, match=match) as err:
        read_checkpoint(p, digest)
    assert str(p) in str(err.value) and isinstance(err.value, TaichiCovError)
    return err.value


def test_every_single_bit_flip_is_detected(tmp_path, good_bytes):
    """Each of a spread of 400 bit positions over the whole file (headers, arrays, JSON, hash)."""
    n_bits = len(good_bytes) * 8
    positions = sorted(set(np.linspace(0, n_bits - 1, 400).astype(int)) | set(range(n_bits - 8 * 64, n_bits, 37)))
    for bit in positions:
        bad = bytearray(good_bytes)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(CheckpointError):
            C.decode_checkpoint(bytes(bad), DIGEST, "f")


@pytest.mark.parametrize("cut", [1, 10, 64, 65, 500])
def test_a_truncated_file_is_refused(tmp_path, good_bytes, cut):
    _refused(tmp_path, good_bytes[:-cut], "damaged checkpoint|truncated")


def test_an_empty_file_is_refused(tmp_path):
    _refused(tmp_path, b"", "empty file")


def test_a_pickle_file_is_refused_without_being_loaded(tmp_path):
    marker = tmp_path / "executed"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    _refused(tmp_path, pickle.dumps({"version": 1, "state": Evil()}), "pickle file")
    assert not marker.exists()


def test_a_foreign_file_is_refused(tmp_path):
    _refused(tmp_path, b"hello world, not a checkpoint at all" * 4, "not a taichi-cov checkpoint")


def test_a_plain_npz_that_is_not_a_checkpoint_is_refused(tmp_path):
    import io

    buf = io.BytesIO()
    np.savez(buf, x=np.ones(3))
    _refused(tmp_path, buf.getvalue(), "damaged checkpoint")


def _resealed(meta_change) -> bytes:
    """A checkpoint whose JSON was edited and whose whole-file hash was recomputed (a crafted file)."""
    import hashlib
    import io

    enc = C._Encoder()
    tree = enc.node({"x": np.ones(2)}, "state")
    meta = {"format": C.FORMAT, "version": C.VERSION, "scenario_digest": DIGEST, "tree": tree,
            "arrays": ["a0"], "content_sha256": C._content_hash(tree, enc.arrays)}
    meta_change(meta)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for key, arr in (("a0", enc.arrays["a0"]),
                         ("meta", np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))):
            with zf.open(f"{key}.npy", "w") as fh:
                np.lib.format.write_array(fh, arr)
        zf.comment = b"0" * 64
    data = buf.getvalue()[:-64]
    return data + hashlib.sha256(data).hexdigest().encode()


def test_another_format_version_is_refused(tmp_path):
    _refused(tmp_path, _resealed(lambda m: m.update(version=1)), "format version 1")


def test_another_scenarios_checkpoint_is_refused(tmp_path, good_bytes):
    _refused(tmp_path, good_bytes, "another scenario or grid", digest="e" * 64)


def test_a_crafted_content_change_is_refused_by_the_content_hash(tmp_path):
    _refused(tmp_path, _resealed(lambda m: m["tree"]["__dict__"][0].__setitem__(1, 5)), "content SHA-256")


def test_a_class_outside_the_allow_list_is_never_imported(tmp_path):
    def evil(m):
        m["tree"] = {"__object__": "os:system", "state": {"__dict__": []}}
        m["content_sha256"] = C._content_hash(m["tree"], {"a0": np.ones(2)})

    _refused(tmp_path, _resealed(evil), "os:system.*refused")


def test_a_missing_file_is_a_checkpoint_error(tmp_path):
    with pytest.raises(CheckpointError, match="cannot read"):
        read_checkpoint(tmp_path / "nope.npz", DIGEST)


# ----------------------------------------------------------------------------- scenario digest
def test_digest_ignores_t_final_and_nothing_else():
    sc = load_scenario("experiment")
    d = scenario_digest(sc)
    assert scenario_digest(sc.with_overrides(t_final=sc.t_final * 3)) == d
    assert scenario_digest(sc.with_overrides(seed=sc.seed + 1)) != d
    assert scenario_digest(replace(sc, spacing=tuple(h * 0.5 for h in sc.spacing))) != d
    assert scenario_digest(replace(sc, name=sc.name + "x")) != d


@pytest.mark.parametrize("tree", [
    {"__int__": "taichi_cov.protocol.automaton:Watchdog", "value": 5},  # an allowed class, but not an integer type
    {"__float__": "zz"}, {"__array__": "a9"}, {"__dict__": [[[1], 2]]}, {"__object__": 5, "state": {}},
    {"__tuple__": 3}, {"a": 1, "b": 2, "c": 3}, float("nan"),
    {"__object__": "taichi_cov.protocol.automaton:Watchdog", "state": {"__dict__": [[{"__float__": "00"}, 1]]}},
])
def test_a_crafted_tree_is_one_checkpoint_error(tmp_path, tree):
    def craft(m):
        m["tree"] = tree
        m["content_sha256"] = C._content_hash(tree, {"a0": np.ones(2)}) if tree == tree else "x"

    _refused(tmp_path, _resealed(craft), "damaged checkpoint|content SHA-256")
