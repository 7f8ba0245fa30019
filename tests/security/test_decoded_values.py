"""Issue 24, case 3: decoded values are checked, naming the file and the array.

Checkpoints crafted with the project's own encoder (the whole-file hash then matches) holding inf,
NaN, negative or complex coverage are refused; a compressed member (which could inflate) is refused
from the zip directory; a decay-map .npz is checked from its member's header (dtype, shape) before
its data is read, so a small file claiming gigabytes is refused without inflating it; complex or
structured decay rates and complex plug-in commands are refused.
"""
from __future__ import annotations

import hashlib
import io
import zipfile

import numpy as np
import pytest

from hostile import local_scenario
from taichi_cov.files.checkpoint import _HASH_LEN, CheckpointError, decode_checkpoint, encode_checkpoint
from taichi_cov.control import checked_command, checked_commands
from taichi_cov.errors import PluginError, ScenarioError
from taichi_cov.files.npz_headers import NpzHeaderError, load_checked_member, member_headers


def _q(value) -> np.ndarray:
    q = np.zeros((4, 4, 4))
    q[1, 2, 3] = value
    return q


@pytest.mark.parametrize("value,what", [(np.inf, "inf"), (np.nan, "NaN"), (-1.0, "negative values")])
def test_a_crafted_checkpoint_with_bad_coverage_is_refused_naming_file_and_array(value, what):
    data = encode_checkpoint({"time": 1.0, "Q": _q(value)}, "d" * 64)
    with pytest.raises(CheckpointError, match=rf"^ck\.npz: refused: state\['Q'\] holds {what} \(must be finite"):
        decode_checkpoint(data, "d" * 64, "ck.npz")


def test_bad_values_in_the_raw_decay_state_and_the_time_are_refused():
    raw = {"q": np.zeros(3), "updated": np.array([0.0, np.inf, 1.0]), "now": 1.0}
    with pytest.raises(CheckpointError, match=r"state\['Q_raw'\]\['updated'\] holds inf"):
        decode_checkpoint(encode_checkpoint({"Q_raw": raw}, "d" * 64), "d" * 64, "ck.npz")
    with pytest.raises(CheckpointError, match=r"state\['time'\] holds NaN"):
        decode_checkpoint(encode_checkpoint({"time": float("nan")}, "d" * 64), "d" * 64, "ck.npz")


def _rehash(body_without_hash: bytes) -> bytes:
    return body_without_hash + hashlib.sha256(body_without_hash).hexdigest().encode("ascii")


def _archive(members: dict[str, bytes], compression=zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=compression) as zf:
        for name, raw in members.items():
            zf.writestr(name, raw)
        zf.comment = b"0" * _HASH_LEN
    return _rehash(buf.getvalue()[:-_HASH_LEN])


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, a, allow_pickle=False)
    return buf.getvalue()


def test_a_complex_coverage_array_is_refused_from_its_header_even_past_the_encoder():
    """The encoder refuses complex leaves; a file written by hand (hash recomputed) is refused on read."""
    with pytest.raises(CheckpointError, match="real-number or bool arrays only"):
        encode_checkpoint({"Q": _q(0) + 1j}, "d" * 64)
    good = encode_checkpoint({"Q": _q(0.0)}, "d" * 64)
    with zipfile.ZipFile(io.BytesIO(good)) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    members["a0.npy"] = _npy(_q(0.0) + 1j)
    with pytest.raises(CheckpointError, match=r"refused: member 'a0' has dtype complex128: must be a real"):
        decode_checkpoint(_archive(members), "d" * 64, "ck.npz")
    members["a0.npy"] = _npy(np.zeros(3, dtype=[("x", "<f8")]))
    with pytest.raises(CheckpointError, match=r"member 'a0' has dtype .*must be a real"):
        decode_checkpoint(_archive(members), "d" * 64, "ck.npz")


