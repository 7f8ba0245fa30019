"""Checkpoints that cannot execute code: arrays in one ``.npz``, everything else as JSON.

A checkpoint holds a *state tree*: dicts, lists and tuples whose leaves are NumPy arrays (numeric
or bool, any shape), NumPy scalars, Python ints / floats / bools / str and None. The file is an
uncompressed ``.npz`` archive (read with ``allow_pickle=False``) with

* one member per array (``a0.npy``, ``a1.npy``, ...; real numbers or bool, stored uncompressed),
* ``meta.npy``: a uint8 array holding a UTF-8 JSON document: ``format``, ``version``, the
  ``scenario_digest`` it belongs to, the ``tree`` (arrays referenced by name, floats as their
  IEEE-754 bits so inf, nan and -0.0 come back bitwise) and ``content_sha256``, the SHA-256 over
  the tree and every array's dtype, shape and bytes,
* as the archive's comment (the file's last 64 bytes), the hex SHA-256 of every byte before it,
  so a flipped bit anywhere in the file or a truncation is detected before anything is parsed.

Objects are only decoded for a fixed allow-list of project classes and the classes of installed
controller plug-ins (found through their entry points); an object is rebuilt with
``cls.__new__`` and its attributes, or ``__setstate__`` where the class defines one. No other
class or function named in a file is ever imported. Every problem is one :class:`CheckpointError`
naming the file and what is wrong.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import struct
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import TaichiCovError

FORMAT = "taichi-cov-checkpoint"
VERSION = 2  #: 1 was the pickle format of taichi-cov <= 0.1 (refused: it can run code)
_HASH_LEN = 64  # hex characters of a SHA-256
_ARRAY_KINDS = "biuf"  # bool, signed, unsigned, float (no complex: issue 24, a decoded value is real)
#: project classes whose instances may appear in a state (until the structure-of-arrays state lands)
PROJECT_TYPES = (
    "taichi_cov.files.results:TimeSeries",
    "taichi_cov.protocol.deployment:Sortie",
    "taichi_cov.protocol.battery:Battery",
    "taichi_cov.protocol.battery:LipoCurve",
    "taichi_cov.protocol.battery:TraceCurve",
    "taichi_cov.protocol.automaton:Guards",
    "taichi_cov.protocol.automaton:Watchdog",
    "taichi_cov.model.modes:Mode",
    "taichi_cov.scenario.schema:AgentSpec",
)


class CheckpointError(TaichiCovError):
    """A checkpoint file that cannot be used: damaged, foreign, of another scenario or version."""


# ----------------------------------------------------------------------------- scenario digest

class ScenarioDigest(str):
    """The hex digest (a str, compared as one) with ``files``: {field: {"path", "sha256"}} of the named files."""

    files: dict

    def __new__(cls, digest: str, files: dict) -> "ScenarioDigest":
        obj = super().__new__(cls, digest)
        obj.files = files
        return obj


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes, read in 1 MiB blocks; "missing" when it cannot be read."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return "missing"
    return h.hexdigest()


def scenario_digest(scenario) -> ScenarioDigest:
    """SHA-256 (hex) of the resolved scenario's canonical TOML, ``t_final`` excepted, and of the content of
    every file it names (:func:`taichi_cov.scenario.named_files`: mesh, decay map, battery trace).

    ``t_final`` is left out because ``resume --t-final`` may extend a run; every other field
    (grid, domain, agents, seed, settings, ...) and every named file's bytes must match for a
    checkpoint to be restored (a mesh or trace replaced between run and resume is refused, named).
    """
    from ..scenario import named_files, to_toml

    h = hashlib.sha256(to_toml(dataclasses.replace(scenario, t_final=1.0)).encode("utf-8"))
    files = {}
    for field, path in named_files(scenario):
        sha = file_sha256(path)
        files[field] = {"path": str(path), "sha256": sha}
        h.update(f"\0{field}\0{sha}".encode("utf-8"))
    return ScenarioDigest(h.hexdigest(), files)


def _changed_file(recorded: Any, digest: str) -> str | None:
    """Which named file differs between a checkpoint's record and ``digest`` (None: not a file)."""
    now = getattr(digest, "files", None)
    if not isinstance(recorded, dict) or not isinstance(now, dict):
        return None
    for field, cur in now.items():
        old = recorded.get(field)
        if isinstance(old, dict) and old.get("sha256") != cur["sha256"]:
            return (f"the file {cur['path']} ({field}) changed since the checkpoint was written "
                    f"(SHA-256 {str(old.get('sha256'))[:12]}... then, {cur['sha256'][:12]}... now)")
    return None


