"""``.npz`` members checked from their ``.npy`` headers before a byte of their data is read (issue 24).

An ``.npz`` is a zip archive; a compressed member of a few MB can inflate to GB. Each member's
header states its dtype and shape, so a reader can refuse a member of the wrong kind or size
before ``np.load`` inflates it: :func:`member_headers` reads only those headers
(``numpy.lib.format.read_magic`` / ``read_array_header_1_0`` / ``_2_0``), and
:func:`load_checked_member` reads one member after its header passed.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .guards import FileGuardError, limit_words, memory_limit, regular_file

REAL_KINDS = "biuf"  #: bool, signed, unsigned, float: no complex, structured, string or object arrays


@dataclass(frozen=True)
class MemberHeader:
    dtype: np.dtype
    shape: tuple[int, ...]
    fortran_order: bool

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=object)) * self.dtype.itemsize


class NpzHeaderError(ValueError):
    """An .npz member whose header is unreadable or not what the reader allows (message names the member)."""


def member_headers(path: str | Path) -> dict[str, MemberHeader]:
    """The header of every ``.npy`` member of the archive at ``path``, by array name (no data read)."""
    out: dict[str, MemberHeader] = {}
    try:
        regular_file(path, ".npz file")  # a FIFO, a device or a folder is refused before anything opens it
    except FileGuardError as exc:
        raise NpzHeaderError(str(exc).removeprefix(f"{path}: ")) from None
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                name = info.filename[:-4]
                with zf.open(info) as fh:
                    out[name] = _header(fh, name)
    except zipfile.BadZipFile as exc:
        raise NpzHeaderError(f"is not an .npz archive ({exc})") from None
    return out


def _header(fh, name: str) -> MemberHeader:
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise NpzHeaderError(f"member {name!r}: .npy format version {version} is not read here (1.0 or 2.0)")
    except NpzHeaderError:
        raise
    except Exception as exc:  # noqa: BLE001 - a malformed header in any way
        raise NpzHeaderError(f"member {name!r}: unreadable .npy header ({type(exc).__name__}: {exc})") from None
    return MemberHeader(np.dtype(dtype), tuple(int(n) for n in shape), bool(fortran))


def check_real(header: MemberHeader, name: str) -> None:
    """Refuse a member that is not a plain real (or bool) array: complex, structured, strings, objects."""
    if header.dtype.kind not in REAL_KINDS or header.dtype.fields is not None or header.dtype.hasobject:
        raise NpzHeaderError(f"member {name!r} has dtype {header.dtype}: must be a real number array "
                             "(no complex, structured, string or object arrays)")


def load_checked_member(path: str | Path, name: str, shape: tuple[int, ...] | None = None,
                        max_bytes: int | None = None) -> np.ndarray:
    """Member ``name`` of the archive at ``path``, read only after its header showed a real dtype,
    ``shape`` (when given) and at most ``max_bytes`` bytes of data (when given)."""
    headers = member_headers(path)
    if name not in headers:
        raise NpzHeaderError(f"must hold an array named {name!r} (it holds {', '.join(sorted(headers)) or 'nothing'})")
    h = headers[name]
    check_real(h, name)
    if shape is not None and h.shape != tuple(shape):
        raise NpzHeaderError(f"member {name!r} has shape {h.shape} (from its header; not read); expected {tuple(shape)}")
    if max_bytes is not None and h.nbytes > max_bytes:
        raise NpzHeaderError(f"member {name!r} would take {h.nbytes} bytes (from its header; not read); "
                             f"at most {max_bytes} allowed")
    if not h.nbytes <= memory_limit():
        raise NpzHeaderError(f"member {name!r} would take {h.nbytes} bytes (from its header; not read), above "
                             f"{limit_words()}")
    with np.load(path, allow_pickle=False) as z:
        return z[name]


def check_archive(path: str | Path, max_bytes: float | None = None) -> dict[str, MemberHeader]:
    """Every member of the ``.npz`` at ``path`` real (no complex, structured, string or object arrays) and
    all of them together at most ``max_bytes`` of data (default: the process's memory limit,
    :func:`taichi_cov.files.guards.memory_limit`: ``--max-memory`` or the available memory, halved), from
    their headers alone; raises :class:`NpzHeaderError` naming the file and the member (issues 24, 31)."""
    try:
        headers = member_headers(path)
        for name, h in headers.items():
            check_real(h, name)
    except NpzHeaderError as exc:
        raise NpzHeaderError(f"{path}: {exc}") from None
    if max_bytes is None:
        max_bytes = memory_limit() / 2
        what = f"half of {limit_words()}"
    else:
        what = f"{int(max_bytes)} bytes"
    total = sum(h.nbytes for h in headers.values())
    if not total <= max_bytes:
        raise NpzHeaderError(f"{path}: its arrays would take {total} bytes (from their headers; not read), "
                             f"above {what}")
    return headers