def test_a_compressed_checkpoint_member_is_refused_before_it_is_inflated():
    good = encode_checkpoint({"Q": _q(0.0)}, "d" * 64)
    with zipfile.ZipFile(io.BytesIO(good)) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    with pytest.raises(CheckpointError, match=r"member 'a0.npy' is compressed"):
        decode_checkpoint(_archive(members, zipfile.ZIP_DEFLATED), "d" * 64, "ck.npz")


def _bomb(path, shape, dtype="<f8") -> None:
    """An .npz whose 'rate' member claims ``shape`` in its header but holds (almost) no data: reading it
    would try to inflate and allocate the claimed size."""
    header = io.BytesIO()
    np.lib.format.write_array_header_2_0(header, {"descr": dtype, "fortran_order": False, "shape": shape})
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("rate.npy", header.getvalue() + b"\0" * 1024)


def test_a_decay_map_claiming_gigabytes_is_refused_from_its_header_without_reading(tmp_path, monkeypatch):
    from taichi_cov.domain import build_domain, build_grid
    from taichi_cov.scenario import decay_rates, load_scenario

    _bomb(tmp_path / "rates.npz", (1024, 1024, 256))  # 2 GiB of float64 claimed, 1.2 kB on disk
    assert member_headers(tmp_path / "rates.npz")["rate"].nbytes == 2 ** 31
    sc_path = tmp_path / "s.toml"
    sc_path.write_text(local_scenario().replace("c_star = 3.0", 'c_star = 3.0\naccumulation = "continuous"\n'
                                                                 'decay_map = "rates.npz"'))
    sc = load_scenario(sc_path)
    grid = build_grid(sc, build_domain(sc))

    def no_read(*a, **k):
        raise AssertionError("an array was read")

    monkeypatch.setattr(np.lib.format, "read_array", no_read)
    with pytest.raises(ScenarioError, match=r"coverage\.decay_map = .*rates\.npz.*member 'rate' has shape "
                                            r"\(1024, 1024, 256\) \(from its header; not read\)"):
        decay_rates(sc, grid)


@pytest.mark.parametrize("rate", [np.zeros((2, 2, 2), dtype=complex), np.zeros((2, 2, 2), dtype=[("r", "<f8")]),
                                  np.array([["a"]])])
def test_complex_structured_or_text_decay_rates_are_refused_naming_the_member(tmp_path, rate):
    np.savez(tmp_path / "rates.npz", rate=rate)
    with pytest.raises(NpzHeaderError, match=r"member 'rate' has dtype .*must be a real number array"):
        load_checked_member(tmp_path / "rates.npz", "rate")


@pytest.mark.parametrize("bad", [np.array([1j, 0, 0, 0]), [0.0, 0.0, 1j, 0.0], np.zeros(4, dtype=[("u", "<f8")]),
                                 ["1", "0", "0", "0"]])
def test_complex_or_structured_plug_in_commands_are_refused(bad):
    with pytest.raises(PluginError, match="expected 4 finite numbers"):
        checked_command("law", bad)
    with pytest.raises(PluginError):
        checked_commands("law", [bad], 1)


def test_a_results_folders_npz_is_checked_from_its_headers_before_figures_read_it(tmp_path, monkeypatch):
    """``coverage.npz`` / ``slices.npz`` of a shared results folder: real members of a size memory holds."""
    from taichi_cov.files.npz_headers import check_archive

    _bomb(tmp_path / "slices.npz", (1024, 1024, 256))
    with pytest.raises(NpzHeaderError, match=r"slices\.npz: its arrays would take 2147483648 bytes .*not read"):
        check_archive(tmp_path / "slices.npz", max_bytes=2 ** 30)
    np.savez(tmp_path / "coverage.npz", Q=np.zeros(3, dtype=complex), mask=np.ones(3, bool))
    with pytest.raises(NpzHeaderError, match=r"coverage\.npz: member 'Q' has dtype complex128"):
        check_archive(tmp_path / "coverage.npz")
