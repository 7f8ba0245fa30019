"""A run's growing records in an append-only log beside its checkpoint (issue 33, deviation 100).

What only grows in a simulation's state — the time series' columns, the y = 0 snapshots, the protocol's landing,
stranding, loss and (closed) deployment records, the disturbances' dropouts and repartitions — is not held in the
checkpoint: each checkpoint appends one *chunk* holding the records added since the last one to
``checkpoint.log`` (beside ``checkpoint.npz``) and fsyncs it, then writes the checkpoint, which records the
log's *mark*: its valid length in bytes, its chunk count, the records per list and the SHA-256 of its bytes up
to the mark. A checkpoint then costs what the state holds now, not what the run has logged so far.

The log is a sequence of ``<8-byte little-endian length><chunk>``; a chunk is a checkpoint-format archive
(:func:`taichi_cov.files.checkpoint.encode_checkpoint`: code-free, its own hashes) of {list name: its new
records}, a list of floats or of equal-shaped arrays stored as one array. :func:`read_log` (``resume``) refuses a
log shorter than the mark or whose bytes up to it do not hash to the mark (one line naming the file), decodes it,
and truncates it to the mark: what a process killed after an append and before its checkpoint left past the mark
is dropped, and the run continues from the checkpoint exactly.
"""
from __future__ import annotations

import hashlib
import os
import struct
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .checkpoint import CheckpointError, decode_checkpoint, encode_checkpoint
from .results import KILL_ENV, kill_point

_LEN = struct.Struct("<Q")
def log_path(checkpoint_path: str | Path) -> Path:
    """The log beside a checkpoint: ``checkpoint.npz`` -> ``checkpoint.log``."""
    return Path(checkpoint_path).with_suffix(".log")


def _pack(items: list) -> Any:
    first = items[0]
    if all(type(x) is float for x in items):
        return ("floats", np.array(items, dtype=np.float64))
    if isinstance(first, np.ndarray) and all(isinstance(x, np.ndarray) and x.shape == first.shape
                                             and x.dtype == first.dtype for x in items):
        return ("stack", np.stack(items))
    if type(first) is tuple and all(type(x) is tuple and len(x) == 2 and type(x[0]) is float and
                                    isinstance(x[1], np.ndarray) and x[1].shape == first[1].shape and
                                    x[1].dtype == first[1].dtype for x in items):
        return ("pairs", np.array([x[0] for x in items], dtype=np.float64), np.stack([x[1] for x in items]))
    return ("items", list(items))


def _unpack(v: Any, where: str) -> list:
    kind = v[0] if type(v) is tuple and v else None
    if kind == "floats" and len(v) == 2 and isinstance(v[1], np.ndarray) and v[1].dtype == np.float64 \
            and v[1].ndim == 1:
        return v[1].tolist()
    if kind == "stack" and len(v) == 2 and isinstance(v[1], np.ndarray) and v[1].ndim >= 1:
        return [np.array(x) for x in v[1]]
    if kind == "pairs" and len(v) == 3 and all(isinstance(x, np.ndarray) for x in v[1:]) and v[1].ndim == 1 \
            and v[1].dtype == np.float64 and v[2].ndim >= 1 and len(v[1]) == len(v[2]):
        return [(t, np.array(a)) for t, a in zip(v[1].tolist(), v[2])]
    if kind == "items" and len(v) == 2 and type(v[1]) is list:
        return v[1]
    raise CheckpointError(f"{where}: damaged log: a chunk's records are not in the log's format")


