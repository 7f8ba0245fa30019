"""Run results: the time series, the summary, writing a results folder and the one reader of it (I/O only).

Writing: :class:`RunResult` ``.save`` writes the data files; figures are :func:`taichi_cov.pictures.plots.plot_run`'s.
Reading: :class:`RunData` is what figures, exports and reports read a results folder through.
Files are written with :func:`atomic_write_bytes` under one permission policy (see there).

One module (over 500 lines) because writer and reader of one folder format belong together: a change of
a file's layout is made, and tested, in both at once.
"""
from __future__ import annotations

import csv
import io
import math
import json
import os
import re
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from geometry.grid import Grid

from .npz_headers import NpzHeaderError, check_archive
from ..protocol.automaton import MODE_NAMES
from ..errors import TaichiCovError


@dataclass
class TimeSeries:
    """Logged samples: global figures plus per-agent pose, mode and voltage."""

    n_agents: int
    t: list = field(default_factory=list)
    E: list = field(default_factory=list)
    covered_fraction: list = field(default_factory=list)
    error_reduction: list = field(default_factory=list)
    pos: list = field(default_factory=list)
    yaw: list = field(default_factory=list)
    mode: list = field(default_factory=list)
    voltage: list = field(default_factory=list)
    sensed_fraction: list = field(default_factory=list)  #: volume fraction with Q > 0
    #: further columns by name, one float per sample (a decaying run's persistent metrics), written after the
    #: per-agent columns; empty otherwise
    extra: dict = field(default_factory=dict)

    def append(self, t, E, cf, er, pos, yaw, mode, voltage, sf=math.nan) -> None:
        self.t.append(float(t))
        self.E.append(float(E))
        self.covered_fraction.append(float(cf))
        self.error_reduction.append(float(er))
        self.pos.append(np.array(pos, dtype=np.float64))
        self.yaw.append(np.array(yaw, dtype=np.float64))
        self.mode.append(np.array(mode, dtype=np.int64))
        self.voltage.append(np.array(voltage, dtype=np.float64))
        self.sensed_fraction.append(float(sf))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"t": np.asarray(self.t), "E": np.asarray(self.E),
                "covered_fraction": np.asarray(self.covered_fraction),
                "error_reduction": np.asarray(self.error_reduction),
                "sensed_fraction": np.asarray(self.sensed_fraction, dtype=np.float64),
                "pos": np.asarray(self.pos).reshape(-1, self.n_agents, 3),
                "yaw": np.asarray(self.yaw).reshape(-1, self.n_agents),
                "mode": np.asarray(self.mode).reshape(-1, self.n_agents),
                "voltage": np.asarray(self.voltage).reshape(-1, self.n_agents)}


#: blocks of Q converted and compressed at a time when coverage.npz is written (8 MiB of float64 Q of 8³ blocks)
STREAM_BLOCKS = 2048


