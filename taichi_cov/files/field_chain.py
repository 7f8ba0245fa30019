"""A big domain's coverage field in its checkpoints: a chain of files, a full one, then deltas (deviation 117).

A field whose stored state (Q, and with decay the update times, of the domain voxels) is at least
:data:`DELTA_FROM_BYTES` is not written into ``checkpoint.npz`` each time: the state file holds a *chain record*
``{"chain": [[file, sha256], ...]}`` naming files beside it, ``checkpoint.field-<n>.npz``:

* the first is a *full* file: the field's raw state (:meth:`CoverageField.raw_state`: ``coords``, ``q``, ``now``
  and with decay ``updated``);
* each further one a *delta*: the blocks whose words changed since the previous file (``blocks``: their numbers,
  ascending; ``q`` and ``updated``: those blocks' domain voxels in the payload's order; ``now``), whose header
  names its ``base`` (the previous file's name) and the base's SHA-256.

Every file is a checkpoint-format archive (:func:`taichi_cov.files.checkpoint.encode_checkpoint`: code-free, its
last 64 bytes the SHA-256 of the rest, which is the digest the chain records). A checkpoint then writes what
changed since the previous one, not the domain. A full file is written instead of a delta after
:data:`FULL_EVERY` deltas, or when more than half the blocks changed; the files the new chain no longer names are
deleted only after the state file naming it is renamed into place and its folder fsynced. A file of a chain is
written (straight to its new name, fsynced) before the state file that names it; a process killed before that
state file's rename leaves the previous state and its chain intact, the new file unnamed (overwritten or deleted
later). :func:`read_chain` (``resume``) checks every file's digest against the chain record, every delta's base
against the file before it, and refuses a missing, altered or foreign file with one line naming it.

Changed blocks are found on the host by comparing the stored words with the previously written state's
(the run loop keeps it anyway as its last consistent state, so no second copy), block by block with
``np.logical_or.reduceat``; deviation 117 says why not a dirty flag in the footprint kernel.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .checkpoint import CheckpointError, decode_checkpoint, encode_checkpoint
from .results import kill_point

#: a field whose raw state holds at least this many bytes is checkpointed as a chain (smaller ones inline)
DELTA_FROM_BYTES = 2 << 20  # benchmarks/checkpoint_chain.py: where a delta of 10 % of the blocks wins 6x
#: deltas after a full file before the next full one (the chain's length is at most FULL_EVERY + 1)
FULL_EVERY = 8
#: test hooks (as ``TAICHI_COV_KILL_AT``): override DELTA_FROM_BYTES and FULL_EVERY for a process
DELTA_FROM_ENV = "TAICHI_COV_DELTA_FROM"
FULL_EVERY_ENV = "TAICHI_COV_FULL_EVERY"
_NAME = re.compile(r"^(?P<stem>.+)\.field-(?P<n>[0-9]{1,12})\.npz$")
_HASH_LEN = 64


def field_file(checkpoint_path: str | Path, n: int) -> Path:
    """The n-th field file beside a checkpoint: ``checkpoint.npz`` -> ``checkpoint.field-<n>.npz``."""
    p = Path(checkpoint_path)
    return p.with_name(f"{p.stem}.field-{n}.npz")


def field_files(checkpoint_path: str | Path) -> list[Path]:
    """The field files beside a checkpoint, whichever chain names them (a new run deletes them)."""
    p = Path(checkpoint_path)
    try:
        names = os.listdir(p.parent)
    except OSError:
        return []
    return sorted(p.with_name(n) for n in names if (m := _NAME.match(n)) and m.group("stem") == p.stem)


def _bits(a: np.ndarray) -> np.ndarray:
    """The words of a float array as unsigned integers (compared bitwise: -0.0 is not +0.0, NaN equals itself)."""
    a = np.ascontiguousarray(a)
    return a.view(np.dtype(f"u{a.dtype.itemsize}"))


def field_bytes(raw: dict) -> int:
    """Bytes of a field's raw state (what a full file holds)."""
    return sum(int(np.asarray(raw[k]).nbytes) for k in ("q", "updated") if k in raw)


