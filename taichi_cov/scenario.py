"""Scenarios: frozen parameter dataclasses, a TOML loader that rejects unknown keys, validation.

A scenario is validated once, here, before any work starts; every later module trusts it.
Angles are written in degrees in TOML (``*_deg`` keys) and held in radians.
"""
from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .disturbances import SUBSECTIONS as DISTURBANCE_SECTIONS, DisturbanceSpec, validate_disturbances
from . import portable as pm
from .errors import ScenarioError

BUILTIN_PACKAGE = "taichi_cov.scenarios"
MAX_STEPS = 100_000_000  #: largest t_final / dt accepted (about 11 h of stepping at 0.4 ms per step)
CALL_TIME_LIMIT_RANGE = (1e-3, 86_400.0)  #: allowed [controllers] call_time_limit [s] (setitimer's µs to a day)
MAX_MAGNITUDE = 1e15  #: largest |value| of a scenario number: beyond it cubes of lengths or times overflow


@dataclass(frozen=True)
class DomainSpec:
    """The volume to cover; the charging station O is the origin, the floor is z = 0."""

    kind: str = "hemisphere"  #: "hemisphere", "cuboid", "mesh" or "boxes" (a union of axis-aligned boxes)
    radius: float = 40.0  #: hemisphere radius R_D [m]
    size: tuple[float, float, float] = (2.55, 2.55, 2.3)  #: cuboid extents lx, ly, lz [m]
    path: str = ""  #: mesh file (STL/OBJ/PLY, watertight), relative to the scenario file
    #: mesh only: file units to metres per axis (TOML: one number, three, or ``units = "mm" | "cm" | "m"``)
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: mesh only: added after scaling [m]
    #: mesh only: the charging station in the scaled, offset mesh frame [m]; the mesh is translated so it is O
    station: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: boxes only: rows [x0, y0, z0, x1, y1, z1] [m] in the frame of ``station`` (rooms, doors, stairwells)
    boxes: tuple[tuple[float, ...], ...] = ()
    #: the shell norm rho and the flights home: "norm" (straight lines; the domain must be star-shaped from O)
    #: or "geodesic" (shortest paths inside the domain, issue 23); default "norm" for the hemisphere and the
    #: cuboid, "geodesic" for meshes and boxes
    distance: str = "norm"


