"""The scenario's schema: frozen parameter dataclasses, their allowed ranges and :func:`validate`.

A scenario is validated once, here, before any work starts; every later module trusts it.
Angles are held in radians (the TOML files write them in degrees: :mod:`.loading`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from geometry import portable as pm

from ..protocol.disturbances import DisturbanceSpec, validate_disturbances
from ..errors import ScenarioError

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
        from geometry.boxes import MAX_BOXES

        _check(len(d.boxes) <= MAX_BOXES, s, "domain.boxes", f"<{len(d.boxes)} rows>",
               f"at most {MAX_BOXES} boxes allowed (docs/deviations.md 92)")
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
        from ..control.registry import available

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
    from ..errors import PluginError
    from ..control.registry import ROLES, build, find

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
    from ..protocol.battery import battery_curve
    from ..model.bounds import kappa_limit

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
    from ..model.bounds import check_team_size

    u_slowest = min(a.u_max for a in sc.agents)
    if R_D is None:
        R_D = domain_reach(sc)
    return check_team_size(sc.n_agents, u_slowest, sc.battery.t_star, R_D)


def domain_reach(sc: Scenario) -> float:
    """R_D of Theorem 4: the domain's radius from O in its distance (geodesic: the largest geodesic distance)."""
    from ..domain import build_domain, geodesic_for
    from geometry.shells import domain_radius

    dom = build_domain(sc)
    return geodesic_for(sc, dom).R_D if sc.domain.distance == "geodesic" else domain_radius(dom)


def check_team_bound(sc: Scenario, allow_unsafe: bool = False, R_D: float | None = None,
                     how: str = "pass --allow-unsafe (allow_unsafe=True) to run anyway"):
    """:func:`team_size_check` for a hybrid scenario (None for another protocol), refused unless
    ``allow_unsafe`` when the team exceeds the bound (``how``: what to do to run it anyway). The one check
    a :class:`~taichi_cov.step.simulation.Simulation` makes on building and a study makes on every point
    before the first runs (deviation 94)."""
    if sc.protocol != "hybrid":
        return None
    bound = team_size_check(sc, R_D)
    if not bound.feasible and not allow_unsafe:
        raise ScenarioError(sc.source, "agents", f"{sc.n_agents} agents",
                            f"exceed Theorem 4's bound (eq. 40): {bound.message}; {how}")
    return bound


def _validate_placement(sc: Scenario) -> None:
    """The station O lies in the domain (inside or on its floor); in the local protocol the agents
    start inside the domain and do not overlap. The hybrid protocol starts every agent at O, so
    its agents' ``position`` is not used and not checked."""
    from ..domain import STATION_TOLERANCE, build_domain, station_ok  # local import: geometry loads trimesh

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