class FieldChain:
    """The writer side of a checkpoint's field chain: the files the last state file names, and their field.

    ``offsets`` (n_blocks + 1,) are the first domain voxel of each block in the raw state's order
    (:func:`block_offsets`)."""

    def __init__(self, checkpoint_path: str | Path, scenario_digest: str, offsets: np.ndarray,
                 delta_from: int | None = None, full_every: int | None = None) -> None:
        self.path = Path(checkpoint_path)
        self.digest = scenario_digest
        self.offsets = np.asarray(offsets, dtype=np.int64)
        self.delta_from = int(os.environ.get(DELTA_FROM_ENV, DELTA_FROM_BYTES)) if delta_from is None else delta_from
        self.full_every = int(os.environ.get(FULL_EVERY_ENV, FULL_EVERY)) if full_every is None else full_every
        self.chain: list[list[str]] = []  #: [[file name, sha256], ...] as the last committed state names them
        self.last: dict | None = None  #: the field state those files hold (the arrays, not a copy)
        self._pending: tuple | None = None  # (chain, last) written, not yet named by a renamed state file
        self._stale = self._found()  # field files beside the checkpoint that no state names (deleted on commit)
        self.files_written = 0  #: field files this writer wrote (a diagnostic for tests and benchmarks)
        self.bytes_written = 0

    def _found(self) -> set[str]:
        return {f.name for f in field_files(self.path)}

    def inline(self, raw: dict) -> bool:
        """Whether a field of this size goes into the state file itself (below :attr:`delta_from` bytes)."""
        return field_bytes(raw) < self.delta_from

    def changed_blocks(self, raw: dict) -> np.ndarray:
        """The numbers of the blocks whose stored words (Q, update times) differ from :attr:`last`'s."""
        old = self.last
        diff = _bits(raw["q"]) != _bits(old["q"])
        if "updated" in raw:
            diff |= _bits(raw["updated"]) != _bits(old["updated"])
        if not diff.size:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(np.logical_or.reduceat(diff, self.offsets[:-1]))

    def write(self, raw: dict) -> dict:
        """Write what the field ``raw`` (:meth:`CoverageField.raw_state`) needs beyond the chain on disk (a delta,
        or a full file) and return the state file's chain record; :meth:`commit` once that state file is renamed."""
        record, flush = self.prepare(raw)
        flush()
        return record

    def prepare(self, raw: dict) -> "tuple[dict, Callable[[], None]]":
        """:meth:`write` in two halves: the file encoded and the chain record, now; and the function that writes
        and fsyncs it, which must have returned before the state file naming the record is renamed into place."""
        n_blocks = len(self.offsets) - 1
        full = self.last is None or not self.chain or len(self.chain) > self.full_every
        blocks = None
        if not full:
            blocks = self.changed_blocks(raw)
            full = 2 * len(blocks) > n_blocks
        seq = (int(_NAME.match(self.chain[-1][0]).group("n")) + 1) if self.chain else 0
        name = field_file(self.path, seq).name
        if full:
            body = {"kind": "full", "field": raw}
            chain = []
        else:
            sel = np.repeat(np.isin(np.arange(n_blocks), blocks), np.diff(self.offsets))
            body = {"kind": "delta", "base": self.chain[-1][0], "base_sha256": self.chain[-1][1],
                    "blocks": blocks.astype(np.int64), "q": raw["q"][sel], "now": raw["now"],
                    **({"updated": raw["updated"][sel]} if "updated" in raw else {})}
            chain = list(self.chain)
        data = encode_checkpoint(body, self.digest)
        chain.append([name, data[-_HASH_LEN:].decode("ascii")])
        self._pending = (chain, raw)

        def flush() -> None:
            _write_new(self.path.with_name(name), data)
            self.files_written += 1
            self.bytes_written += len(data)
        return {"chain": [list(x) for x in chain]}, flush

    def commit(self) -> None:
        """The state file naming the last :meth:`write`'s chain is in place: that chain is the one on disk now;
        files no chain names any more are deleted, after the folder is fsynced (so the rename is durable first)."""
        if self._pending is None:
            return
        old = {name for name, _ in self.chain}
        self.chain, self.last = self._pending
        self._pending = None
        keep = {name for name, _ in self.chain}
        self._stale = (self._stale | old) - keep
        if not self._stale:
            return
        _fsync_dir(self.path.parent)
        kill_point("field-before-prune")
        for name in sorted(self._stale):
            try:
                os.unlink(self.path.with_name(name))
            except FileNotFoundError:
                pass
        self._stale = set()
        kill_point("field-pruned")

    def adopt(self, chain: list, raw: dict) -> None:
        """The chain a restored state named, and the field it holds (``resume`` goes on from it)."""
        self.chain, self.last, self._pending = [list(x) for x in chain], raw, None
        self._stale = self._found() - {name for name, _ in self.chain}

    def drop(self) -> None:
        """An inline state file was written: no chain is named any more (its files are deleted on commit)."""
        self._pending = ([], None)