@dataclass(frozen=True)
class AgentSpec:
    """One quadrotor: initial pose, body, sensor (eq. 3–5), limits, local-law gains (eq. 23)."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: initial p_i [m]
    yaw: float = 0.0  #: initial Ψ_i [rad]
    body_radius: float = 0.5  #: r_i, radius of the sphere bounding the body [m]
    sensing_range: float = 10.0  #: R_i [m]
    half_angle: float = math.pi / 3  #: α_i [rad], π/4 ≤ α < π/2 (Theorem 5)
    mu: float = 100.0  #: μ_i of β_i = min{1, μ r²} [1/m²], μ R² > 1
    u_max: float = 1.0  #: U_max, linear speed limit [m/s]
    yaw_rate_max: float = 1.0  #: |s| limit [rad/s]
    k_u: float = 0.07  #: k_u^loc
    k_v: float = 0.07  #: k_v^loc
    k_w: float = 0.07  #: k_w^loc
    k_s: float = 0.015  #: k_s^loc
    lifespans: tuple[float, ...] = ()  #: battery lifespans T_i in order of use [s]; empty: scenario default
    controller: str = ""  #: local-coverage law for this agent; empty: the scenario's [controllers].local
    tracker: str = ""  #: waypoint tracker for this agent; empty: the scenario's [controllers].tracker


@dataclass(frozen=True)
class BatterySpec:
    """Batteries and the charging station (§2.2)."""

    t_star: float = 238.0  #: T*, upper bound on every lifespan [s]
    v0: float = 12.6  #: V_0, fresh-battery voltage [V]
    v_cutoff: float = 10.0  #: V^co [V]
    curve: str = "lipo"  #: "lipo" or a CSV trace (time, volts) relative to the scenario file
    lifespans: tuple[float, ...] = (238.0,)  #: default lifespans for agents that give none [s]
    schedule: str = "theorem3"  #: "theorem3": take-off = virtual point + T_w; "virtual": take-off at the virtual point


@dataclass(frozen=True)
class AutomatonSpec:
    """Guards of appendix 6.1 and the scan / watchdog settings."""

    eps1: float = 3.7  #: ε_1, |ê_i| threshold for leaving local coverage (eq. 47)
    eps2: float = 0.2  #: ε_2, waypoint capture distance [m]
    eps3: float = 0.3  #: ε_3, yaw capture tolerance [rad]
    scan_yaw_rate: float = 0.5  #: s^wps, yaw rate of the 360° scan [rad/s]
    yaw_gain: float = 1.0  #: proportional gain of eq. 56 [1/s]
    kappa: float = 0.13  #: κ_icr of eq. 30 [m/V]
    watchdog_time: float = 30.0  #: halt time that triggers a re-plan [s]
    watchdog_speed: float = 1e-3  #: speed below which a global-mode agent counts as halted [m/s]


@dataclass(frozen=True)
class GlobalSpec:
    """Waypoint choice (eq. 48–50) and the Lyapunov-barrier tracker (eq. 52–55)."""

    lambda0: float = 40.0  #: Λ_i0
    lambda1: float = 2.7e5  #: Λ_i1
    gamma: tuple[float, float, float, float] = (7.8e-3,) * 4  #: γ_i1..γ_i4 of eq. 49
    r_z_fraction: float = 0.5  #: R_z = r_i + r_j + fraction · (R_i − r_i − r_j), steepness of σ_ij
    #: "subdomain": cubes truncated at ∂D and at agent i's shell, W^j their centroids (README deviation 16);
    #: "domain": cubes truncated at ∂D only, candidates those whose centroid lies in the shell
    waypoint_cubes: str = "subdomain"


@dataclass(frozen=True)
class DecayBox:
    """An axis-aligned box of the domain with its own decay rate (``coverage.decay_map`` rows)."""

    lo: tuple[float, float, float]  #: lower corner [m]
    hi: tuple[float, float, float]  #: upper corner [m]
    rate: float  #: δ inside [1/s]


@dataclass(frozen=True)
class Scenario:
    """Everything a run needs; built by :func:`load_scenario`, never mutated."""

    name: str
    domain: DomainSpec
    agents: tuple[AgentSpec, ...]
    spacing: tuple[float, float, float]  #: voxel edge lengths [m]
    dt: float  #: time step [s]
    t_final: float  #: default run length [s]
    c_star: float  #: C*, desired coverage level
    c1_units: str = "m2"  #: "m2": eq. 3a as printed (C_1 in m²); "normalised": C_1 / R_i², dimensionless like C_2
    #: "continuous": Q̇ = Σ S_i (eq. 6); "per_iteration": Q grows by Σ S_i once per control iteration of
    #: ``control_period`` seconds, as the paper's MATLAB loop did (README deviation-reading)
    accumulation: str = "continuous"
    control_period: float = 0.1  #: the control loop's period [s] for accumulation = "per_iteration"
    seed: int = 0
    description: str = ""
    protocol: str = "local"  #: "local" (eq. 26 only, all agents airborne) or "hybrid" (appendix 6.1)
    log_every: float = 1.0  #: time-series sampling period [s]
    snapshot_every: float = 60.0  #: period of the saved y = 0 cross-sections of Q [s] (0: none)
    local_controller: str = "gradient"  #: default local-coverage law (entry-point name)
    tracker: str = "lyapunov_barrier"  #: waypoint tracker for global / transfer / scan modes
    call_time_limit: float | None = None  #: [controllers] per-call plug-in time limit [s] (main thread); None: off
    dtype: str = "f32"  #: coverage field precision, "f32" or "f64"
    decay_rate: float = 0.0  #: δ [1/s] of dQ/dt = Σ S_i − δ Q (persistent coverage); 0: the paper
    #: a spatially varying δ: "" (none), a path to an .npz holding ``rate`` on the grid, or DecayBox rows
    decay_map: "str | tuple[DecayBox, ...]" = ""
    window: float = 120.0  #: trailing window of the persistent metrics [s]
    battery: BatterySpec = field(default_factory=BatterySpec)
    automaton: AutomatonSpec = field(default_factory=AutomatonSpec)
    global_mode: GlobalSpec = field(default_factory=GlobalSpec)
    plugin_settings: dict = field(default_factory=dict)  #: [settings.<controller>] tables, handed to that plug-in
    disturbances: DisturbanceSpec = field(default_factory=DisturbanceSpec)  #: [disturbances], all off by default
    source: str = "<memory>"  #: where it was loaded from (for messages)
    base_dir: str = "."  #: directory relative paths in the scenario resolve against

    @property
    def n_agents(self) -> int:
        return len(self.agents)

    def with_overrides(self, **changes: Any) -> "Scenario":
        """A validated copy with top-level fields replaced (e.g. ``t_final``, ``seed``)."""
        out = replace(self, **changes)
        validate(out)
        return out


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
    if not p.is_file():
        known = ", ".join(builtin_names())
        raise ScenarioError(str(name_or_path), "scenario", str(name_or_path),
                            f"not a file and not a built-in scenario (built-ins: {known})")
    return scenario_from_dict(_parse_scenario_file(p), source=str(p), base_dir=str(p.parent))


def _parse_scenario_file(p: Path) -> dict:
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ScenarioError(str(p), "(file)", "", "is not UTF-8 text (a TOML scenario file is expected)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(p), "(file)", "", f"is not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(str(p), "(file)", "", "is nested too deeply to be a scenario") from None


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
    if len(chain) >= 32:
        raise ScenarioError(src, "base", ref, "more than 32 bases deep")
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
        plugin_settings=settings,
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
    return out


def decay_rates(sc: Scenario, grid) -> "np.ndarray | None":
    """The per-voxel decay rate on ``grid`` (None without a ``decay_map``): the npz's ``rate`` array, or
    ``decay_rate`` with each box's rate where a voxel centre lies in the box (later boxes win)."""
    if not sc.decay_map:
        return None
    where = "coverage.decay_map"
    if isinstance(sc.decay_map, str):
        from .npz_headers import NpzHeaderError, load_checked_member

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
            raise ScenarioError(src, f"{prefix}{key}", table[key],
                                f"unknown key; allowed keys: {', '.join(sorted(allowed))}")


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


