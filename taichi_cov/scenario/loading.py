"""Reading and writing scenarios: TOML files and built-in names, ``base =`` inheritance, unknown keys
refused, named files (meshes, decay maps, battery curves) resolved against the scenario's folder, and the
resolved scenario written back as TOML.

One module (~500 lines) because reading and writing are each other's inverse: every table the parser
builds, :func:`to_toml` writes back, and a test loads what it writes.
"""
from __future__ import annotations

import difflib
import copy
import math
import tomllib
from dataclasses import fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..protocol.disturbances import SUBSECTIONS as DISTURBANCE_SECTIONS, DisturbanceSpec
from ..errors import ScenarioError
from ..files.guards import FileGuardError, read_text, regular_file  # regular file, size within the memory limit (issue 31)
from .schema import (BUILTIN_PACKAGE, MAX_MAGNITUDE, AgentSpec, AutomatonSpec, BatterySpec, DecayBox, DomainSpec,
                     GlobalSpec, Scenario, validate)
# ----------------------------------------------------------------------------- loading

_TOP_KEYS = {
    "name", "description", "seed", "protocol", "dtype",
    "domain", "grid", "time", "coverage", "controllers", "defaults", "agents",
    "battery", "automaton", "global", "settings", "disturbances",
}


def builtin_names() -> list[str]:
    """Names of the scenarios that ship inside the package."""
    root = resources.files(BUILTIN_PACKAGE)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def builtin_path(name: str) -> Path:
    return Path(str(resources.files(BUILTIN_PACKAGE).joinpath(f"{name}.toml")))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name, or a TOML file by path, and validate it.

    A file may start from another scenario with ``base = "NAME-or-path"`` (a built-in name, or a
    ``.toml`` path relative to the file): its tables are merged over the base's, key by key, and its
    arrays (``[[agents]]`` included) replace the base's; a chain of bases may not loop back.
    """
    p = Path(name_or_path)
    if p.suffix != ".toml" and str(name_or_path) in builtin_names():
        p = builtin_path(str(name_or_path))
    if p.exists() and not p.is_file():  # a FIFO, a device or a folder: said so, and never opened
        regular_file(p, "scenario file")
    if not p.is_file():
        known = ", ".join(builtin_names())
        raise ScenarioError(str(name_or_path), "scenario", str(name_or_path),
                            f"not a file and not a built-in scenario (built-ins: {known})")
    return scenario_from_dict(_parse_scenario_file(p), source=str(p), base_dir=str(p.parent))


def _parse_scenario_file(p: Path) -> dict:
    try:
        return tomllib.loads(read_text(p, "scenario file"))
    except UnicodeDecodeError:
        raise ScenarioError(str(p), "(file)", "", "is not UTF-8 text (a TOML scenario file is expected)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(p), "(file)", "", f"is not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(str(p), "(file)", "", "is nested too deeply to be a scenario") from None


#: most ``base =`` links from a scenario file to its last base (32 accepted, a 33rd refused)
MAX_BASES = 32

#: scenario fields that hold a path relative to their file (made absolute when a file is another's base)
_PATH_FIELDS = (("domain", "path"), ("coverage", "decay_map"), ("battery", "curve"))


def _string(src: str, key: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ScenarioError(src, key, value, "must be a string")
    return value


def _with_base(data: dict, src: str, base_dir: str, chain: tuple[str, ...]) -> dict:
    """``data`` merged over its ``base`` scenario (recursively), or ``data`` itself without one."""
    if not isinstance(data, dict) or "base" not in data:
        return data
    ref = data["base"]
    rule = "must be a built-in scenario name or a .toml path relative to this file"
    if not isinstance(ref, str) or not ref.strip():
        raise ScenarioError(src, "base", ref, rule)
    if not ref.endswith(".toml") and ref in builtin_names():
        bp = builtin_path(ref)
    else:
        bp = Path(ref) if Path(ref).is_absolute() else Path(base_dir) / ref
        if not bp.is_file():
            raise ScenarioError(src, "base", ref, f"{rule} (built-ins: {', '.join(builtin_names())}); "
                                f"{bp} is not a file")
    key = str(bp.resolve())
    if key in chain:
        loop = " -> ".join([*(Path(c).name for c in chain), Path(key).name])
        raise ScenarioError(src, "base", ref, f"the bases loop back ({loop}); a scenario cannot be its own base")
    if len(chain) > MAX_BASES:  # chain: the file itself, then its bases so far
        raise ScenarioError(src, "base", ref, f"more than {MAX_BASES} bases deep")
    base = _with_base(_parse_scenario_file(bp), str(bp), str(bp.parent), (*chain, key))
    base = copy.deepcopy(base)
    for table, fld in _PATH_FIELDS:  # the base's relative paths are relative to the base's own folder
        t = base.get(table)
        if isinstance(t, dict) and isinstance(t.get(fld), str) and t[fld] and t[fld] != "lipo" \
                and not Path(t[fld]).is_absolute():
            t[fld] = str((bp.parent / t[fld]).resolve())
    base.pop("name", None)  # a derived scenario is named after its own file unless it says otherwise
    own = {k: v for k, v in data.items() if k != "base"}
    return _merge(base, own)


def _merge(base: dict, over: dict) -> dict:
    """Tables merged key by key, anything else (numbers, strings, arrays) replaced; a [domain] of another
    kind replaces the base's domain whole."""
    out = dict(base)
    for k, v in over.items():
        b = out.get(k)
        if k == "domain" and isinstance(v, dict) and isinstance(b, dict) and v.get("kind", b.get("kind")) != b.get("kind"):
            out[k] = copy.deepcopy(v)
        elif isinstance(v, dict) and isinstance(b, dict):
            out[k] = _merge(b, v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def scenario_from_dict(data: dict, source: str = "<memory>", base_dir: str = ".") -> Scenario:
    """Build and validate a scenario from parsed TOML (``base = ...`` resolved against ``base_dir``)."""
    src = source
    if isinstance(data, dict) and "base" in data:
        here = Path(source)
        chain = (str(here.resolve()),) if here.is_file() else ()
        data = _with_base(data, src, base_dir, chain)
    _reject_unknown(src, "", data, _TOP_KEYS)
    domain = _section(src, "domain", _domain_table(src, data.get("domain", {})), DomainSpec,
                      vectors={"size": 3, "scale": 3, "offset": 3, "station": 3})
    grid = _table(src, "grid", data.get("grid", {}), {"spacing"})
    time = _table(src, "time", data.get("time", {}), {"dt", "t_final", "log_every", "snapshot_every"})
    cov = _table(src, "coverage", data.get("coverage", {}), {"c_star", "c1_units", "accumulation", "control_period",
                                                              "decay_rate", "decay_map", "window"})
    ctl = _table(src, "controllers", data.get("controllers", {}), {"local", "tracker", "call_time_limit"})
    for key, value in ctl.items():
        if key != "call_time_limit" and not isinstance(value, str):
            raise ScenarioError(src, f"controllers.{key}", value, "must be a string naming an installed controller")
    defaults = data.get("defaults", {})
    _reject_unknown(src, "defaults.", defaults, _agent_keys())
    raw_agents = data.get("agents", [])
    if not isinstance(raw_agents, list) or not raw_agents:
        raise ScenarioError(src, "agents", raw_agents, "must be a non-empty array of [[agents]] tables")
    agents = []
    for k, raw in enumerate(raw_agents):
        _reject_unknown(src, f"agents[{k}].", raw, _agent_keys())
        agents.append(_agent(src, f"agents[{k}]", {**defaults, **raw}))
    battery = _section(src, "battery", data.get("battery", {}), BatterySpec, vectors={"lifespans": None})
    automaton = _section(src, "automaton", data.get("automaton", {}), AutomatonSpec)
    glob = _section(src, "global", data.get("global", {}), GlobalSpec, vectors={"gamma": 4})
    disturbances = _disturbances(src, data.get("disturbances", {}))
    settings = data.get("settings", {})
    if not isinstance(settings, dict) or not all(isinstance(v, dict) for v in settings.values()):
        raise ScenarioError(src, "settings", settings, "must hold one [settings.<controller name>] table per plug-in")

    spacing = grid.get("spacing", 1.0)
    spacing_t = _vector(src, "grid.spacing", spacing, 3) if isinstance(spacing, list) else (spacing,) * 3
    sc = Scenario(
        name=_string(src, "name", data.get("name", Path(source).stem)),
        description=_string(src, "description", data.get("description", "")),
        seed=data.get("seed", 0),
        protocol=data.get("protocol", "local"),
        dtype=data.get("dtype", "f32"),
        domain=domain,
        agents=tuple(agents),
        spacing=tuple(float(_num(src, "grid.spacing", s)) for s in spacing_t),  # type: ignore[arg-type]
        dt=_num(src, "time.dt", time.get("dt", 0.1)),
        t_final=_num(src, "time.t_final", time.get("t_final", 300.0)),
        log_every=_num(src, "time.log_every", time.get("log_every", 1.0)),
        snapshot_every=_num(src, "time.snapshot_every", time.get("snapshot_every", 60.0)),
        c_star=_num(src, "coverage.c_star", cov.get("c_star", 10.0)),
        c1_units=cov.get("c1_units", "m2"),
        accumulation=cov.get("accumulation", "continuous"),
        control_period=_num(src, "coverage.control_period", cov.get("control_period", 0.1)),
        decay_rate=_num(src, "coverage.decay_rate", cov.get("decay_rate", 0.0)),
        decay_map=_decay_map(src, cov.get("decay_map", ""), base_dir),
        window=_num(src, "coverage.window", cov.get("window", 120.0)),
        local_controller=str(ctl.get("local", "gradient")),
        tracker=str(ctl.get("tracker", "lyapunov_barrier")),
        call_time_limit=(_num(src, "controllers.call_time_limit", ctl["call_time_limit"])
                         if "call_time_limit" in ctl else None),
        battery=battery,
        automaton=automaton,
        global_mode=glob,
        plugin_settings=_plugin_settings(settings, base_dir),
        disturbances=disturbances,
        source=src,
        base_dir=base_dir,
    )
    validate(sc)
    return sc


def _decay_map(src: str, value: Any, base_dir: str) -> "str | tuple[DecayBox, ...]":
    """``coverage.decay_map``: a path (relative to the scenario's folder) or an array of {lo, hi, rate} tables."""
    if isinstance(value, str):
        if not value:
            return ""
        p = Path(value)
        return str(p if p.is_absolute() else (Path(base_dir) / p).resolve())
    if not isinstance(value, list) or not value:
        raise ScenarioError(src, "coverage.decay_map", value,
                            'must be a path to an .npz file or a non-empty array of { lo = [x, y, z], hi = [x, y, z], '
                            "rate = δ } tables")
    from geometry.boxes import MAX_BOXES

    if len(value) > MAX_BOXES:  # counted before a row is read (docs/deviations.md 92)
        raise ScenarioError(src, "coverage.decay_map", f"<{len(value)} tables>", f"at most {MAX_BOXES} boxes allowed")
    boxes = []
    for k, row in enumerate(value):
        where = f"coverage.decay_map[{k}]"
        if not isinstance(row, dict):
            raise ScenarioError(src, where, row, "must be a table { lo = [x, y, z], hi = [x, y, z], rate = δ }")
        _reject_unknown(src, f"{where}.", row, {"lo", "hi", "rate"})
        for key in ("lo", "hi", "rate"):
            if key not in row:
                raise ScenarioError(src, f"{where}.{key}", None, "is required")
        boxes.append(DecayBox(_vector(src, f"{where}.lo", row["lo"], 3), _vector(src, f"{where}.hi", row["hi"], 3),
                              _num(src, f"{where}.rate", row["rate"])))
    return tuple(boxes)


def named_files(sc: Scenario) -> list[tuple[str, Path]]:
    """Every file the scenario names, as (field, absolute path): the one list the scenario digest (and so
    ``resume``) covers by content. A new file-valued field (e.g. policy weights) is added here."""
    base = Path(sc.base_dir)

    def absolute(value: str) -> Path:
        p = Path(value)
        return p if p.is_absolute() else (base / p).resolve()

    out = []
    if sc.domain.kind == "mesh" and sc.domain.path:
        out.append(("domain.path", absolute(sc.domain.path)))
    if isinstance(sc.decay_map, str) and sc.decay_map:
        out.append(("coverage.decay_map", absolute(sc.decay_map)))
    if sc.battery.curve != "lipo":
        out.append(("battery.curve", absolute(sc.battery.curve)))
    out.extend((f"settings.{name}.{key}", absolute(str(path))) for name, key, path in plugin_files(sc))
    return out


def _used_plugins(sc: Scenario) -> list[tuple[str, str]]:
    """(name, role) of every controller plug-in the scenario flies, in a fixed order (each once)."""
    used = [(a.controller or sc.local_controller, "local") for a in sc.agents]
    if sc.protocol == "hybrid":
        used += [(a.tracker or sc.tracker, "tracker") for a in sc.agents]
    return list(dict.fromkeys(used))


def plugin_files(sc: Scenario) -> list[tuple[str, str, Path]]:
    """(plug-in name, settings key, path) of the files the flown plug-ins read (deviation 86): a plug-in class
    with a ``files(settings)`` static method (``policy``: its weights, the shipped default included) names them,
    so they are named files of the scenario like a mesh (digest, resume)."""
    from ..control.registry import find
    from ..errors import PluginError

    out = []
    for name, role in _used_plugins(sc):
        try:
            cls = find(name, role)
        except PluginError:  # refused where the plug-in is built, with its own message
            continue
        files = getattr(cls, "files", None)
        if callable(files):
            for key, path in dict(files(sc.plugin_settings.get(name))).items():
                out.append((name, str(key), Path(path)))
    return out


def _plugin_settings(settings: dict, base_dir: str) -> dict:
    """``[settings.*]`` with the relative file paths a plug-in names (its ``files(settings)`` keys: ``[settings.policy]
    path``) resolved against the scenario file's folder, like a mesh's path (deviation 86), not the working directory."""
    from ..control.registry import load
    from ..errors import PluginError

    out = dict(settings)
    for name, table in settings.items():
        try:
            files = getattr(load(name), "files", None)
        except PluginError:  # refused by validate, naming it
            continue
        if not callable(files):
            continue
        table = dict(table)
        for key in files(table):
            value = table.get(key)
            if isinstance(value, str) and value and not Path(value).expanduser().is_absolute():
                table[key] = str((Path(base_dir) / value).resolve())
        out[name] = table
    return out


def decay_rates(sc: Scenario, grid) -> "np.ndarray | None":
    """The per-voxel decay rate on ``grid`` (None without a ``decay_map``): the npz's ``rate`` array, or
    ``decay_rate`` with each box's rate where a voxel centre lies in the box (later boxes win)."""
    if not sc.decay_map:
        return None
    where = "coverage.decay_map"
    if isinstance(sc.decay_map, str):
        from ..files.npz_headers import NpzHeaderError, load_checked_member

        try:  # dtype and shape from the member's header before its data is inflated (issue 24)
            rate = np.asarray(load_checked_member(sc.decay_map, "rate", shape=tuple(grid.shape)), dtype=np.float64)
        except NpzHeaderError as exc:
            raise ScenarioError(sc.source, where, sc.decay_map, f"{exc} (the grid is {tuple(grid.shape)})") from None
        except (OSError, ValueError) as exc:
            raise ScenarioError(sc.source, where, sc.decay_map, f"cannot be read as an .npz file: {exc}") from None
        if not np.all(np.isfinite(rate[grid.mask])) or np.any(rate[grid.mask] < 0):
            raise ScenarioError(sc.source, where, sc.decay_map, "'rate' must be finite and >= 0 1/s on the domain")
        return np.where(grid.mask, rate, 0.0)
    rate = np.full(grid.shape, sc.decay_rate)
    c = grid.centres()
    for b in sc.decay_map:
        inside = np.all((c >= np.asarray(b.lo)) & (c <= np.asarray(b.hi)), axis=-1)
        rate[inside] = b.rate
    return np.where(grid.mask, rate, 0.0)


def _disturbances(src: str, table: Any) -> DisturbanceSpec:
    """The ``[disturbances]`` section: one sub-table per source (battery, gust, noise, dropout, loss)."""
    _reject_unknown(src, "disturbances.", table, set(DISTURBANCE_SECTIONS))
    parts = {}
    for name, cls in DISTURBANCE_SECTIONS.items():
        if name in table:
            parts[name] = _section(src, f"disturbances.{name}", table[name], cls,
                                   vectors={"samples": None, "agents": None, "times": None})
    return DisturbanceSpec(**parts)


#: ``domain.units``: metres per file unit
UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


def _domain_table(src: str, table: Any) -> Any:
    """``domain.units`` and a scalar ``domain.scale`` as the three-number ``scale`` DomainSpec holds."""
    if not isinstance(table, dict):
        return table
    t = dict(table)
    if "units" in t:
        units = t.pop("units")
        if "scale" in t:
            raise ScenarioError(src, "domain.units", units, "give domain.units or domain.scale, not both")
        if units not in UNITS:
            raise ScenarioError(src, "domain.units", units, f"must be one of {', '.join(map(repr, UNITS))}")
        t["scale"] = [UNITS[units]] * 3
    if "scale" in t and not isinstance(t["scale"], list):
        t["scale"] = [t["scale"]] * 3  # one number: the same factor on every axis
    if "boxes" in t:
        rows = t["boxes"]
        if not isinstance(rows, list) or not rows:
            raise ScenarioError(src, "domain.boxes", rows, "must be a non-empty array of [x0, y0, z0, x1, y1, z1] rows")
        from geometry.boxes import MAX_BOXES

        if len(rows) > MAX_BOXES:  # counted before a row is read (docs/deviations.md 92)
            raise ScenarioError(src, "domain.boxes", f"<{len(rows)} rows>", f"at most {MAX_BOXES} boxes allowed")
        t["boxes"] = tuple(_vector(src, f"domain.boxes[{k}]", r, 6) for k, r in enumerate(rows))
    if "distance" not in t:  # the default follows the kind (issue 23)
        t["distance"] = "geodesic" if t.get("kind") in ("mesh", "boxes") else "norm"
    return t


def _agent_keys() -> set[str]:
    keys = {f.name for f in fields(AgentSpec)} - {"yaw", "half_angle"}
    return keys | {"yaw_deg", "half_angle_deg"}


def _agent(src: str, where: str, raw: dict) -> AgentSpec:
    raw = dict(raw)
    if "yaw_deg" in raw:
        raw["yaw"] = math.radians(_num(src, f"{where}.yaw_deg", raw.pop("yaw_deg")))
    if "half_angle_deg" in raw:
        raw["half_angle"] = math.radians(_num(src, f"{where}.half_angle_deg", raw.pop("half_angle_deg")))
    return _build(src, where, raw, AgentSpec, vectors={"position": 3, "lifespans": None})


def _reject_unknown(src: str, prefix: str, table: Any, allowed: set[str]) -> None:
    if not isinstance(table, dict):
        raise ScenarioError(src, prefix.rstrip(".") or "(top level)", table, "must be a table")
    for key in table:
        if key not in allowed:
            raise ScenarioError(src, f"{prefix}{key}", table[key], unknown_key(key, sorted(allowed)))


def unknown_key(key: str, allowed) -> str:
    """What an unknown ``key`` is told: the nearest allowed key, if one is close (difflib), and all of them."""
    near = difflib.get_close_matches(str(key), list(allowed), n=1)
    hint = f"did you mean {near[0]!r}? " if near else ""
    return f"unknown key; {hint}allowed keys: {', '.join(allowed)}"


def _table(src: str, name: str, table: Any, allowed: set[str]) -> dict:
    _reject_unknown(src, f"{name}.", table, allowed)
    return table


def _section(src: str, name: str, table: Any, cls: type, vectors: dict | None = None) -> Any:
    _reject_unknown(src, f"{name}.", table, {f.name for f in fields(cls)})
    return _build(src, name, table, cls, vectors or {})


def _build(src: str, where: str, raw: dict, cls: type, vectors: dict) -> Any:
    kwargs: dict[str, Any] = {}
    types = {f.name: f.type for f in fields(cls)}
    for key, value in raw.items():
        fname = f"{where}.{key}"
        if key in vectors:
            kwargs[key] = _vector(src, fname, value, vectors[key])
        elif types[key] in ("float", float):
            kwargs[key] = _num(src, fname, value)
        elif types[key] in ("str", str):
            if not isinstance(value, str):
                raise ScenarioError(src, fname, value, "must be a string")
            kwargs[key] = value
        else:
            kwargs[key] = value
    return cls(**kwargs)


def _num(src: str, fname: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(src, fname, value, "must be a number")
    if isinstance(value, float) and not math.isfinite(value):
        raise ScenarioError(src, fname, value, "must be finite")
    if not abs(value) <= MAX_MAGNITUDE:  # also keeps 10**400 from overflowing float()
        raise ScenarioError(src, fname, value, f"must be at most {MAX_MAGNITUDE:g} in magnitude")
    return float(value)


def _vector(src: str, fname: str, value: Any, n: int | None) -> tuple[float, ...]:
    if not isinstance(value, list) or (n is not None and len(value) != n):
        want = f"a list of {n} numbers" if n else "a list of numbers"
        raise ScenarioError(src, fname, value, f"must be {want}")
    return tuple(_num(src, f"{fname}[{k}]", v) for k, v in enumerate(value))


def _degrees(rad: float) -> float:
    """``rad`` in degrees, chosen so that ``math.radians`` of it gives ``rad`` back bitwise where any float does.

    The 12-significant-digit rounding is preferred (60° is written ``60.0``, not 59.99999999999999),
    then the plain conversion and its neighbours a few ulps away; if none converts back exactly
    (degrees -> radians is not onto), the plain conversion is kept (at most an ulp or two off).
    """
    deg = math.degrees(rad)
    candidates = [float(f"{deg:.12g}"), deg]
    up = down = deg
    for _ in range(4):
        up, down = math.nextafter(up, math.inf), math.nextafter(down, -math.inf)
        candidates += [up, down]
    for c in candidates:
        if math.radians(c) == rad:
            return c
    return deg


def to_toml(sc: Scenario) -> str:
    """The resolved scenario as TOML (angles back in degrees), loadable by :func:`load_scenario`.

    Written with ``tomli-w``, so any name or description (newlines, quotes, control characters,
    unicode) is escaped correctly. Fields that the domain kind does not use are left out.
    """
    import tomli_w

    doc: dict[str, Any] = {"name": sc.name, "description": sc.description, "seed": sc.seed,
                           "protocol": sc.protocol, "dtype": sc.dtype}
    d = sc.domain
    if d.kind == "hemisphere":
        doc["domain"] = {"kind": d.kind, "radius": d.radius}
    elif d.kind == "cuboid":
        doc["domain"] = {"kind": d.kind, "size": list(d.size)}
    elif d.kind == "boxes":
        doc["domain"] = {"kind": d.kind, "boxes": [list(r) for r in d.boxes], "station": list(d.station)}
    else:
        path = d.path if Path(d.path).is_absolute() else str((Path(sc.base_dir) / d.path).resolve())
        doc["domain"] = {"kind": d.kind, "path": path, "scale": list(d.scale), "offset": list(d.offset),
                         "station": list(d.station)}
    if d.distance != ("geodesic" if d.kind in ("mesh", "boxes") else "norm"):  # written only when not the default
        doc["domain"]["distance"] = d.distance
    doc["grid"] = {"spacing": list(sc.spacing)}
    doc["time"] = {"dt": sc.dt, "t_final": sc.t_final, "log_every": sc.log_every, "snapshot_every": sc.snapshot_every}
    doc["coverage"] = {"c_star": sc.c_star, "c1_units": sc.c1_units, "accumulation": sc.accumulation,
                       "control_period": sc.control_period}
    if sc.decay_rate or sc.decay_map:  # written only when used: a paper scenario's TOML is unchanged
        doc["coverage"].update(decay_rate=sc.decay_rate, window=sc.window)
        if sc.decay_map:
            doc["coverage"]["decay_map"] = sc.decay_map if isinstance(sc.decay_map, str) else [
                {"lo": list(b.lo), "hi": list(b.hi), "rate": b.rate} for b in sc.decay_map]
    doc["controllers"] = {"local": sc.local_controller, "tracker": sc.tracker}
    if sc.call_time_limit is not None:
        doc["controllers"]["call_time_limit"] = sc.call_time_limit
    if sc.plugin_settings:
        doc["settings"] = {name: dict(table) for name, table in sc.plugin_settings.items()}
    bat = {f.name: getattr(sc.battery, f.name) for f in fields(BatterySpec)}
    if bat["curve"] != "lipo" and not Path(bat["curve"]).is_absolute():
        bat["curve"] = str((Path(sc.base_dir) / bat["curve"]).resolve())
    doc["battery"] = _plain(bat)
    doc["automaton"] = _plain({f.name: getattr(sc.automaton, f.name) for f in fields(AutomatonSpec)})
    doc["global"] = _plain({f.name: getattr(sc.global_mode, f.name) for f in fields(GlobalSpec)})
    agents = []
    for a in sc.agents:
        row: dict[str, Any] = {}
        for f in fields(AgentSpec):
            v = getattr(a, f.name)
            if f.name == "yaw":
                row["yaw_deg"] = _degrees(v)
            elif f.name == "half_angle":
                row["half_angle_deg"] = _degrees(v)
            elif f.name in ("lifespans", "controller", "tracker") and not v:
                continue
            else:
                row[f.name] = list(v) if isinstance(v, tuple) else v
        agents.append(row)
    doc["agents"] = agents
    if sc.disturbances != DisturbanceSpec():  # written only when set: undisturbed scenarios read as before
        doc["disturbances"] = {name: _plain({f.name: getattr(part, f.name) for f in fields(part)})
                               for name in DISTURBANCE_SECTIONS
                               if (part := getattr(sc.disturbances, name)) != DISTURBANCE_SECTIONS[name]()}
    return tomli_w.dumps(doc)


def _plain(table: dict) -> dict:
    """Tuples as lists (TOML arrays)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in table.items()}


def _toml_value(v: Any) -> str:
    """One TOML literal (numbers, strings, booleans, arrays, inline tables), escaped by ``tomli-w``."""
    import tomli_w

    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_value(str(k))} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple)) and any(isinstance(x, dict) for x in v):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if not isinstance(v, (bool, int, float, str, list, tuple)):
        raise TypeError(f"cannot write {v!r} as TOML")
    return tomli_w.dumps({"v": list(v) if isinstance(v, tuple) else v}).strip()[len("v = "):]


# ----------------------------------------------------------------------------- public helpers for other TOML files
# (study and sweep files are read and written only through these)

def read_toml(path: str | Path) -> dict:
    """Parse a TOML file; a missing, non-UTF-8 or invalid file is a ScenarioError naming it."""
    p = Path(path)
    src = str(p)
    try:
        return tomllib.loads(read_text(p, "TOML file"))
    except FileGuardError as exc:  # no regular file (a FIFO, a folder, missing) or too large to parse
        raise ScenarioError(src, "(file)", src, str(exc).removeprefix(f"{src}: ")) from None
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise ScenarioError(src, "(file)", src, "does not exist") from None
    except UnicodeDecodeError:
        raise ScenarioError(src, "(file)", "", "is not UTF-8 text (a TOML file is expected)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(src, "(file)", "", f"is not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(src, "(file)", "", "is nested too deeply to be read") from None


def number(source: str, field_name: str, value: Any) -> float:
    """``value`` as a finite float, or a ScenarioError naming ``source`` and ``field_name``."""
    return _num(source, field_name, value)


def toml_dumps(data: dict) -> str:
    """A TOML document of ``data`` (nested dicts, lists, strings, numbers, booleans) that tomllib reads back."""
    import tomli_w

    return tomli_w.dumps(data)


def scenario_data(sc: Scenario) -> dict:
    """The resolved scenario as the parsed TOML table :func:`scenario_from_dict` builds it from."""
    return tomllib.loads(to_toml(sc))
