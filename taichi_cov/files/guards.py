"""The one guard every file we read passes first (issue 31, item 7; docs/deviations.md 91).

Before a byte of a file's data is read: it must be a regular file (a FIFO would block the reader
forever, a device never ends, a folder is no file: each is refused naming what it is) and its size —
or, for a format whose header states it (an ``.npz``'s member headers, a mesh's face count), what it
will take once read — must fit the process's memory limit: ``--max-memory`` where the command has it
(:func:`set_memory_limit`, called by the CLI before any work), else and at most the machine's
available memory. A text file that is parsed whole (TOML, JSON, CSV) is held to
:data:`TEXT_PARSE_FACTOR` x its size, what its parsed form takes (measured: tomllib's tables of a
600 MB file took 1.3 GB RSS).

The bottom room: it imports nothing of taichi_cov but :mod:`taichi_cov.errors`.
"""
from __future__ import annotations

import math
import os
import stat
from pathlib import Path

from ..errors import TaichiCovError

#: bytes of memory per byte of a text file that is parsed whole (Python's str, then dicts, lists, floats)
TEXT_PARSE_FACTOR = 8

_limit: float | None = None


class FileGuardError(TaichiCovError, ValueError):
    """A file we were given that is no regular file, or too large for the memory limit (names the file)."""


def set_memory_limit(max_bytes: float | None) -> None:
    """The process's memory limit for what it reads (``--max-memory``); None: the available memory alone."""
    global _limit
    _limit = None if max_bytes is None else float(max_bytes)


def available_memory() -> int:
    """Bytes this machine can give a new allocation without swapping (psutil's ``available``)."""
    import psutil

    return int(psutil.virtual_memory().available)


def memory_limit() -> float:
    """The bytes a reader may allocate: ``--max-memory`` when given, at most the available memory."""
    avail = available_memory()
    return float(avail) if _limit is None else min(_limit, float(avail))


def limit_words() -> str:
    """Which limit :func:`memory_limit` is, for a message."""
    avail = available_memory()
    lim = memory_limit()
    which = "the --max-memory limit" if _limit is not None and _limit < avail else "the available memory"
    return f"{which} {_bytes(lim)}"


def _bytes(n: float) -> str:
    n = float(n)
    if not math.isfinite(n) or n > 1e300:
        return "more bytes than a float holds"
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} B" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"  # pragma: no cover


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def regular_file(path: str | Path, what: str = "file") -> int:
    """The size of the regular file at ``path`` (symbolic links followed), from ``stat`` alone: nothing is
    opened. A missing file, a folder, a FIFO, a device or a socket is a :class:`FileGuardError` naming it."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileGuardError(f"{path}: {what} not found (no such file)") from None
    except OSError as exc:
        raise FileGuardError(f"{path}: {what} cannot be read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise FileGuardError(f"{path}: {what} is {_kind(st.st_mode)}, not a regular file")
    return int(st.st_size)


def check_need(path: str | Path, what: str, need: float, how: str) -> None:
    """Refuse reading ``path`` when ``need`` bytes (found ``how``, before reading) pass the memory limit."""
    if not need <= memory_limit():
        raise FileGuardError(f"{path}: {what} would take {_bytes(need)} ({how}; not read), above "
                             f"{limit_words()}")


def check_file(path: str | Path, what: str = "file", factor: float = 1.0) -> int:
    """:func:`regular_file`, then its size x ``factor`` within the memory limit; returns the size."""
    size = regular_file(path, what)
    check_need(path, what, size * factor, f"{size} bytes on disk" + (f" x {factor:g} once parsed" if factor != 1 else ""))
    return size


def read_bytes(path: str | Path, what: str = "file") -> bytes:
    """The bytes of a regular file that fits the memory limit."""
    check_file(path, what)
    with open(path, "rb") as fh:
        return fh.read()


def read_text(path: str | Path, what: str = "file", encoding: str = "utf-8") -> str:
    """The text of a regular file that is parsed whole: its size x :data:`TEXT_PARSE_FACTOR` within the limit."""
    check_file(path, what, TEXT_PARSE_FACTOR)
    with open(path, "rb") as fh:
        return fh.read().decode(encoding)