def block_offsets(cells: np.ndarray) -> np.ndarray:
    """(n_blocks + 1,) int64: where each block's domain voxels start in a raw state's ``q`` (``cells``: the
    layout's (n_blocks, BLOCK³) domain mask)."""
    return np.concatenate([[0], np.cumsum(cells.sum(axis=1), dtype=np.int64)])


def _write_new(path: Path, data: bytes) -> None:
    """Write ``data`` to a file no state names yet (its own new name): written, fsynced; kill points halfway
    and after, for the tests."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)  # less the umask, as every file of ours
    try:
        half = len(data) // 2
        for part, point in ((memoryview(data)[:half], f"field-half:{path.name}"), (memoryview(data)[half:], None)):
            while part:
                part = part[os.write(fd, part):]
            if point:
                kill_point(point)
        os.fsync(fd)
    finally:
        os.close(fd)
    kill_point(f"field-written:{path.name}")


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def is_chain(field: Any) -> bool:
    """Whether a decoded state's ``field`` is a chain record (else the field itself, inline)."""
    return isinstance(field, dict) and set(field) == {"chain"}


def read_chain(checkpoint_path: str | Path, record: Any, scenario_digest: str, offsets: np.ndarray) -> dict:
    """The field a state file's chain record names, assembled from its files (each checked against the record's
    digest and its delta's base against the file before it); one CheckpointError naming the file otherwise."""
    ck = Path(checkpoint_path)
    chain = record.get("chain") if isinstance(record, dict) else None
    if not isinstance(chain, list) or not chain or not all(
            isinstance(x, list) and len(x) == 2 and all(isinstance(s, str) for s in x) and _NAME.match(x[0])
            and _NAME.match(x[0]).group("stem") == ck.stem and len(x[1]) == _HASH_LEN for x in chain):
        raise CheckpointError(f"{ck}: refused: state['field']['chain'] is not a list of [checkpoint.field-<n>.npz, "
                              "SHA-256] pairs")
    offsets = np.asarray(offsets, dtype=np.int64)
    n_blocks = len(offsets) - 1
    counts = np.diff(offsets)
    field: dict | None = None
    for k, (name, sha) in enumerate(chain):
        path = ck.with_name(name)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise CheckpointError(f"{path}: missing: the checkpoint {ck} needs it (field file {k + 1} of "
                                  f"{len(chain)} of its chain); refused") from None
        except OSError as exc:
            raise CheckpointError(f"{path}: cannot read the field file: {exc.strerror or exc}") from None
        if data[-_HASH_LEN:].decode("ascii", "replace") != sha:
            raise CheckpointError(f"{path}: its SHA-256 is not the one its checkpoint {ck} records (altered, "
                                  "replaced or of another run); refused")
        body = decode_checkpoint(data, scenario_digest, str(path))
        kind = body.get("kind") if isinstance(body, dict) else None
        if k == 0:
            if kind != "full" or not isinstance(body.get("field"), dict):
                raise CheckpointError(f"{path}: refused: the first file of a field chain must be a full field")
            field = dict(body["field"])
            for key in ("q", "updated"):
                if key in field:
                    field[key] = np.array(field[key])  # writable: the deltas go into it
            continue
        if kind != "delta" or body.get("base") != chain[k - 1][0] or body.get("base_sha256") != chain[k - 1][1]:
            raise CheckpointError(f"{path}: refused: a delta must name its base {chain[k - 1][0]} and that file's "
                                  f"SHA-256 (names {str(body.get('base'))[:60]!r})")
        blocks = np.asarray(body.get("blocks"))
        if blocks.dtype.kind not in "iu" or blocks.ndim != 1 or (blocks.size and (
                blocks.min() < 0 or blocks.max() >= n_blocks or np.any(np.diff(blocks) <= 0))):
            raise CheckpointError(f"{path}: refused: its block numbers must be ascending, in [0, {n_blocks - 1}]")
        sel = np.repeat(np.isin(np.arange(n_blocks), blocks), counts)
        want = int(counts[blocks].sum()) if blocks.size else 0
        for key in ("q", "updated"):
            if (key in field) != (key in body):
                raise CheckpointError(f"{path}: refused: its {key!r} does not match the full field's members")
            if key in body:
                v = np.asarray(body[key])
                if v.shape != (want,) or v.dtype != field[key].dtype or field[key].shape != sel.shape:
                    raise CheckpointError(f"{path}: refused: its {key!r} holds {v.shape} {v.dtype} words, its "
                                          f"{blocks.size} blocks {want} of {field[key].dtype}")
                field[key][sel] = v
        field["now"] = body.get("now")
    return field


__all__ = ["DELTA_FROM_BYTES", "FULL_EVERY", "FieldChain", "block_offsets", "field_file", "field_files", "is_chain",
           "read_chain"]