@dataclass(frozen=True)
class CoverageBlocks:
    """Q by block, as ``coverage.npz`` holds it: the domain's ``block``³ blocks of the grid's box.

    Block n has block coordinates ``coords[n]`` (its voxels start at ``coords[n] * block``); ``q[n]`` and
    ``mask[n]`` are its Q and its domain voxels as dense ``block``³ arrays (z fastest). Voxels of a block
    past the box's edge are outside the domain.
    """

    coords: np.ndarray  #: (n, 3) int32 block coordinates
    q: np.ndarray  #: (n, block, block, block) Q, 0 outside the domain
    mask: np.ndarray  #: (n, block, block, block) bool: which voxels are domain voxels
    shape: tuple  #: voxels of the grid's box along x, y, z
    block: int

    def dense(self, values: "np.ndarray | None" = None, fill=0) -> np.ndarray:
        """``values`` (default ``q``; any (n, block, block, block) array) as a dense array over the box."""
        v = self.q if values is None else np.asarray(values)
        B = self.block
        nb = [-(-n // B) for n in self.shape]
        out = np.full([n * B for n in nb], fill, dtype=v.dtype)
        out.reshape(nb[0], B, nb[1], B, nb[2], B).transpose(0, 2, 4, 1, 3, 5)[tuple(self.coords.T)] = v
        return out[: self.shape[0], : self.shape[1], : self.shape[2]]

    def plane(self, j: int, values: "np.ndarray | None" = None, fill=0) -> np.ndarray:
        """``values`` (default ``q``) on the plane of y index ``j``: (nx, nz), from the blocks that cross it."""
        v = self.q if values is None else np.asarray(values)
        B = self.block
        nb = [-(-n // B) for n in self.shape]
        out = np.full((nb[0] * B, nb[2] * B), fill, dtype=v.dtype)
        sel = self.coords[:, 1] == j // B
        c = self.coords[sel]
        out.reshape(nb[0], B, nb[2], B).transpose(0, 2, 1, 3)[c[:, 0], c[:, 2]] = v[sel][:, :, j % B, :]
        return out[: self.shape[0], : self.shape[2]]

    def voxels(self, where: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
        """The voxels where the (n, block, block, block) bool ``where`` holds, in C order of the box (as
        ``np.argwhere`` on the dense form): their (M, 3) int64 indices and their Q (M,)."""
        n, di, dj, dk = np.nonzero(where)
        idx = self.coords[n].astype(np.int64) * self.block + np.stack([di, dj, dk], axis=1)
        order = np.lexsort((idx[:, 2], idx[:, 1], idx[:, 0]))
        return idx[order], self.q[n, di, dj, dk][order]

    def write_npz(self, fh, **more: np.ndarray) -> None:
        """Write ``coverage.npz`` (the arrays of :meth:`save_arrays`, then ``more``) into the open binary file
        ``fh``, as ``np.savez_compressed`` does, byte for byte; ``block_Q`` and
        ``block_mask`` are converted and compressed :data:`STREAM_BLOCKS` blocks at a time, so no float32 copy
        of Q, no unpacked mask and no compressed file are held whole (issue 33, item 3)."""
        import zipfile

        fmt = np.lib.format
        n, step = len(self.coords), STREAM_BLOCKS
        streamed = {
            "block_Q": (np.float32, (n,) + self.mask.shape[1:], lambda a, b: self.q_chunk(a, b).astype(np.float32)),
            "block_mask": (np.uint8, (-(-self.mask.size // 8),), lambda a, b: np.packbits(self.mask[a:b].ravel())),
        }
        if self.mask.shape[1:] and int(np.prod(self.mask.shape[1:])) % 8:  # a block's bits not whole bytes: one part
            step = max(n, 1)
        plain = {"block_coords": self.coords.astype(np.int32), "shape": np.asarray(self.shape, dtype=np.int64),
                 "block": np.int64(self.block), **more}
        with zipfile.ZipFile(fh, mode="w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
            for key in ("block_coords", "block_Q", "block_mask", "shape", "block", *more):
                with zf.open(key + ".npy", "w", force_zip64=True) as out:
                    if key not in streamed:
                        fmt.write_array(out, np.asanyarray(plain[key]), allow_pickle=False)
                        continue
                    dtype, shape, part = streamed[key]
                    head = fmt.header_data_from_array_1_0(np.empty(0, dtype=dtype))
                    fmt.write_array_header_1_0(out, {**head, "shape": shape})
                    for a in range(0, n, step):
                        out.write(part(a, min(a + step, n)).tobytes())

    def q_chunk(self, a: int, b: int) -> np.ndarray:
        """Q of blocks ``a`` to ``b`` (exclusive), (b - a, block, block, block) float64: what the streamed writer
        reads, so that a subclass (:class:`StreamedBlocks`) can read it from elsewhere chunk by chunk."""
        return self.q[a:b]

    def save_arrays(self) -> dict:
        """The arrays ``coverage.npz`` holds (Q as float32, the mask bit-packed)."""
        return {"block_coords": self.coords.astype(np.int32), "block_Q": self.q.astype(np.float32),
                "block_mask": np.packbits(self.mask.ravel()), "shape": np.asarray(self.shape, dtype=np.int64),
                "block": np.int64(self.block)}

    @classmethod
    def from_npz(cls, z) -> "CoverageBlocks":
        """The blocks of an open ``coverage.npz`` of the block format."""
        coords = np.asarray(z["block_coords"], dtype=np.int32).reshape(-1, 3)
        B = int(z["block"])
        n = len(coords)
        q = np.asarray(z["block_Q"], dtype=np.float64).reshape(n, B, B, B)
        mask = np.unpackbits(np.asarray(z["block_mask"], dtype=np.uint8), count=n * B ** 3).astype(bool)
        return cls(coords, q, mask.reshape(n, B, B, B), tuple(int(v) for v in z["shape"]), B)


class StreamedBlocks(CoverageBlocks):
    """:class:`CoverageBlocks` whose Q is read on demand, ``read(a, b)`` giving blocks a to b (exclusive) as
    (b - a, block, block, block) float64: the end of a run writes coverage.npz from the live field chunk by
    chunk with no whole-domain float64 copy (issue 33, item 3; deviation 126). ``q`` reads it whole when asked
    (tests, callers that want the array), once; ``read`` may refuse (raise) once its source has moved on."""

    def __init__(self, coords: np.ndarray, mask: np.ndarray, shape: tuple, block: int,
                 read: "Callable[[int, int], np.ndarray]") -> None:
        for k, v in (("coords", coords), ("mask", mask), ("shape", shape), ("block", block), ("_read", read),
                     ("_q", None)):
            object.__setattr__(self, k, v)  # frozen like its base; _q is the whole read, once

    @property
    def q(self) -> np.ndarray:  # type: ignore[override]
        """Q of every block, read whole on first use and kept."""
        if self._q is None:
            object.__setattr__(self, "_q", np.asarray(self._read(0, len(self.coords))))
        return self._q

    def q_chunk(self, a: int, b: int) -> np.ndarray:
        """Q of blocks a to b, from the array if it was read whole, else straight from the source."""
        return self._q[a:b] if self._q is not None else self._read(a, b)


LOCK_NAME = ".taichi-cov.lock"  #: the exclusive claim on a results folder while a command writes to it
MANIFEST_NAME = ".taichi-cov-manifest.json"  #: the files a run of ours wrote into its folder
#: what taichi-cov wrote into a results folder before manifests existed (``--force`` may remove these)
KNOWN_NAMES = ("scenario.toml", "summary.json", "timeseries.csv", "coverage.npz", "slices.npz", "coverage.png",
               "distances.png", "battery_modes.png", "trajectories.png", "sensing.png", "cross_section.png",
               "trajectories.mat", "covered_points.ply", "covered_voxels.ply", "checkpoint.pkl", "checkpoint.npz", "checkpoint.log",
               "report.html", "agents.gif", "cross_section.gif", "persistent.png")
_OURS = frozenset((LOCK_NAME, MANIFEST_NAME))


class ResultsFolderError(TaichiCovError):
    """A results folder that cannot be used: held by another run, not a folder, or holding foreign files."""


def default_out_dir(name: str, root: str | Path = "runs") -> Path:
    """``runs/<safe name>``: one path component from the scenario name, always inside ``root``."""
    return Path(root) / safe_name(name)


def safe_name(name: str) -> str:
    """``name`` as a single, harmless folder name: letters, digits, ``-``, ``_``, ``.`` (never ``.`` or ``..``)."""
    chars = [c if (c.isalnum() and c.isprintable()) or c in "-_." else "_" for c in str(name)]
    out = re.sub(r"_+", "_", "".join(chars)).lstrip("._-").rstrip(". ")[:100].rstrip(".")
    return out or "unnamed"


def check_out_dir(path: str | Path, flag: str = "--out") -> Path:
    """Refuse (:class:`ResultsFolderError`) a results folder that cannot be one: a file, under a file, read-only."""
    p = Path(path)
    for parent in [p, *p.parents]:
        if parent.exists():
            if not parent.is_dir():
                raise ResultsFolderError(f"{flag} {p}: {parent} exists and is not a folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise ResultsFolderError(f"{flag} {p}: {parent} is not writable")
            break
    return p


def prepare_out_dir(path: str | Path, force: bool = False) -> Path:
    """Create the results folder; refuse a non-empty existing one unless ``force`` (nothing is deleted here)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise FileExistsError(f"--out {p}: exists and is not a directory")
    if p.is_dir() and any(e.name not in _OURS for e in p.iterdir()) and not force:
        raise FileExistsError(f"--out {p}: directory exists and is not empty (use --force to overwrite)")
    p.mkdir(parents=True, exist_ok=True)
    return p


# ----------------------------------------------------------------------------- exclusive claim

def _process_start(pid: int) -> float | None:
    """When process ``pid`` started (seconds since the epoch), or None if it does not run."""
    import psutil

    if not isinstance(pid, int) or pid <= 0:
        return None  # an impossible pid (issue 24: a lock holding pid -1 made a folder unclaimable)
    try:
        return psutil.Process(pid).create_time()
    except (psutil.NoSuchProcess, psutil.ZombieProcess, ValueError, OverflowError):
        return None
    except psutil.Error:
        return -1.0  # exists but unreadable: treat as alive


class FolderLock:
    """An exclusive claim on a results folder: ``FOLDER/.taichi-cov.lock``, created with ``O_EXCL``.

    The file holds the owner's pid, host and process start time. A lock whose process no longer
    runs on this host (or whose pid now belongs to a newer process) is stale and taken over, with
    a notice. Released (the file removed, if still ours) on :meth:`release` / leaving the ``with``.
    """

    def __init__(self, folder: str | Path, notice: Callable[[str], None] | None = None) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.notice = notice or (lambda msg: print(f"taichi-cov: {msg}", file=sys.stderr))
        self._token: str | None = None
        self._created: list[Path] = []  # folders this lock made (removed again if left empty)

    def _make_folder(self) -> None:
        missing = [d for d in [self.folder, *self.folder.parents] if not d.exists()]
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ResultsFolderError(f"{self.folder}: cannot create the folder: {exc.strerror or exc}") from None
        self._created = missing  # deepest first

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def _record(self) -> dict:
        pid = os.getpid()
        return {"pid": pid, "host": socket.gethostname(), "started": _process_start(pid),
                "token": os.urandom(8).hex(), "command": " ".join(sys.argv[:3])}

    def acquire(self) -> "FolderLock":
        check_out_dir(self.folder, "results folder")
        self._make_folder()
        rec = self._record()
        for _ in range(5):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    self._take_over_if_stale()
                except ResultsFolderError:
                    self._remove_created()
                    raise
                continue
            except OSError as exc:
                self._remove_created()
                raise ResultsFolderError(f"{self.folder}: cannot create {LOCK_NAME}: {exc.strerror or exc}") from None
            with os.fdopen(fd, "w") as fh:
                json.dump(rec, fh)
                fh.flush()
                os.fsync(fh.fileno())
            self._token = rec["token"]
            return self
        self._remove_created()
        raise ResultsFolderError(f"{self.folder}: could not claim the folder ({LOCK_NAME} keeps reappearing)")

    def _take_over_if_stale(self) -> None:
        try:
            text = self.path.read_text()
            age = time.time() - self.path.stat().st_mtime
        except FileNotFoundError:
            return  # released meanwhile: try again
        except (OSError, UnicodeDecodeError):  # unreadable (permissions, binary): no owner can be shown, stale
            text, age = "", math.inf
        try:
            rec = json.loads(text)
            pid, host, started = int(rec["pid"]), str(rec["host"]), rec.get("started")
            if pid <= 0:
                age = math.inf  # never a live process: stale at once, like an unreadable lock
                raise ValueError("impossible pid")
        except (ValueError, KeyError, TypeError, AttributeError):
            if age < 10.0:  # another process is between creating and filling it
                time.sleep(0.2)
                raise ResultsFolderError(f"{self.folder}: is being claimed by another taichi-cov command "
                                         f"({LOCK_NAME} is empty)") from None
            pid, host, started = None, socket.gethostname(), None
        if host != socket.gethostname():
            raise ResultsFolderError(f"{self.folder}: in use by taichi-cov pid {pid} on host {host} ({LOCK_NAME}); "
                                     "wait for it, or delete that file if that run is gone")
        if pid is not None:
            now = _process_start(pid)
            alive = now is not None and (started is None or now < 0 or abs(now - float(started)) < 1.0)
            if alive:
                raise ResultsFolderError(f"{self.folder}: in use by another taichi-cov command (pid {pid}, "
                                         f"{rec.get('command', '?')}); wait for it to finish or choose another --out")
        stale = self.path.with_name(f"{LOCK_NAME}.stale-{os.getpid()}")
        try:
            os.replace(self.path, stale)  # only one of several racing processes wins this rename
        except FileNotFoundError:
            return
        stale.unlink(missing_ok=True)
        self.notice(f"{self.folder}: took over a stale lock of pid {pid} (that process no longer runs)")

    def release(self) -> None:
        if self._token is None:
            return
        try:
            if json.loads(self.path.read_text()).get("token") == self._token:
                self.path.unlink()
        except (OSError, ValueError):
            pass
        self._token = None
        self._remove_created()

    def _remove_created(self) -> None:
        """Remove the folders this lock created if nothing was written into them (a refused command)."""
        for d in self._created:
            try:
                d.rmdir()  # only succeeds on an empty folder
            except OSError:
                break
        self._created = []


# ----------------------------------------------------------------------------- manifest

def read_manifest(folder: str | Path) -> list[str] | None:
    """The file names the manifest of ``folder`` lists (None without a readable manifest)."""
    p = Path(folder) / MANIFEST_NAME
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    files = doc.get("files") if isinstance(doc, dict) else None
    if not isinstance(files, list):
        return None
    return [f for f in files if isinstance(f, str)]


def record_files(folder: str | Path, paths) -> None:
    """Add ``paths`` (inside ``folder``) to its manifest, written atomically."""
    folder = Path(folder)
    names = read_manifest(folder) or []
    root = folder.resolve()
    for p in paths:
        p = Path(p)
        if p.resolve().parent != root:
            continue  # outside the folder (e.g. animate --out elsewhere): not ours to list
        if p.name not in names and p.name not in _OURS:
            names.append(p.name)
    doc = {"tool": "taichi-cov", "files": names}
    atomic_write_bytes(folder / MANIFEST_NAME, (json.dumps(doc, indent=1) + "\n").encode())


def _plain_name(name: str) -> bool:
    """One path component: no separator, not ``.`` / ``..``, no NUL."""
    return bool(name) and name not in (".", "..") and not any(c in name for c in "/\\\0")


#: atomic_write_bytes's temp files: ``.<name>.<mkstemp characters>.tmp``; stale lock renames: ``<lock>.stale-<pid>``
_TMP_NAME = re.compile(r"^\.(?P<name>.+)\.[A-Za-z0-9_]+\.tmp$")
_STALE_NAME = re.compile(r"^" + re.escape(LOCK_NAME) + r"\.stale-[0-9]+$")


def written_by_us(name: str) -> bool:
    """Whether ``name`` is one taichi-cov writes into a results folder (so a manifest entry may be deleted):
    the known result files and GIFs (``animate --out``); never the lock or the manifest (issue 24)."""
    if not _plain_name(name) or name in _OURS or name.startswith(LOCK_NAME):
        return False
    return name in KNOWN_NAMES or (name.endswith(".gif") and not name.startswith("."))


#: the field files of a big domain's checkpoint (:mod:`.field_chain`, deviation 117)
_FIELD_NAME = re.compile(r"^checkpoint\.field-[0-9]{1,12}\.npz$")


def _ours_by_pattern(name: str) -> bool:
    """Leftovers of our own writers: temp files of the names we write, stale lock renames, checkpoint field files."""
    if _FIELD_NAME.match(name):
        return True
    m = _TMP_NAME.match(name)
    if m:
        return written_by_us(m.group("name")) or m.group("name") == MANIFEST_NAME
    return bool(_STALE_NAME.match(name))


def remove_previous_run(folder: str | Path, flag: str = "--force") -> list[Path]:
    """Delete the files an earlier run of ours wrote into ``folder`` (its manifest, else the known names).

    A user's other files are never touched; a folder without a manifest that holds files we did not
    write is refused. Returns the deleted paths.
    """
    folder = Path(folder)
    listed = read_manifest(folder)
    entries = [e for e in folder.iterdir() if e.name not in _OURS]
    ours = {n for n in set(KNOWN_NAMES) | set(listed or []) if written_by_us(n)}  # a manifest names only ours
    foreign = [e.name for e in entries if e.name not in ours and not _ours_by_pattern(e.name)]
    if listed is None and foreign:
        shown = ", ".join(sorted(foreign)[:5]) + (", ..." if len(foreign) > 5 else "")
        raise ResultsFolderError(f"{flag}: {folder} holds files taichi-cov did not write ({shown}) and no "
                                 f"{MANIFEST_NAME}; refusing to delete anything there: choose another --out")
    removed = []
    for name in sorted(ours):  # written_by_us: plain names only, so a manifest never sends us outside the folder
        p = folder / name
        if p.is_symlink() or p.is_file():
            p.unlink()
            removed.append(p)
    for e in entries:
        if _ours_by_pattern(e.name) and e.is_file():
            e.unlink()
            removed.append(e)
    (folder / MANIFEST_NAME).unlink(missing_ok=True)
    return removed


#: ``TAICHI_COV_KILL_AT=<point>[#<n>]``: SIGKILL this process the n-th time (default the first) it reaches
#: ``point`` — ``log-appended`` (a checkpoint's log chunk is on disk, the checkpoint not yet; deviation 100),
#: ``before-rename:<file name>`` / ``renamed:<file name>`` (:func:`atomic_write_bytes`: the temp file is written,
#: not yet renamed / renamed): fault injection for the tests that kill a run at chosen moments
KILL_ENV = "TAICHI_COV_KILL_AT"
_reached: dict[str, int] = {}


def kill_point(point: str) -> None:
    """SIGKILL this process here when :data:`KILL_ENV` names ``point`` (fault injection for tests)."""
    want = os.environ.get(KILL_ENV)
    if not want:
        return
    name, _, nth = want.partition("#")
    if name != point:
        return
    _reached[point] = _reached.get(point, 0) + 1
    if _reached[point] >= int(nth or 1):
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def atomic_write_bytes(path: str | Path, data: bytes, before_rename: Callable[[], None] | None = None) -> None:
    """Write to a temp file in the same folder, fsync, rename: never a half-written file. ``before_rename()``
    runs between the fsync and the rename (a checkpoint waits there for the files it names: deviation 119).

    Permission policy (every file taichi-cov writes): ``0o666`` less the process umask, as
    ``open()`` would create it — results are for sharing, and a user's umask (e.g. 077) is obeyed.
    """
    atomic_write_with(path, lambda fh: fh.write(data), before_rename)


def atomic_write_with(path: str | Path, fill: Callable, before_rename: Callable[[], None] | None = None) -> None:
    """:func:`atomic_write_bytes` of what ``fill(fh)`` writes into the open temp file (a writer that streams a
    big file by parts, never holding all of it: ``coverage.npz``, issue 33)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fill(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600
        if before_rename is not None:
            before_rename()
        kill_point(f"before-rename:{path.name}")
        os.replace(tmp, path)
        kill_point(f"renamed:{path.name}")
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _umask() -> int:
    """The process umask (read without changing it where Linux allows; else set and restored at once)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


@dataclass
class RunResult:
    """What ``Simulation.run`` returns: summary, series, final field (by block) and grid."""

    scenario: object
    summary: dict
    series: TimeSeries
    blocks: CoverageBlocks
    grid: Grid
    snapshots: list = field(default_factory=list)  #: (t, Q on the plane y index ``slice_index``)
    slice_index: int = 0

    @property
    def coverage(self) -> np.ndarray:
        """The final Q as a dense array over the grid's box (0 outside the domain)."""
        return self.blocks.dense()

    def save(self, out_dir: str | Path, force: bool = False) -> Path:
        """Write scenario.toml, summary.json, timeseries.csv, coverage.npz (and slices.npz); figures: ``plot_run``."""
        from ..scenario import to_toml

        out = prepare_out_dir(out_dir, force)
        written = [out / "scenario.toml", out / "summary.json", out / "timeseries.csv", out / "coverage.npz"]
        record_files(out, written + ([out / "slices.npz"] if self.snapshots else []))  # listed before written
        atomic_write_bytes(out / "scenario.toml", to_toml(self.scenario).encode())
        self._write_csv(out / "timeseries.csv")
        import io

        atomic_write_with(out / "coverage.npz",  # by block, straight into the file (issue 33, item 3)
                          lambda fh: self.blocks.write_npz(fh, origin=self.grid.origin, spacing=self.grid.spacing))
        if self.snapshots:
            buf = io.BytesIO()
            np.savez_compressed(buf, t=np.array([t for t, _ in self.snapshots]),
                                Q=np.stack([q for _, q in self.snapshots]), j=self.slice_index,
                                y=self.grid.origin[1] + (self.slice_index + 0.5) * self.grid.spacing[1],
                                origin=self.grid.origin, spacing=self.grid.spacing,
                                mask=self.grid.mask[:, self.slice_index, :])
            atomic_write_bytes(out / "slices.npz", buf.getvalue())
        # last (deviation 100): a complete summary.json says every other file is written, so a run killed while
        # writing them is resumed from its checkpoint, not taken for finished
        atomic_write_bytes(out / "summary.json", (json.dumps(self.summary, indent=2) + "\n").encode())
        return out

    def _write_csv(self, path: Path) -> None:
        a = self.series.arrays()
        n = self.series.n_agents
        header = ["t", "E", "covered_fraction", "error_reduction", "sensed_fraction"]
        for i in range(n):
            header += [f"x{i}", f"y{i}", f"z{i}", f"psi{i}", f"mode{i}", f"voltage{i}"]
        extra = getattr(self.series, "extra", None) or {}
        header += list(extra)
        import io

        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(header)
        for k in range(len(a["t"])):
            row = [f"{a['t'][k]:.6g}", f"{a['E'][k]:.9g}", f"{a['covered_fraction'][k]:.6f}",
                   f"{a['error_reduction'][k]:.6f}", f"{a['sensed_fraction'][k]:.6f}"]
            for i in range(n):
                x, y, z = a["pos"][k, i]
                v = a["voltage"][k, i]
                row += [f"{x:.5f}", f"{y:.5f}", f"{z:.5f}", f"{a['yaw'][k, i]:.5f}", MODE_NAMES[int(a["mode"][k, i])],
                        "" if np.isnan(v) else f"{v:.4f}"]
            row += [f"{extra[key][k]:.9g}" for key in extra]
            w.writerow(row)
        atomic_write_bytes(path, buf.getvalue().encode())


def load_timeseries(path: str | Path) -> dict[str, np.ndarray]:
    """Read a timeseries.csv back into arrays (modes as names); a file that is not one taichi-cov wrote is a
    ResultsFolderError naming the file, the row and the column (issue 31)."""
    from .guards import read_text

    src = Path(path)

    def bad(what: str) -> ResultsFolderError:
        return ResultsFolderError(f"{src}: {what}; not a timeseries.csv taichi-cov wrote (run the scenario again "
                                  "to rewrite it)")

    try:
        rows = list(csv.reader(io.StringIO(read_text(src, "timeseries.csv"), newline="")))
    except UnicodeDecodeError:
        raise bad("is not UTF-8 text") from None
    except csv.Error as exc:
        raise bad(f"is not CSV ({exc})") from None
    if not rows or not rows[0] or rows[0][0] != "t":
        raise bad("no header row starting with the column t")
    header, body = rows[0], rows[1:]
    for k, r in enumerate(body):
        if len(r) != len(header):
            raise bad(f"row {k + 2} has {len(r)} fields for {len(header)} columns")
    cols = {h: [r[k] for r in body] for k, h in enumerate(header)}
    out: dict[str, np.ndarray] = {}
    for h, vals in cols.items():
        if h.startswith("mode"):
            out[h] = np.asarray(vals)
        else:
            try:
                out[h] = np.asarray([float(v) if v else np.nan for v in vals])
            except ValueError:
                k = next(i for i, v in enumerate(vals) if v and not _is_float(v))
                raise bad(f"column {h!r}, row {k + 2}: {vals[k][:40]!r} is not a number") from None
    return out


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def read_scenario_toml(path: str | Path) -> dict:
    """The saved ``scenario.toml`` as a parsed table (what the figures read; not re-validated)."""
    from ..scenario import read_toml

    return read_toml(path)


def agent_params(scenario: dict, n: int) -> list[dict]:
    """Per-agent body and sensor parameters: ``[[agents]]`` entries over ``[defaults]``."""
    base = {"body_radius": 0.5, "sensing_range": 10.0, "half_angle_deg": 60.0, "mu": 100.0}
    base.update(scenario.get("defaults", {}))
    listed = scenario.get("agents", [])
    out = []
    for i in range(n):
        p = dict(base)
        if i < len(listed):
            p.update(listed[i])
        out.append(p)
    return out


def mode_codes(names: np.ndarray) -> np.ndarray:
    """Mode names (as in timeseries.csv) to integer codes 0..5 (-1 for anything unknown)."""
    codes = np.full(names.shape, -1, dtype=np.int64)
    for k, m in enumerate(MODE_NAMES):
        codes[names == m] = k
    return codes


class RunData:
    """Everything a figure, an export or a report needs from a results folder, loaded once."""

    def __init__(self, run_dir: str | Path) -> None:
        d = Path(run_dir)
        self.dir = d
        self.summary = read_summary(d / "summary.json")
        self.ts = load_timeseries(d / "timeseries.csv")
        self.scenario = read_scenario_toml(d / "scenario.toml") if (d / "scenario.toml").is_file() else {}
        self.t = np.asarray(self.ts["t"], dtype=float)
        n = 0
        while f"x{n}" in self.ts:
            n += 1
        self.n = n
        self.pos = np.stack([np.stack([self.ts[f"{c}{i}"] for c in "xyz"], axis=-1) for i in range(n)], axis=1) \
            if n else np.zeros((len(self.t), 0, 3))
        self.yaw = np.stack([self.ts[f"psi{i}"] for i in range(n)], axis=1) if n else np.zeros((len(self.t), 0))
        self.voltage = np.stack([self.ts[f"voltage{i}"] for i in range(n)], axis=1) if n else np.zeros((len(self.t), 0))
        self.mode_names = np.stack([self.ts[f"mode{i}"] for i in range(n)], axis=1) if n \
            else np.zeros((len(self.t), 0), dtype=str)
        self.mode = mode_codes(self.mode_names)
        self.airborne = self.mode_names != "GROUND"
        self.agents = agent_params(self.scenario, n)
        self.c_star = float(self.scenario.get("coverage", {}).get("c_star", 10.0))
        self.name = self.summary.get("scenario", self.scenario.get("name", d.name))
        npz = d / "coverage.npz"
        #: the final Q by block (None without coverage.npz); :attr:`Q` and :attr:`mask` are its dense form
        self.blocks: CoverageBlocks | None = None
        self._dense: dict = {}
        if npz.exists():
            self.origin, self.spacing, self.blocks, self._dense = read_coverage(npz)
        self.shape = None if self.blocks is None else self.blocks.shape

    @property
    def Q(self) -> "np.ndarray | None":
        """The final Q, dense over the grid's box (built once on first use; None without coverage.npz)."""
        if self.blocks is None:
            return None
        if "Q" not in self._dense:
            self._dense["Q"] = self.blocks.dense()
        return self._dense["Q"]

    @property
    def mask(self) -> "np.ndarray | None":
        """The domain mask, dense over the grid's box (None without coverage.npz)."""
        if self.blocks is None:
            return None
        if "mask" not in self._dense:
            self._dense["mask"] = self.blocks.dense(self.blocks.mask)
        return self._dense["mask"]

    def slices(self) -> dict[str, np.ndarray | float]:
        """``slices.npz``: ``t`` (T,), ``Q`` (T, nx, nz) on the plane y = ``y``, ``mask``, ``origin``, ``spacing``."""
        src = self.dir / "slices.npz"
        if not src.is_file():
            raise FileNotFoundError(f"{src}: no cross-section snapshots (run with time.snapshot_every > 0)")
        return read_slices(src)

    def scenario_text(self) -> str:
        """The saved ``scenario.toml`` as written, or a note that the folder has none."""
        p = self.dir / "scenario.toml"
        return p.read_text(encoding="utf-8") if p.is_file() else "(no scenario.toml)"

    def axes(self):
        """Voxel-centre coordinates along x, y, z."""
        return tuple(self.origin[k] + (np.arange(self.shape[k]) + 0.5) * self.spacing[k] for k in range(3))

    def y0_index(self) -> int:
        """Index of the voxel layer whose centres lie closest to the plane y = 0."""
        return int(np.argmin(np.abs(self.axes()[1])))


def read_summary(path: str | Path) -> dict:
    """``summary.json`` as a table; a file that is not a JSON object is a ResultsFolderError naming it."""
    from .guards import read_text

    src = Path(path)
    try:
        doc = json.loads(read_text(src, "summary.json"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResultsFolderError(f"{src}: not JSON ({' '.join(str(exc).split())[:120]}); not a summary.json "
                                 "taichi-cov wrote (run the scenario again to rewrite it)") from None
    if not isinstance(doc, dict):
        raise ResultsFolderError(f"{src}: holds a JSON {type(doc).__name__}, not an object; not a summary.json "
                                 "taichi-cov wrote")
    return doc


#: largest voxel block edge a coverage.npz may state (the field's blocks are 4 or 8 voxels on a side)
MAX_COVERAGE_BLOCK = 64


#: the most box cells a coverage.npz may describe: its voxel indices are 64-bit (deviation 114)
MAX_BOX_CELLS = 2 ** 62


def read_coverage(path: str | Path):
    """``coverage.npz`` checked from its headers before a member is inflated, then its values: ``shape`` three
    voxel counts >= 1 whose dense box fits the memory limit, ``block`` in [1, MAX_COVERAGE_BLOCK],
    ``block_coords`` (n, 3) inside the box's blocks, ``block_Q`` (n, block, block, block) and the bit-packed
    ``block_mask`` of n block³ bits; anything else a ResultsFolderError naming the file and the member.
    Returns (origin, spacing, blocks, dense)."""
    from .guards import limit_words, memory_limit

    src = Path(path)

    def bad(what: str) -> ResultsFolderError:
        return ResultsFolderError(f"{src}: {what}; not a coverage.npz taichi-cov wrote (run the scenario again to "
                                  "rewrite it)")

    try:
        h = check_archive(src)  # members real and of a size memory holds, from their headers
        need = ("origin", "spacing") + (("block_coords", "block_Q", "block_mask", "shape", "block")
                                        if "block_coords" in h else ("Q", "mask"))
        missing = [k for k in need if k not in h]
        if missing:
            raise bad(f"no {', '.join(missing)} array")
        small = {k: h[k] for k in ("origin", "spacing", "shape", "block") if k in h}
        for k, hk in small.items():
            if hk.nbytes > 64:
                raise bad(f"{k} has shape {hk.shape} (from its header; not read); expected {'()' if k == 'block' else '(3,)'}")
        with np.load(src, allow_pickle=False) as z:
            origin = np.asarray(z["origin"], dtype=float).reshape(-1)
            spacing = np.asarray(z["spacing"], dtype=float).reshape(-1)
            if origin.shape != (3,) or spacing.shape != (3,) or not (np.all(np.isfinite(origin))
                                                                     and np.all(spacing > 0) and np.all(np.isfinite(spacing))):
                raise bad("origin and spacing must be 3 finite numbers each, spacing > 0")
            if "block_coords" not in h:  # a dense coverage.npz of taichi-cov before block fields
                if len(h["Q"].shape) != 3 or h["mask"].shape != h["Q"].shape:
                    raise bad(f"Q has shape {h['Q'].shape} and mask {h['mask'].shape}; expected one 3-D shape")
                dense = {"Q": np.asarray(z["Q"], dtype=float), "mask": np.asarray(z["mask"], dtype=bool)}
                return origin, spacing, _blocks_of_dense(dense["Q"], dense["mask"]), dense
            shape, B = np.asarray(z["shape"]).reshape(-1), np.asarray(z["block"]).reshape(-1)
            if shape.shape != (3,) or shape.dtype.kind not in "iu" or not np.all(shape >= 1):
                raise bad(f"shape = {shape.tolist()}: must be three voxel counts >= 1")
            if math.prod(int(v) for v in shape) > MAX_BOX_CELLS:  # the voxel indices are 64-bit (deviation 114)
                raise bad(f"shape = {shape.tolist()}: {math.prod(int(v) for v in shape):.3g} box cells, more than "
                          f"2^62 (voxel indices are 64-bit)")
            if B.shape != (1,) or B.dtype.kind not in "iu" or not 1 <= int(B[0]) <= MAX_COVERAGE_BLOCK:
                raise bad(f"block = {B.tolist()}: must be one integer in [1, {MAX_COVERAGE_BLOCK}]")
            B = int(B[0])
            nb = [-(-int(n) // B) for n in shape]
            n = h["block_coords"].shape[0] if len(h["block_coords"].shape) == 2 else -1
            if h["block_coords"].shape != (n, 3) or not 0 <= n <= math.prod(nb):
                raise bad(f"block_coords has shape {h['block_coords'].shape} (from its header); expected (n, 3) with "
                          f"n <= {math.prod(nb)} blocks of the box")
            block_bytes = 9 * n * B ** 3  # what is read: Q as float64 and the mask, by block (never the dense box)
            if not block_bytes <= memory_limit():
                raise bad(f"{n} blocks of {B}³ voxels would take {block_bytes} bytes, above {limit_words()}")
            if h["block_Q"].shape != (n, B, B, B):
                raise bad(f"block_Q has shape {h['block_Q'].shape} (from its header; not read); expected {(n, B, B, B)}")
            if h["block_mask"].shape != (-(-n * B ** 3 // 8),):
                raise bad(f"block_mask has shape {h['block_mask'].shape} (from its header; not read); expected "
                          f"({-(-n * B ** 3 // 8)},)")
            coords = np.asarray(z["block_coords"])
            if coords.dtype.kind not in "iu" or (n and (coords.min() < 0 or np.any(coords.max(axis=0) >= nb))):
                raise bad(f"block_coords must be integers in [0, {nb}) (the box's blocks)")
            blocks = CoverageBlocks.from_npz(z)
            if not np.all(np.isfinite(blocks.q)):
                raise bad("block_Q must be finite")
            return origin, spacing, blocks, {}
    except ResultsFolderError:
        raise
    except NpzHeaderError as exc:
        raise bad(f"cannot be read ({str(exc).removeprefix(f'{src}: ')})") from None
    except (OSError, ValueError, EOFError, KeyError, TypeError) as exc:
        raise bad(f"cannot be read ({' '.join(str(exc).split())[:120]})") from None


def read_slices(path: str | Path) -> dict[str, np.ndarray | float | int]:
    """``slices.npz`` checked: ``t`` (T,), ``Q`` (T, nx, nz), ``j``, ``y``, ``mask`` (nx, nz), ``origin`` and
    ``spacing`` (3,); a damaged or malformed file is a ResultsFolderError naming the file and the array."""
    src = Path(path)

    def bad(what: str) -> ResultsFolderError:
        return ResultsFolderError(f"{src}: {what}; not a slices.npz taichi-cov wrote (run the scenario again to "
                                  "rewrite it)")

    try:
        check_archive(src)  # members real and of a size memory holds, from their headers (issue 24)
        with np.load(src, allow_pickle=False) as z:
            missing = [k for k in ("t", "Q", "j", "y", "mask", "origin", "spacing") if k not in z.files]
            if missing:
                raise bad(f"no {', '.join(missing)} array")
            raw = {k: z[k] for k in ("t", "Q", "j", "y", "mask", "origin", "spacing")}
    except ResultsFolderError:
        raise
    except NpzHeaderError as exc:  # not a zip, a member not real numbers or too big for memory: from its headers
        raise bad(f"cannot be read ({str(exc).removeprefix(f'{src}: ')})") from None
    except (OSError, ValueError, EOFError, KeyError) as exc:  # not a zip, pickled data, truncated, ...
        raise bad(f"cannot be read ({' '.join(str(exc).split())[:120]})") from None
    try:
        out = {"t": np.asarray(raw["t"], float), "Q": np.asarray(raw["Q"], float), "mask": np.asarray(raw["mask"], bool),
               "origin": np.asarray(raw["origin"], float), "spacing": np.asarray(raw["spacing"], float),
               "y": float(raw["y"]), "j": int(raw["j"])}
    except (TypeError, ValueError) as exc:
        raise bad(f"an array of the wrong type ({exc})") from None
    T = out["t"].shape[0] if out["t"].ndim == 1 else -1
    if out["t"].ndim != 1 or out["Q"].ndim != 3 or out["Q"].shape[0] != T:
        raise bad(f"Q has shape {out['Q'].shape} for t of shape {out['t'].shape}; expected (T, nx, nz) and (T,)")
    if out["mask"].shape != out["Q"].shape[1:]:
        raise bad(f"mask has shape {out['mask'].shape}; expected {out['Q'].shape[1:]} like Q's planes")
    if out["origin"].shape != (3,) or out["spacing"].shape != (3,) or not np.all(out["spacing"] > 0):
        raise bad("origin and spacing must be 3 numbers each, spacing > 0")
    if not (np.all(np.isfinite(out["t"])) and np.all(np.isfinite(out["Q"])) and math.isfinite(out["y"])):
        raise bad("t, Q and y must be finite")
    if out["j"] < 0:
        raise bad(f"j = {out['j']}: must be >= 0")
    return out


def _blocks_of_dense(Q: np.ndarray, mask: np.ndarray, block: int = 4) -> CoverageBlocks:
    """The block form of a dense Q and mask (coverage.npz files written before block fields)."""
    B = block
    nb = [-(-n // B) for n in Q.shape]
    pad = [(0, n * B - m) for n, m in zip(nb, Q.shape)]
    def tiles(a):
        return np.pad(a, pad).reshape(nb[0], B, nb[1], B, nb[2], B).transpose(0, 2, 4, 1, 3, 5)

    q, m = tiles(Q), tiles(mask)
    coords = np.argwhere(m.any(axis=(3, 4, 5))).astype(np.int32)
    sel = tuple(coords.T)
    return CoverageBlocks(coords, q[sel], m[sel], tuple(int(n) for n in Q.shape), B)