# ----------------------------------------------------------------------------- validation

def _check(ok: bool, src: str, fname: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ScenarioError(src, fname, value, allowed)


def validate(sc: Scenario) -> None:
    """Check every value against its allowed range; raise :class:`ScenarioError` on the first bad one."""
    s = sc.source
    _check(isinstance(sc.seed, int) and not isinstance(sc.seed, bool) and 0 <= sc.seed <= MAX_MAGNITUDE, s, "seed",
           sc.seed, f"must be an integer from 0 to {MAX_MAGNITUDE:.0e}")
    _check(isinstance(sc.name, str), s, "name", sc.name, "must be a string")
    _check(isinstance(sc.description, str), s, "description", sc.description, "must be a string")
    _check(sc.protocol in ("local", "hybrid"), s, "protocol", sc.protocol, 'must be "local" or "hybrid"')
    _check(sc.dtype in ("f32", "f64"), s, "dtype", sc.dtype, 'must be "f32" or "f64"')
    d = sc.domain
    _check(d.kind in ("hemisphere", "cuboid", "mesh", "boxes"), s, "domain.kind", d.kind,
           'must be "hemisphere", "cuboid", "mesh" or "boxes"')
    _check(d.distance in ("norm", "geodesic"), s, "domain.distance", d.distance,
           'must be "norm" (straight flights, a star-shaped domain) or "geodesic" (shortest paths inside the domain)')
    if d.kind == "hemisphere":
        _check(d.radius > 0, s, "domain.radius", d.radius, "must be > 0 m")
    elif d.kind == "cuboid":
        for k, v in enumerate(d.size):
            _check(v > 0, s, f"domain.size[{k}]", v, "must be > 0 m")
    elif d.kind == "boxes":
        _check(len(d.boxes) > 0, s, "domain.boxes", list(d.boxes),
               'must list at least one box [x0, y0, z0, x1, y1, z1] for kind = "boxes"')
        for k, row in enumerate(d.boxes):
            _check(len(row) == 6 and all(row[a + 3] > row[a] for a in range(3)), s, f"domain.boxes[{k}]", list(row),
                   "must be [x0, y0, z0, x1, y1, z1] with x1 > x0, y1 > y0, z1 > z0 [m]")
    else:  # only the mesh's own fields are checked: radius and size do not apply to it
        _check(bool(d.path), s, "domain.path", d.path, "must name a mesh file for kind = \"mesh\"")
        for k, v in enumerate(d.scale):
            _check(v > 0, s, f"domain.scale[{k}]" if len(set(d.scale)) > 1 else "domain.scale", v,
                   "must be > 0 (metres per file unit: one number or three)")
    for k, h in enumerate(sc.spacing):
        _check(h > 0, s, f"grid.spacing[{k}]" if len(set(sc.spacing)) > 1 else "grid.spacing", h, "must be > 0 m")
    _check(sc.dt > 0, s, "time.dt", sc.dt, "must be > 0 s")
    _check(sc.t_final > 0, s, "time.t_final", sc.t_final, "must be > 0 s")
    _check(sc.t_final / sc.dt <= MAX_STEPS, s, "time.dt", sc.dt,
           f"must be >= t_final / {MAX_STEPS:.0e} = {sc.t_final / MAX_STEPS:.3g} s: a run is limited to "
           f"{MAX_STEPS:.0e} steps (t_final = {sc.t_final:g} s)")
    _check(sc.log_every >= sc.dt, s, "time.log_every", sc.log_every, f"must be >= time.dt = {sc.dt} s")
    _check(sc.snapshot_every == 0 or sc.snapshot_every >= sc.dt, s, "time.snapshot_every", sc.snapshot_every,
           f"must be 0 (none) or >= time.dt = {sc.dt} s")
    _check(sc.c_star > 0, s, "coverage.c_star", sc.c_star, "must be > 0")
    _check(sc.c1_units in ("m2", "normalised"), s, "coverage.c1_units", sc.c1_units, 'must be "m2" or "normalised"')
    _check(sc.accumulation in ("continuous", "per_iteration"), s, "coverage.accumulation", sc.accumulation,
           'must be "continuous" or "per_iteration"')
    _check(math.isfinite(sc.control_period) and sc.control_period > 0, s, "coverage.control_period",
           sc.control_period, "must be finite and > 0 s")
    _check(sc.decay_rate >= 0, s, "coverage.decay_rate", sc.decay_rate, "must be >= 0 1/s (0: no decay, the paper)")
    _check(not ((sc.decay_rate or sc.decay_map) and sc.accumulation != "continuous"), s, "coverage.accumulation",
           sc.accumulation, 'must be "continuous" when Q decays (decay_rate or decay_map set): the per-iteration '
           "reading of the paper's MATLAB loop has no decay")
    _check(sc.window > 0, s, "coverage.window", sc.window, "must be > 0 s")
    if isinstance(sc.decay_map, str):
        _check(not sc.decay_map or Path(sc.decay_map).is_file(), s, "coverage.decay_map", sc.decay_map,
               "must name an existing .npz file (holding 'rate' on the grid)")
    else:
        for k, b in enumerate(sc.decay_map):
            _check(b.rate >= 0, s, f"coverage.decay_map[{k}].rate", b.rate, "must be >= 0 1/s")
            _check(all(h > l for l, h in zip(b.lo, b.hi)), s, f"coverage.decay_map[{k}].hi", list(b.hi),
                   f"must exceed lo = {list(b.lo)} on every axis")
    for name, val in (("controllers.local", sc.local_controller), ("controllers.tracker", sc.tracker)):
        _check(bool(val), s, name, val, "must name an installed controller (see `taichi-cov controllers`)")
    lim = sc.call_time_limit
    lo, hi = CALL_TIME_LIMIT_RANGE
    _check(lim is None or (isinstance(lim, (int, float)) and not isinstance(lim, bool) and lo <= lim <= hi), s, "controllers.call_time_limit", lim,
           f"must be a number of seconds from {lo:g} to {hi:g} (leave it out for no limit)")
    h_max = max(sc.spacing)
    for k, a in enumerate(sc.agents):
        w = f"agents[{k}]"
        _check(a.sensing_range > 0, s, f"{w}.sensing_range", a.sensing_range, "must be > 0 m")
        _check(a.body_radius > 0, s, f"{w}.body_radius", a.body_radius, "must be > 0 m")
        _check(a.sensing_range > a.body_radius, s, f"{w}.sensing_range", a.sensing_range,
               f"must exceed the body radius r_i = {a.body_radius:g} m (the sensor sees beyond the body)")
        _check(math.pi / 4 - 1e-12 <= a.half_angle < math.pi / 2, s, f"{w}.half_angle_deg",
               round(math.degrees(a.half_angle), 6), "must satisfy 45 <= α < 90 degrees (Theorem 5's scan guarantee)")
        _check(a.mu * a.sensing_range ** 2 > 1, s, f"{w}.mu", a.mu,
               f"must exceed 1/R² = {1 / a.sensing_range ** 2:.4g} 1/m² so the footprint is not empty (μ ≫ 1)")
        _check(a.u_max > 0, s, f"{w}.u_max", a.u_max, "must be > 0 m/s")
        _check(a.yaw_rate_max > 0, s, f"{w}.yaw_rate_max", a.yaw_rate_max, "must be > 0 rad/s")
        for g in ("k_u", "k_v", "k_w", "k_s"):
            _check(getattr(a, g) >= 0, s, f"{w}.{g}", getattr(a, g), "must be >= 0")
        for j, life in enumerate(a.lifespans):
            _check(life > 0, s, f"{w}.lifespans[{j}]", life, "must be > 0 s")
        _check(a.sensing_range >= 4 * h_max, s, "grid.spacing", h_max,
               f"must be <= R/4 = {a.sensing_range / 4:.4g} m for {w} so a footprint spans several voxels")
    b = sc.battery
    _check(b.t_star > 0, s, "battery.t_star", b.t_star, "must be > 0 s")
    _check(b.v0 > b.v_cutoff > 0, s, "battery.v_cutoff", b.v_cutoff, f"must satisfy 0 < V^co < V_0 = {b.v0} V")
    _check(b.schedule in ("theorem3", "virtual"), s, "battery.schedule", b.schedule, 'must be "theorem3" or "virtual"')
    _check(all(a.lifespans or b.lifespans for a in sc.agents), s, "battery.lifespans", list(b.lifespans),
           "must list at least one lifespan (or every agent must give its own)")
    if sc.plugin_settings:
        from .plugins import available

        known = {p.name for p in available(load=False)}
        for name in sc.plugin_settings:
            _check(name in known, s, f"settings.{name}", sc.plugin_settings[name],
                   f"names no installed controller (installed: {', '.join(sorted(known))})")
        _validate_plugin_settings(sc)
    for k, a in enumerate(sc.agents):
        for j, life in enumerate(a.lifespans or b.lifespans):
            _check(0 < life <= b.t_star, s, f"agents[{k}].lifespans[{j}]" if a.lifespans else f"battery.lifespans[{j}]",
                   life, f"must satisfy 0 < T_i <= T* = {b.t_star} s (T* bounds every lifespan)")
    au = sc.automaton
    for name in ("eps1", "eps2", "eps3", "scan_yaw_rate", "yaw_gain", "kappa", "watchdog_time"):
        _check(getattr(au, name) > 0, s, f"automaton.{name}", getattr(au, name), "must be > 0")
    _check(au.watchdog_speed >= 0, s, "automaton.watchdog_speed", au.watchdog_speed, "must be >= 0 m/s")
    g = sc.global_mode
    _check(g.lambda0 > 0, s, "global.lambda0", g.lambda0, "must be > 0 (eq. 50)")
    _check(g.lambda1 > 0, s, "global.lambda1", g.lambda1, "must be > 0 (eq. 50)")
    for k, v in enumerate(g.gamma):
        _check(v > 0, s, f"global.gamma[{k}]", v, "must be > 0 (eq. 49)")
    _check(0 < g.r_z_fraction < 1, s, "global.r_z_fraction", g.r_z_fraction, "must satisfy 0 < value < 1")
    _check(g.waypoint_cubes in ("subdomain", "domain"), s, "global.waypoint_cubes", g.waypoint_cubes,
           'must be "subdomain" or "domain"')
    _validate_placement(sc)
    validate_disturbances(sc.disturbances, sc.n_agents, b.t_star,
                          lambda ok, fname, value, allowed: _check(ok, s, fname, value, allowed))
    if sc.protocol == "hybrid":
        _validate_energy(sc)


def _validate_plugin_settings(sc: Scenario) -> None:
    """Every ``[settings.<name>]`` table is handed to its plug-in's constructor once, whatever the protocol.

    The instance is discarded; a table the plug-in rejects (unknown keys, bad values) is a ScenarioError
    at load time instead of a surprise when (or if) that controller is first used.
    """
    from .errors import PluginError
    from .plugins import ROLES, build, find

    for name in sc.plugin_settings:
        role = None
        for r in ROLES:
            try:
                find(name, r)
                role = r
                break
            except PluginError:
                continue
        if role is None:
            try:
                find(name, ROLES[0])
            except PluginError as exc:
                raise ScenarioError(sc.source, f"settings.{name}", sc.plugin_settings[name], str(exc)) from None
        build(name, role, sc.agents[0], sc.plugin_settings, sc.source)


def _validate_energy(sc: Scenario) -> None:
    """Theorem 2's condition on κ (eq. 32) for the scenario's batteries."""
    from .battery import battery_curve
    from .bounds import kappa_limit

    curve = battery_curve(sc)
    u_slowest = min(a.u_max for a in sc.agents)
    if sc.domain.distance == "geodesic":  # issue 23: a route home is up to ROUTE_FACTOR times g
        from geometry.geodesic import ROUTE_FACTOR

        u_slowest /= ROUTE_FACTOR
    for k, a in enumerate(sc.agents):
        for life in a.lifespans or sc.battery.lifespans:
            limit = kappa_limit(u_slowest, curve.rate_at_cutoff(life))
            _check(sc.automaton.kappa < limit, sc.source, "automaton.kappa", sc.automaton.kappa,
                   f"must be < U_max/|dV/dt at cutoff| = {limit:.4g} m/V for a {life:g} s battery "
                   f"(Theorem 2, eq. 32), or the critical agent cannot keep up with its shrinking subdomain")
    d = sc.disturbances
    if not (d.gust.on or d.noise.on or d.battery.on):
        return
    # issue 17: the same condition for the slowest disturbed speed and the shortest lifespan a draw can give
    u_eff = u_slowest * (1.0 - (d.gust.cap if d.gust.on else 0.0) - math.sqrt(3) * (d.noise.cap if d.noise.on else 0.0))
    lifes = [x for a in sc.agents for x in (a.lifespans or sc.battery.lifespans)]
    if d.battery.samples:
        lifes += list(d.battery.samples)
    elif d.battery.on:
        lifes = [max(x - (d.battery.width or 2.0 * d.battery.spread), 1e-6) for x in lifes]
    for life in lifes:
        limit = kappa_limit(u_eff, curve.rate_at_cutoff(life))
        _check(sc.automaton.kappa < limit, sc.source, "automaton.kappa", sc.automaton.kappa,
               f"must be < U_eff/|dV/dt at cutoff| = {limit:.4g} m/V under the disturbances (U_eff = {u_eff:.4g} m/s, "
               f"a {life:g} s battery; Theorem 2, eq. 32 with the disturbed speed)")


def team_size_check(sc: Scenario, R_D: float | None = None):
    """Theorem 4 (eq. 40) for the scenario's domain, T* and slowest agent; R_D in the domain's distance
    (``domain.distance = "geodesic"``: the largest geodesic distance, computed here unless given)."""
    from .bounds import check_team_size
    from .domain import build_domain, geodesic_for
    from geometry.shells import domain_radius

    u_slowest = min(a.u_max for a in sc.agents)
    if R_D is None:
        dom = build_domain(sc)
        R_D = geodesic_for(sc, dom).R_D if sc.domain.distance == "geodesic" else domain_radius(dom)
    return check_team_size(sc.n_agents, u_slowest, sc.battery.t_star, R_D)


def _validate_placement(sc: Scenario) -> None:
    """The station O lies in the domain (inside or on its floor); in the local protocol the agents
    start inside the domain and do not overlap. The hybrid protocol starts every agent at O, so
    its agents' ``position`` is not used and not checked."""
    from .domain import STATION_TOLERANCE, build_domain, station_ok  # local import: geometry loads trimesh

    dom = build_domain(sc)
    if sc.domain.kind in ("mesh", "boxes"):
        lo, hi = dom.bounds
        st = np.asarray(sc.domain.station)
        _check(station_ok(dom), sc.source, "domain.station", list(sc.domain.station),
               f"must lie inside the {'mesh' if sc.domain.kind == 'mesh' else 'boxes'} or on its floor (within "
               f"{STATION_TOLERANCE:g} m); after scale and offset the domain spans "
               f"{np.round(lo + st, 4).tolist()} .. {np.round(hi + st, 4).tolist()} m")
        if sc.domain.distance == "norm":
            _check_star_shaped(sc, dom)
    if sc.protocol == "hybrid":
        return
    pos = np.array([a.position for a in sc.agents], dtype=np.float64)
    inside = dom.contains(pos)
    for k, ok in enumerate(inside):
        _check(bool(ok), sc.source, f"agents[{k}].position", list(sc.agents[k].position),
               f"must lie inside the domain ({dom.describe()})")
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            dmin = sc.agents[i].body_radius + sc.agents[j].body_radius
            dist = pm.norm3(pos[i] - pos[j])  # no BLAS (issue 34)
            if sc.protocol == "local":
                _check(dist > dmin, sc.source, f"agents[{j}].position", list(sc.agents[j].position),
                       f"overlaps agents[{i}]: distance {dist:.3g} m must exceed r_i + r_j = {dmin:.3g} m")


def _check_star_shaped(sc: Scenario, dom) -> None:
    """``domain.distance = "norm"`` flies straight home: every domain voxel must see O inside the domain."""
    from geometry.geodesic import hidden_voxels

    grid = dom.make_grid(sc.spacing)
    hidden = hidden_voxels(dom, grid)
    _check(hidden == 0, sc.source, "domain.distance", sc.domain.distance,
           f"needs a domain star-shaped from the station O, but {hidden} of {grid.n_domain} domain voxels "
           f"({100.0 * hidden / max(grid.n_domain, 1):.3g} %) do not see O along a segment inside the domain: "
           f'use domain.distance = "geodesic" (shortest paths inside the domain)')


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
        return tomllib.loads(p.read_text(encoding="utf-8"))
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