# ----------------------------------------------------------------------------- type allow-list

def _qualname(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _resolve(name: str, plugin_types: dict[str, type]) -> type | None:
    """The class named ``module:qualname`` if it is allowed, else None (never imports on a file's say)."""
    if name in PROJECT_TYPES:
        import importlib

        module, _, attr = name.partition(":")
        return getattr(importlib.import_module(module), attr)
    return plugin_types.get(name)


def _plugin_types() -> dict[str, type]:
    """Classes of the installed controller plug-ins and the other classes their modules define."""
    import inspect
    import sys

    from ..control.registry import _eps

    out: dict[str, type] = {}
    for ep in _eps().values():
        try:
            cls = ep.load()
        except Exception:  # noqa: BLE001 - a broken plug-in is reported where it is used, not here
            continue
        mod = sys.modules.get(getattr(cls, "__module__", ""))
        members = inspect.getmembers(mod, inspect.isclass) if mod is not None else []
        for _, c in members + [("", cls)]:
            if isinstance(c, type) and c.__module__ == cls.__module__:
                out[_qualname(c)] = c
    return out


# ----------------------------------------------------------------------------- encoding

#: the plug-in classes the encoder last found through the entry points: scanning them costs tens of ms, more than
#: the rest of a checkpoint (issue 33); a class not in it is looked up again, so the answer is the scan's
_encoder_plugins: dict[str, type] = {}


class _Encoder:
    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}

    def allowed(self, cls: type) -> bool:
        global _encoder_plugins
        name = _qualname(cls)
        if name in PROJECT_TYPES:
            return True
        if _encoder_plugins.get(name) is cls:
            return True
        _encoder_plugins = _plugin_types()
        return _encoder_plugins.get(name) is cls

    def array(self, a: np.ndarray, where: str) -> str:
        if a.dtype.kind not in _ARRAY_KINDS or a.dtype.fields is not None:
            raise CheckpointError(f"{where}: array of dtype {a.dtype} cannot be checkpointed "
                                  "(real-number or bool arrays only)")
        key = f"a{len(self.arrays)}"
        self.arrays[key] = a if a.flags.c_contiguous else a.copy(order="C")  # keeps 0-d arrays 0-d
        return key

    def node(self, v: Any, where: str) -> Any:
        if v is None or isinstance(v, (bool, str)):
            return v
        if isinstance(v, int) and type(v) is int:
            return v
        if type(v) is float:
            return {"__float__": struct.pack("<d", v).hex()}
        if isinstance(v, np.ndarray):
            return {"__array__": self.array(v, where)}
        if isinstance(v, np.generic):
            return {"__scalar__": self.array(np.asarray(v), where)}
        if type(v) is list:
            return [self.node(x, f"{where}[{k}]") for k, x in enumerate(v)]
        if type(v) is tuple:
            return {"__tuple__": [self.node(x, f"{where}[{k}]") for k, x in enumerate(v)]}
        if type(v) is dict:
            return {"__dict__": [[self.node(k, f"{where} key {k!r}"), self.node(x, f"{where}[{k!r}]")]
                                 for k, x in v.items()]}
        cls = type(v)
        if isinstance(v, int) and self.allowed(cls):  # an IntEnum such as Mode
            return {"__int__": _qualname(cls), "value": int(v)}
        if self.allowed(cls):
            if hasattr(cls, "__getstate__") and cls.__getstate__ is not object.__getstate__:
                state = v.__getstate__()
            elif dataclasses.is_dataclass(v):
                state = {f.name: getattr(v, f.name) for f in dataclasses.fields(v)}
            else:
                state = dict(getattr(v, "__dict__", {}))
                for klass in cls.__mro__:
                    for slot in getattr(klass, "__slots__", ()):
                        if hasattr(v, slot):
                            state[slot] = getattr(v, slot)
            return {"__object__": _qualname(cls), "state": self.node(state, f"{where}.")}
        raise CheckpointError(f"{where}: a {_qualname(cls)} cannot be checkpointed (allowed: arrays, numbers, "
                              "str, None, lists, tuples, dicts and the classes listed in taichi_cov.files.checkpoint)")