class RunLog:
    """The append side of a checkpoint's log: how much of each list is on disk, and the running SHA-256."""

    def __init__(self, path: str | Path, scenario_digest: str) -> None:
        self.path = Path(path)
        self.digest = scenario_digest
        self.counts: dict[str, int] = {}
        self.size = 0
        self.chunks = 0
        self.sha = hashlib.sha256()

    def mark(self) -> dict:
        """What a checkpoint records of this log (the state schema's ``log`` member)."""
        return {"bytes": self.size, "chunks": self.chunks, "sha256": self.sha.hexdigest(),
                "counts": dict(self.counts)}

    def append(self, lists: dict[str, list], marks: dict[str, int]) -> dict:
        """Append, as one chunk, ``lists[name][on disk : marks[name]]`` for every list, fsync; return the mark.
        A list shorter on disk than written (a state put back to before a flushed one) starts the log anew."""
        mark, flush = self.prepare(lists, marks)
        flush()
        return mark

    def prepare(self, lists: dict[str, list], marks: dict[str, int]) -> "tuple[dict, Callable[[], None]]":
        """:meth:`append` in two halves: the chunk encoded and the mark it gives, now; and the function that
        writes and fsyncs it (and then counts it as on disk), which must have returned before a checkpoint naming
        that mark is renamed into place. The checkpoint's own write runs beside it (deviation 119)."""
        if any(marks.get(k, 0) < n for k, n in self.counts.items()):
            self.__init__(self.path, self.digest)
        tails = {k: lists[k][self.counts.get(k, 0):n] for k, n in marks.items() if n > self.counts.get(k, 0)}
        if not tails and self.path.exists():
            return self.mark(), lambda: None
        data = encode_chunk(tails, self.digest) if tails else b""
        rec = (_LEN.pack(len(data)) + data) if tails else b""
        sha = self.sha.copy()
        sha.update(rec)
        at, size, chunks = self.size, self.size + len(rec), self.chunks + (1 if tails else 0)
        counts = {**self.counts, **{k: marks[k] for k in tails}}
        mark = {"bytes": size, "chunks": chunks, "sha256": sha.hexdigest(), "counts": dict(counts)}

        def flush() -> None:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o666)
            try:
                os.ftruncate(fd, at)  # anything past the mark (a killed process's) goes
                os.lseek(fd, at, os.SEEK_SET)
                view = memoryview(rec)
                while view:
                    view = view[os.write(fd, view):]
                os.fsync(fd)
            finally:
                os.close(fd)
            self.sha, self.size, self.chunks, self.counts = sha, size, chunks, counts
            kill_point("log-appended")
        return mark, flush


def encode_chunk(tails: dict[str, list], scenario_digest: str) -> bytes:
    """One chunk's bytes: the new records of each list (non-empty lists only)."""
    return encode_checkpoint({k: _pack(v) for k, v in tails.items()}, scenario_digest)


def read_log(checkpoint_path: str | Path, mark: Any, scenario_digest: str) -> tuple[dict[str, list], RunLog]:
    """The lists the log beside ``checkpoint_path`` holds up to ``mark`` (a checkpoint's ``log``), checked
    against it, and the :class:`RunLog` to go on appending with; the log is truncated to the mark."""
    path = log_path(checkpoint_path)
    n, chunks, sha, counts = mark["bytes"], mark["chunks"], mark["sha256"], mark["counts"]
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            data = fh.read(n)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing: the checkpoint {checkpoint_path} needs its log ({n} bytes) "
                              "for the run's time series and events; refused") from None
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read the run's log: {exc.strerror or exc}") from None
    if size < n:
        raise CheckpointError(f"{path}: truncated: {size} bytes, its checkpoint {checkpoint_path} records {n}; "
                              "refused")
    h = hashlib.sha256(data)
    if h.hexdigest() != sha:
        raise CheckpointError(f"{path}: its first {n} bytes do not hash to the SHA-256 its checkpoint "
                              f"{checkpoint_path} records (altered, or of another run); refused")
    lists: dict[str, list] = {}
    at, k = 0, 0
    while at < n:
        if at + _LEN.size > n:
            raise CheckpointError(f"{path}: damaged log: chunk {k} is cut off")
        size_k = _LEN.unpack_from(data, at)[0]
        at += _LEN.size
        if size_k > n - at:
            raise CheckpointError(f"{path}: damaged log: chunk {k} is cut off")
        chunk = decode_checkpoint(data[at:at + size_k], scenario_digest, f"{path} (chunk {k})")
        if type(chunk) is not dict:
            raise CheckpointError(f"{path}: damaged log: chunk {k} is not a table of lists")
        for name, v in chunk.items():
            lists.setdefault(str(name), []).extend(_unpack(v, f"{path} (chunk {k}, {name!r})"))
        at += size_k
        k += 1
    got = {name: len(v) for name, v in lists.items()}
    if k != chunks or got != {name: c for name, c in counts.items() if c}:
        raise CheckpointError(f"{path}: holds {k} chunks with {got} records, its checkpoint {checkpoint_path} "
                              f"records {chunks} chunks with {counts}; refused")
    log = RunLog(path, scenario_digest)
    log.size, log.chunks, log.sha, log.counts = n, chunks, h, dict(counts)
    if size > n:
        with open(path, "r+b") as fh:  # what a process killed after an append, before its checkpoint, left
            fh.truncate(n)
            fh.flush()
            os.fsync(fh.fileno())
    return lists, log


__all__ = ["KILL_ENV", "RunLog", "encode_chunk", "kill_point", "log_path", "read_log"]