def _content_hash(tree: Any, arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256(json.dumps(tree, sort_keys=True, allow_nan=False).encode("utf-8"))
    for key in sorted(arrays, key=lambda k: int(k[1:])):
        a = arrays[key]
        h.update(f"{key}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes() if not a.flags.c_contiguous or a.ndim == 0 else a.reshape(-1).view(np.uint8))  # no copy
    return h.hexdigest()


def encode_checkpoint(state: Any, scenario_digest: str) -> bytes:
    """The bytes of a checkpoint of ``state`` (see the module docstring)."""
    enc = _Encoder()
    tree = enc.node(state, "state")
    meta = {"format": FORMAT, "version": VERSION, "scenario_digest": str(scenario_digest), "tree": tree,
            "files": getattr(scenario_digest, "files", {}),
            "arrays": sorted(enc.arrays, key=lambda k: int(k[1:])),
            "content_sha256": _content_hash(tree, enc.arrays)}
    meta_bytes = np.frombuffer(json.dumps(meta, allow_nan=False).encode("utf-8"), dtype=np.uint8)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for key, arr in list(enc.arrays.items()) + [("meta", meta_bytes)]:
            with zf.open(f"{key}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, arr, allow_pickle=False)
        zf.comment = b"0" * _HASH_LEN
    with buf.getbuffer() as view:  # hashed in place: one copy of the archive, the one returned (issue 33)
        size = len(view)
        with view[: size - _HASH_LEN] as body:
            digest = hashlib.sha256(body).hexdigest().encode("ascii")
    buf.seek(size - _HASH_LEN)
    buf.write(digest)
    return buf.getvalue()


def write_checkpoint(path: str | Path, state: Any, scenario_digest: str, before_rename=None) -> Path:
    """Write ``state`` to ``path`` atomically (temp file, fsync, rename); ``before_rename()`` runs just before
    the rename (:func:`taichi_cov.files.results.atomic_write_bytes`)."""
    from .results import atomic_write_bytes

    path = Path(path)
    atomic_write_bytes(path, encode_checkpoint(state, scenario_digest), before_rename)
    return path


# ----------------------------------------------------------------------------- decoding

class _Decoder:
    def __init__(self, src: str, arrays: dict[str, np.ndarray]) -> None:
        self.src = src
        self.arrays = arrays
        self._plugins: dict[str, type] | None = None

    def bad(self, what: str) -> CheckpointError:
        return CheckpointError(f"{self.src}: damaged checkpoint: {what}")

    def cls(self, name: Any) -> type:
        if not isinstance(name, str):
            raise self.bad(f"class name {name!r} is not a string")
        if name not in PROJECT_TYPES and self._plugins is None:
            self._plugins = _plugin_types()
        cls = _resolve(name, self._plugins or {})
        if cls is None:
            raise CheckpointError(f"{self.src}: names class {name!r}, which is neither a taichi-cov state class "
                                  "nor an installed controller plug-in's; refused")
        return cls

    def array(self, key: Any) -> np.ndarray:
        if not isinstance(key, str) or key not in self.arrays:
            raise self.bad(f"refers to a missing array {key!r}")
        return self.arrays[key]

    def node(self, v: Any) -> Any:
        if v is None or isinstance(v, (bool, str, int)):
            return v
        if isinstance(v, list):
            return [self.node(x) for x in v]
        if not isinstance(v, dict) or len(v) not in (1, 2):
            raise self.bad(f"unexpected node {str(v)[:60]!r}")
        if "__float__" in v:
            bits = v["__float__"]
            if not isinstance(bits, str) or len(bits) != 16:
                raise self.bad(f"float bits {bits!r}")
            return struct.unpack("<d", bytes.fromhex(bits))[0]
        if "__array__" in v:
            return self.array(v["__array__"])
        if "__scalar__" in v:
            return self.array(v["__scalar__"])[()]
        if "__tuple__" in v:
            return tuple(self.node(x) for x in self._list(v["__tuple__"]))
        if "__dict__" in v:
            out = {}
            for pair in self._list(v["__dict__"]):
                if not isinstance(pair, list) or len(pair) != 2:
                    raise self.bad("a dict entry is not a [key, value] pair")
                key = self.node(pair[0])
                try:
                    out[key] = self.node(pair[1])
                except TypeError:
                    raise self.bad(f"unhashable dict key {key!r}") from None
            return out
        if "__int__" in v:
            cls = self.cls(v["__int__"])
            if not (issubclass(cls, int) and isinstance(v.get("value"), int)):
                raise self.bad(f"{v['__int__']} is not an integer type")
            return cls(v["value"])
        if "__object__" in v:
            cls = self.cls(v["__object__"])
            state = self.node(v.get("state"))
            if not isinstance(state, dict):
                raise self.bad(f"state of a {v['__object__']} is not a dict")
            return self.rebuild(cls, v["__object__"], state)
        raise self.bad(f"unknown node {str(v)[:60]!r}")

    def rebuild(self, cls: type, name: str, state: dict) -> Any:
        """An allowed object from its attributes, validated as its constructor would (issue 24).

        A dataclass must carry exactly its fields, and its ``__post_init__`` (where it defines one: the
        checks a scenario's values pass) runs on the rebuilt object; a class with ``__setstate__`` checks
        its state there (MPCTracker re-validates its settings, solver options included)."""
        obj = cls.__new__(cls)
        try:
            if hasattr(cls, "__setstate__") and getattr(cls, "__setstate__") is not getattr(object, "__setstate__", None):
                obj.__setstate__(state)
                return obj
            if dataclasses.is_dataclass(cls):
                names = {f.name for f in dataclasses.fields(cls)}
                if set(state) != names:
                    raise ValueError(f"attributes {sorted(map(str, set(state) ^ names))} do not match its fields")
            for k, x in state.items():
                object.__setattr__(obj, k, x)
            post = getattr(cls, "__post_init__", None)
            if dataclasses.is_dataclass(cls) and post is not None:
                post(obj)
        except (ValueError, TypeError, AttributeError, KeyError) as exc:  # SettingsError is a ValueError
            raise CheckpointError(f"{self.src}: refused: its {name} fails validation: {exc}") from None
        return obj

    def _list(self, v: Any) -> list:
        if not isinstance(v, list):
            raise self.bad(f"expected a list, found {str(v)[:60]!r}")
        return v


def _describe_foreign(data: bytes) -> str:
    if data[:1] == b"\x80" or data[:1] in (b"(", b"]", b"}"):
        return ("is a pickle file (the old checkpoint.pkl format, which can run code when loaded; refused). "
                "Restart the run, or resume it with the taichi-cov version that wrote it")
    return "is not a taichi-cov checkpoint (not an .npz archive)"


def decode_checkpoint(data: bytes, scenario_digest: str | None, source: str = "<bytes>") -> Any:
    """The state tree in checkpoint bytes; ``scenario_digest`` None skips the scenario check."""
    src = source
    if not data:
        raise CheckpointError(f"{src}: empty file (not a checkpoint)")
    if data[:4] != b"PK\x03\x04":
        raise CheckpointError(f"{src}: {_describe_foreign(data)}")
    if len(data) < 22 + _HASH_LEN:
        raise CheckpointError(f"{src}: damaged checkpoint: truncated ({len(data)} bytes)")
    body, tail = data[:-_HASH_LEN], data[-_HASH_LEN:]
    if hashlib.sha256(body).hexdigest().encode("ascii") != tail:
        raise CheckpointError(f"{src}: damaged checkpoint: the SHA-256 over its bytes does not match "
                              "(truncated, or altered after it was written)")
    try:
        _check_members(data, src)  # from the zip directory and the .npy headers, before any array is read
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            members = {name: npz[name] for name in npz.files}
        meta_arr = members.pop("meta")
        meta = json.loads(meta_arr.tobytes().decode("utf-8"))
    except CheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001 - anything a malformed archive raises is one error
        raise CheckpointError(f"{src}: damaged checkpoint: {type(exc).__name__}: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{src}: is not a taichi-cov checkpoint (format {str(meta)[:40]!r})"
                              if not isinstance(meta, dict) else
                              f"{src}: is not a taichi-cov checkpoint (format {meta.get('format')!r})")
    if meta.get("version") != VERSION:
        raise CheckpointError(f"{src}: checkpoint format version {meta.get('version')!r}; this taichi-cov reads "
                              f"version {VERSION} only (written by another taichi-cov version)")
    if scenario_digest is not None and meta.get("scenario_digest") != scenario_digest:
        changed = _changed_file(meta.get("files"), scenario_digest)
        if changed:
            raise CheckpointError(f"{src}: {changed}; refused (restart the run, or put the original file back)")
        raise CheckpointError(f"{src}: belongs to another scenario or grid (scenario digest "
                              f"{str(meta.get('scenario_digest'))[:12]}... is not {scenario_digest[:12]}...); refused")
    try:  # from here on only a crafted file (the whole-file hash matched) can be wrong: one error for anything
        names = meta.get("arrays")
        if not isinstance(names, list) or sorted(map(str, names)) != sorted(members) or \
                not all(isinstance(k, str) and k[:1] == "a" and k[1:].isdigit() for k in members):
            raise CheckpointError(f"{src}: damaged checkpoint: its array list does not match the archive")
        if meta.get("content_sha256") != _content_hash(meta.get("tree"), members):
            raise CheckpointError(f"{src}: damaged checkpoint: the content SHA-256 does not match")
        state = _Decoder(src, members).node(meta.get("tree"))
        _check_values(state, src)
        return state
    except CheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever a crafted tree makes the decoder raise
        raise CheckpointError(f"{src}: damaged checkpoint: {type(exc).__name__}: {exc}") from None


def _check_members(data: bytes, src: str) -> None:
    """Every member stored uncompressed (as written) and a real-number array by its header (issue 24): a
    crafted member cannot inflate, and no complex, structured or object array is ever read."""
    from .npz_headers import NpzHeaderError, _header, check_real

    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        for info in zf.infolist():
            if info.compress_type != zipfile.ZIP_STORED:
                raise CheckpointError(f"{src}: refused: member {info.filename!r} is compressed (checkpoints are "
                                      "written uncompressed; a compressed member could inflate without bound)")
            if not info.filename.endswith(".npy"):
                raise CheckpointError(f"{src}: damaged checkpoint: member {info.filename!r} is not an array")
            with zf.open(info) as fh:
                try:
                    check_real(_header(fh, info.filename[:-4]), info.filename[:-4])
                except NpzHeaderError as exc:
                    raise CheckpointError(f"{src}: refused: {exc}") from None


#: state keys whose arrays (at any depth) are coverage levels or times: finite and >= 0 (eq. 6: Q >= 0)
NONNEGATIVE_STATE = ("Q", "Q_raw", "time")


def _check_values(state: Any, src: str) -> None:
    """The decoded values the model constrains: real, finite, >= 0 (naming the file and the entry)."""
    if not isinstance(state, dict):
        return

    def walk(v: Any, where: str) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                walk(x, f"{where}[{k!r}]")
        elif isinstance(v, (list, tuple)):
            for k, x in enumerate(v):
                walk(x, f"{where}[{k}]")
        elif isinstance(v, (np.ndarray, np.generic, float, int)) and not isinstance(v, bool):
            a = np.asarray(v)
            if a.dtype.kind not in "iuf":
                raise CheckpointError(f"{src}: refused: {where} has dtype {a.dtype} (must be real numbers)")
            if a.size and not (np.all(np.isfinite(a)) and np.all(a >= 0)):
                bad = "NaN" if np.isnan(a).any() else ("inf" if np.isinf(a).any() else "negative values")
                raise CheckpointError(f"{src}: refused: {where} holds {bad} (must be finite and >= 0)")

    for key in NONNEGATIVE_STATE:
        if key in state:
            walk(state[key], f"state[{key!r}]")


def read_checkpoint(path: str | Path, scenario_digest: str | None) -> Any:
    """The state tree in the checkpoint at ``path``, checked against ``scenario_digest``."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read the checkpoint: {exc.strerror or exc}") from None
    return decode_checkpoint(data, scenario_digest, str(path))


# ----------------------------------------------------------------------------- the coverage field's storage

def check_field_format(state: Any, source: str | Path) -> None:
    """Refuse a state whose coverage field is not stored by block (``state["field"]``: block coordinates and
    payload): a checkpoint of the previous format held Q dense over the grid's bounding box."""
    if isinstance(state, dict) and "field" not in state and ("Q" in state or "Q_raw" in state):
        raise CheckpointError(f"{source}: a checkpoint of the previous format (Q dense over the bounding box, "
                              "taichi-cov before block fields); refused. Resume it with the taichi-cov version that "
                              "wrote it, or start the run again")
    if isinstance(state, dict) and "series" in state and "grown" not in state:
        raise CheckpointError(f"{source}: a checkpoint of the previous format (the time series and events inside it, "
                              "taichi-cov before their log beside it, deviation 100); refused. Resume it with the "
                              "taichi-cov version that wrote it, or start the run again")


def leaves_not_encodable(state: Any) -> list[str]:
    """Paths of the leaves of ``state`` that :func:`write_checkpoint` would refuse (a diagnostic)."""
    out: list[str] = []
    enc = _Encoder()

    def walk(v: Any, where: str) -> None:
        try:
            enc.node(v, where)
        except CheckpointError as exc:
            if isinstance(v, (list, tuple)):
                for k, x in enumerate(v):
                    walk(x, f"{where}[{k}]")
            elif type(v) is dict:
                for k, x in v.items():
                    walk(x, f"{where}[{k!r}]")
            else:
                out.append(str(exc))

    walk(state, "state")
    return out
