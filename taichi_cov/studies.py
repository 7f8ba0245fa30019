"""Scaling studies, controller comparisons and parameter sweeps: many simulations, one per grid point.

Every point runs in its own worker process (Taichi's runtime is per process and an arch is
fixed at start-up). Scaling points run serially by default so timings do not disturb each other,
or on Ray (``executor = "ray"``); a sweep runs ``workers`` local processes at a time
(``--backend local``) or one Ray task per run (``--backend ray``).
"""
from __future__ import annotations

import copy
import csv
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import re
import shutil
import sys
import tomllib
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ScenarioError, TaichiCovError
from .scenario import (AgentSpec, DomainSpec, Scenario, _num, _toml_value, builtin_names, load_scenario,
                       scenario_from_dict, to_toml, validate)

AXES = ("radius", "spacing", "agents", "arch")
ARCHS = ("cpu", "cuda", "vulkan", "auto")  # as taichi_cov.arch.ARCHS, without importing Taichi
# a forked child of a process running Taichi threads can deadlock: start workers fresh
_SPAWN = multiprocessing.get_context("spawn")


@dataclass(frozen=True)
class ScaleStudy:
    """A grid of (domain radius, grid spacing, number of agents, arch) values to time."""

    base: str = "hemisphere-10"  #: built-in scenario name or path the points start from
    steps: int = 50  #: timed steps per point (after one untimed warm-up step that compiles)
    radius: tuple[float, ...] = ()  #: hemisphere radii R_D [m]; empty: the base scenario's
    spacing: tuple[float, ...] = ()  #: grid spacings [m]; empty: the base scenario's
    agents: tuple[int, ...] = ()  #: team sizes; empty: the base scenario's
    arch: tuple[str, ...] = ("cpu",)  #: Taichi backends
    executor: str = "process"  #: "process" (one fresh process per point, serial) or "ray"
    source: str = "<memory>"

    @property
    def points(self) -> list[dict]:
        axes = [self.radius or (None,), self.spacing or (None,), self.agents or (None,), self.arch]
        return [dict(zip(AXES, combo)) for combo in itertools.product(*axes)]


def load_study(path: str | Path) -> ScaleStudy:
    """Read and validate a study TOML file."""
    p = Path(path)
    src = str(p)
    data = _read_toml(p)
    allowed = {f.name for f in fields(ScaleStudy)} - {"source"}
    for key in data:
        if key not in allowed:
            raise ScenarioError(src, key, data[key], f"unknown key; allowed keys: {', '.join(sorted(allowed))}")
    kw = dict(data)
    for key in ("radius", "spacing", "agents", "arch"):
        if key in kw:
            v = kw[key]
            if not isinstance(v, list) or not v:
                raise ScenarioError(src, key, v, "must be a non-empty list")
            kw[key] = tuple(v)
    st = ScaleStudy(**kw, source=src)
    _check_study(st)
    return st


def _check_study(st: ScaleStudy) -> None:
    s = st.source
    if not isinstance(st.steps, int) or st.steps < 1:
        raise ScenarioError(s, "steps", st.steps, "must be an integer >= 1")
    for r in st.radius:
        if not (isinstance(r, (int, float)) and r > 0):
            raise ScenarioError(s, "radius", r, "every radius must be > 0 m")
    for h in st.spacing:
        if not (isinstance(h, (int, float)) and h > 0):
            raise ScenarioError(s, "spacing", h, "every spacing must be > 0 m")
    for n in st.agents:
        if not (isinstance(n, int) and 1 <= n <= 1000):
            raise ScenarioError(s, "agents", n, "every team size must be an integer in [1, 1000]")
    for a in st.arch:
        if a not in ARCHS:
            raise ScenarioError(s, "arch", a, f"must be one of {', '.join(ARCHS)}")
    if st.executor not in ("process", "ray"):
        raise ScenarioError(s, "executor", st.executor, 'must be "process" or "ray"')
    for pt in st.points:  # every point must be a valid scenario before any work starts
        scenario_variant(load_scenario(st.base), pt["radius"], pt["spacing"], pt["agents"])


def _ring_positions(n: int, R_D: float, z: float) -> list[tuple[float, float, float]]:
    """n start positions on concentric rings inside a hemisphere of radius R_D, at height z."""
    out: list[tuple[float, float, float]] = []
    ring = 1
    while len(out) < n:
        r = R_D * 0.7 * ring / (1 + math.ceil(math.sqrt(n)))
        k = min(n - len(out), 6 * ring)
        out += [(r * math.cos(2 * math.pi * j / k), r * math.sin(2 * math.pi * j / k), z) for j in range(k)]
        ring += 1
    return out


def scenario_variant(base: Scenario, radius: float | None, spacing: float | None, agents: int | None) -> Scenario:
    """The base scenario with a new hemisphere radius, spacing and team size, all agents airborne (local)."""
    dom = base.domain if radius is None else DomainSpec(kind="hemisphere", radius=float(radius))
    R_D = dom.radius if dom.kind == "hemisphere" else max(dom.size)
    n = base.n_agents if agents is None else int(agents)
    template: AgentSpec = base.agents[0]
    z = min(0.25 * R_D, template.sensing_range)
    agents_t = tuple(replace(template, position=p, yaw=math.atan2(p[1], p[0])) for p in _ring_positions(n, R_D, z))
    sp = base.spacing if spacing is None else (float(spacing),) * 3
    sc = replace(base, domain=dom, agents=agents_t, spacing=sp, protocol="local",
                 name=f"{base.name}-R{R_D:g}-h{sp[0]:g}-N{n}")
    validate(sc)
    return sc


def measure_point(base: str, point: dict, steps: int) -> dict:
    """Time one point in this process: per-step wall time, memory, real-time factor."""
    import time

    from .simulation import Simulation

    sc = scenario_variant(load_scenario(base), point["radius"], point["spacing"], point["agents"])
    sim = Simulation(sc, arch=point["arch"])
    sim.step(1)  # compile
    t0 = time.perf_counter()
    sim.step(steps)
    wall = (time.perf_counter() - t0) / steps
    return {**point, "radius": sc.domain.radius, "spacing": sc.spacing[0], "agents": sc.n_agents,
            "arch_used": sim.arch, "domain_voxels": sim.n_domain, "step_ms": 1e3 * wall,
            "memory_bytes": sim.field.memory_bytes(), "bytes_per_voxel": sim.field.memory_bytes() / sim.n_domain,
            "real_time_factor": sc.dt / wall, "footprint_voxels_per_step": sim.footprint_voxels / (steps + 1)}


def _run_points(st: ScaleStudy) -> list[dict]:
    pts = st.points
    if st.executor == "ray":
        try:
            import ray
        except ImportError:
            raise ScenarioError(st.source, "executor", "ray",
                                "needs Ray installed (pip install -e '.[distributed]')") from None
        ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(measure_point)
        return ray.get([remote.remote(st.base, p, st.steps) for p in pts])
    out = []
    for p in pts:  # one fresh process per point: each may use another arch
        with ProcessPoolExecutor(max_workers=1, mp_context=_SPAWN) as ex:
            out.append(ex.submit(measure_point, st.base, p, st.steps).result())
    return out


def fit_slope(x, y) -> float:
    """Slope of log y against log x (least squares), NaN with fewer than two distinct x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = (x > 0) & (y > 0)
    if len(np.unique(x[ok])) < 2:
        return float("nan")
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


def run_study(st: ScaleStudy, out_dir: str | Path, force: bool = False) -> dict:
    """Run every point and write ``scale.csv``, ``scale.json`` and log-log plots into ``out_dir``."""
    from .results import prepare_out_dir

    out = prepare_out_dir(out_dir, force)
    rows = _run_points(st)
    with open(out / "scale.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    slopes = {}
    axis_x = {"radius": "domain_voxels", "spacing": "domain_voxels", "agents": "agents"}
    for axis, xkey in axis_x.items():
        if len(getattr(st, axis)) < 2:
            continue
        sel = _along(rows, st, axis)
        x = [r[xkey] for r in sel]
        slopes[axis] = {y: fit_slope(x, [r[y] for r in sel]) for y in ("step_ms", "memory_bytes", "real_time_factor")}
    summary = {"study": asdict(st), "points": rows, "slopes": slopes}
    (out / "scale.json").write_text(json.dumps(summary, indent=2) + "\n")
    _plot(rows, slopes, axis_x, st, out)
    return summary


def _along(rows: list[dict], st: ScaleStudy, axis: str) -> list[dict]:
    """The rows that vary only ``axis``, the other axes held at their first value."""
    pts = st.points
    first = pts[0]
    return [r for r, p in zip(rows, pts) if all(p[a] == first[a] for a in AXES if a != axis)]


def _plot(rows, slopes, axis_x, st, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for axis, xkey in axis_x.items():
        if axis not in slopes:
            continue
        fig, axes = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
        for ax, (ykey, label) in zip(axes, (("step_ms", "step time [ms]"), ("memory_bytes", "field memory [B]"),
                                            ("real_time_factor", "real-time factor [sim s / wall s]"))):
            sel = _along(rows, st, axis)
            ax.loglog([r[xkey] for r in sel], [r[ykey] for r in sel], "o-")
            ax.set_xlabel("domain voxels" if xkey == "domain_voxels" else "agents")
            ax.set_ylabel(label)
            ax.set_title(f"slope {slopes[axis][ykey]:.2f}")
            ax.grid(alpha=0.3, which="both")
        fig.suptitle(f"scaling with {axis} (base {st.base})")
        fig.savefig(out / f"scale_{axis}.png", dpi=100)
        plt.close(fig)


# ----------------------------------------------------------------------------- controller comparison

def controller_variant(base: Scenario, name: str) -> Scenario:
    """The scenario with every agent's controller of ``name``'s role replaced by ``name``."""
    from .plugins import find

    for role in ("local", "tracker"):
        try:
            find(name, role)
        except Exception:  # noqa: BLE001 - try the other role; report below
            continue
        if role == "local":
            agents = tuple(replace(a, controller="") for a in base.agents)
            return replace(base, local_controller=name, agents=agents, name=f"{base.name}-{name}")
        agents = tuple(replace(a, tracker="") for a in base.agents)
        return replace(base, tracker=name, agents=agents, name=f"{base.name}-{name}")
    find(name, "local")  # raises the informative PluginError
    raise AssertionError("unreachable")


def _compare_one(scenario_path: str, name: str, t_final: float | None, out_dir: str) -> dict:
    from .simulation import Simulation

    sc = controller_variant(load_scenario(scenario_path), name)
    if t_final is not None:
        sc = sc.with_overrides(t_final=t_final)
    sim = Simulation(sc)
    res = sim.run(sc.t_final)
    res.save(Path(out_dir) / name, force=True, plots=False)
    s = res.summary
    role = "local" if sc.local_controller == name else "tracker"
    ts = res.series.arrays()
    return {"controller": name, "role": role,
            **{f"t_error_reduction_{k}": v for k, v in s["time_to"]["error_reduction"].items()},
            **{f"t_covered_{k}": v for k, v in s["time_to"]["covered_fraction"].items()},
            "error_reduction": s["error_reduction"], "covered_fraction": s["covered_fraction"],
            "min_pair_distance": s["min_pair_distance"], "collisions": s["collisions"],
            "strandings": len(s.get("strandings", [])), "energy_used": s["energy_used"],
            "mean_controller_ms": s["controllers"][f"{role}_mean_ms"],
            "mpc_fallbacks": s["controllers"].get("mpc_fallbacks"),
            "_t": ts["t"].tolist(), "_er": ts["error_reduction"].tolist()}


def compare_controllers(scenario: str, names: list[str], out_dir: str | Path, t_final: float | None = None,
                        force: bool = False) -> list[dict]:
    """Run the same scenario (same seed) once per controller; write compare.csv, compare.md, compare.png."""
    from .results import prepare_out_dir

    base = load_scenario(scenario)
    for name in names:  # fail before any work on an unknown name
        controller_variant(base, name)
    out = prepare_out_dir(out_dir, force)
    rows = []
    for name in names:
        with ProcessPoolExecutor(max_workers=1, mp_context=_SPAWN) as ex:  # a fresh process each: fair timing, clean Taichi
            rows.append(ex.submit(_compare_one, str(scenario), name, t_final, str(out)).result())
    cols = [k for k in rows[0] if not k.startswith("_")]
    with open(out / "compare.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)

    def fmt(v):
        return "—" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    (out / "compare.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    for r in rows:
        ax.plot(r["_t"], 100 * np.asarray(r["_er"]), label=f"{r['controller']} ({r['role']})")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("error reduction 1 − E/E(0) [%]")
    ax.set_title(f"{base.name}: controllers compared (seed {base.seed})")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.savefig(out / "compare.png", dpi=110)
    plt.close(fig)
    return rows


# ----------------------------------------------------------------------------- parameter sweeps

WALL_CLOCK_KEYS = ("wall_seconds", "real_time_factor", "wall_breakdown", "controllers")
SWEEP_KEYS = ("scenario", "seeds", "t_final", "arch", "workers", "cpus_per_task", "parameters")
EXECUTION_KEYS = ("workers", "cpus_per_task")  #: how a sweep runs, not what it computes: may change on a re-run
BACKENDS = ("local", "ray")
GPU_ARCHS = ("cuda", "vulkan")
MAX_RUNS = 10_000
SWEEP_FILE, BASE_FILE = "sweep.toml", "base_scenario.toml"
FIGURES = ("error_reduction", "covered_fraction", "collisions", "strandings", "t_error_reduction_0.5",
           "t_error_reduction_0.9", "t_covered_0.5", "t_covered_0.9", "wall_seconds")
_KEY_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")
_UNSAFE_NAME = re.compile(r"[^A-Za-z0-9._=,+-]")
_RANGE_HELP = ("a range is {start, stop, num} (num values from start to stop, both included) or "
               "{start, stop, step} (start, start + step, ... up to but excluding stop)")


@dataclass(frozen=True)
class SweepSpec:
    """A parameter sweep: every combination of the ``parameters``' values, times every seed, of one scenario."""

    scenario: str  #: built-in scenario name or absolute path of the base scenario
    seeds: tuple[int, ...] = (0,)
    parameters: tuple[tuple[str, tuple], ...] = ()  #: (dotted scenario field, its values), in file order
    t_final: float | None = None  #: run length override [s]; None: the scenario's
    arch: str = "cpu"  #: Taichi backend of every run; cuda / vulkan request one GPU per Ray task
    workers: int = 1  #: local backend: runs at a time
    cpus_per_task: int = 1  #: Taichi CPU threads of each run (Ray: the CPUs each task requests)
    source: str = "<memory>"

    @property
    def points(self) -> list[tuple[tuple[tuple[str, Any], ...], int]]:
        """Every (parameter values, seed) in run order: the parameters' product (first key slowest), then seeds."""
        keys = [k for k, _ in self.parameters]
        return [(tuple(zip(keys, combo)), s)
                for combo in itertools.product(*(v for _, v in self.parameters)) for s in self.seeds]


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its folder name, parameter values, seed and validated scenario."""

    name: str
    parameters: tuple[tuple[str, Any], ...]
    seed: int
    scenario: Scenario


def load_sweep(path: str | Path) -> SweepSpec:
    """Read a sweep TOML file; validate it and every run's scenario before any work starts."""
    p = Path(path)
    src = str(p)
    data = _read_toml(p)
    for key in data:
        if key not in SWEEP_KEYS:
            raise ScenarioError(src, key, data[key], f"unknown key; allowed keys: {', '.join(SWEEP_KEYS)}")
    ref = data.get("scenario")
    if not isinstance(ref, str) or not ref:
        raise ScenarioError(src, "scenario", ref, "is required: a built-in scenario name "
                            f"({', '.join(builtin_names())}) or a .toml path relative to the sweep file")
    if Path(ref).suffix != ".toml" and ref in builtin_names():
        base_ref = ref
    else:
        base_ref = str((p.parent / ref).resolve())
        if not Path(base_ref).is_file():
            raise ScenarioError(src, "scenario", ref, f"no such file ({base_ref}) and not a built-in scenario "
                                f"({', '.join(builtin_names())})")
    base = load_scenario(base_ref)
    t_final = data.get("t_final")
    if t_final is not None:
        t_final = _num(src, "t_final", t_final)
        if t_final <= 0:
            raise ScenarioError(src, "t_final", t_final, "must be > 0 s")
    parameters = _parameters(src, data.get("parameters", {}))
    if t_final is not None and any(k == "time.t_final" for k, _ in parameters):
        raise ScenarioError(src, "t_final", t_final, 'sweep either t_final or parameters."time.t_final", not both')
    spec = SweepSpec(scenario=base_ref, seeds=_seeds(src, data["seeds"]) if "seeds" in data else (base.seed,),
                     parameters=parameters, t_final=t_final, arch=data.get("arch", "cpu"),
                     workers=data.get("workers", 1), cpus_per_task=data.get("cpus_per_task", 1), source=src)
    sweep_runs(spec)  # every combination must be a valid scenario before any run starts
    return spec


def _read_toml(p: Path) -> dict:
    src = str(p)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except (FileNotFoundError, IsADirectoryError):
        raise ScenarioError(src, "(file)", src, "does not exist") from None
    except UnicodeDecodeError:
        raise ScenarioError(src, "(file)", "", "is not UTF-8 text (a TOML file is expected)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(src, "(file)", "", f"is not valid TOML: {exc}") from None


def _int_in(src: str, name: str, value: Any, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo or (hi is not None and value > hi):
        raise ScenarioError(src, name, value, f"must be an integer >= {lo}" if hi is None
                            else f"must be an integer in [{lo}, {hi}]")
    return value


def _seeds(src: str, value: Any) -> tuple[int, ...]:
    if isinstance(value, dict):
        extra = set(value) - {"start", "stop", "step"}
        if extra or not {"start", "stop"} <= set(value):
            raise ScenarioError(src, "seeds", value, "a seed range is {start, stop} or {start, stop, step}: "
                                "start, start + step, ... up to but excluding stop")
        start, stop = (_int_in(src, f"seeds.{k}", value[k], 0) for k in ("start", "stop"))
        step = value.get("step", 1)
        if isinstance(step, bool) or not isinstance(step, int) or step == 0:
            raise ScenarioError(src, "seeds.step", step, "must be a non-zero integer")
        seeds = list(range(start, stop, step))
    elif isinstance(value, list):
        seeds = [_int_in(src, f"seeds[{k}]", s, 0) for k, s in enumerate(value)]
    else:
        raise ScenarioError(src, "seeds", value, "must be a list of integers >= 0 or a range {start, stop[, step]}")
    if not 1 <= len(seeds) <= MAX_RUNS:
        raise ScenarioError(src, "seeds", value, f"must give between 1 and {MAX_RUNS} seeds (gives {len(seeds)})")
    if len(set(seeds)) != len(seeds):
        raise ScenarioError(src, "seeds", value, "must not repeat a seed")
    return tuple(seeds)


def _parameters(src: str, table: Any) -> tuple[tuple[str, tuple], ...]:
    if not isinstance(table, dict):
        raise ScenarioError(src, "parameters", table, 'must be a table: "dotted.field" = [values] or a range')
    out = []
    for key, spec in table.items():
        field = f'parameters."{key}"'
        _key_parts(src, key)
        if isinstance(spec, dict):
            values = _value_range(src, field, spec)
        elif isinstance(spec, list) and spec:
            for v in spec:
                ok = isinstance(v, (int, float, str)) or (
                    isinstance(v, list) and all(isinstance(x, (int, float, str)) for x in v))
                if not ok:
                    raise ScenarioError(src, field, v,
                                        "each value must be a number, string, boolean or a list of those")
            values = tuple(tuple(v) if isinstance(v, list) else v for v in spec)
        else:
            raise ScenarioError(src, field, spec, f"must be a non-empty list of values or a range; {_RANGE_HELP}")
        if len(set(values)) != len(values):
            raise ScenarioError(src, field, list(values), "must not repeat a value")
        out.append((key, values))
    return tuple(out)


def _key_parts(src: str, key: str) -> list[tuple[str, int | None]]:
    """``agents[0].u_max`` -> [("agents", 0), ("u_max", None)]; refuses names a sweep cannot set."""
    field = f'parameters."{key}"'
    parts = []
    for part in key.split("."):
        m = _KEY_PART.match(part)
        if m is None:
            raise ScenarioError(src, field, key, "must be a dotted scenario field as written in a scenario file, "
                                "e.g. coverage.c_star, agents.sensing_range (every agent) or agents[0].u_max")
        parts.append((m[1], None if m[2] is None else int(m[2])))
    top = parts[0][0]
    if top == "seed":
        raise ScenarioError(src, field, key, "sweep seeds with the top-level seeds key")
    if top == "defaults":
        raise ScenarioError(src, field, key, f"use agents.{key.split('.', 1)[-1]} to set a field of every agent "
                            "([defaults] is already folded into each agent)")
    if parts[-1][1] is not None:
        raise ScenarioError(src, field, key, "must end in a field name, e.g. agents[0].u_max")
    return parts


def _value_range(src: str, field: str, spec: dict) -> tuple:
    if set(spec) not in ({"start", "stop", "num"}, {"start", "stop", "step"}):
        raise ScenarioError(src, field, spec, f"is not a range: {_RANGE_HELP}")
    start, stop = spec["start"], spec["stop"]
    _num(src, f"{field}.start", start)
    _num(src, f"{field}.stop", stop)
    if "num" in spec:
        num = _int_in(src, f"{field}.num", spec["num"], 1, MAX_RUNS)
        vals = [start] if num == 1 else [start + k * (stop - start) / (num - 1) for k in range(num - 1)] + [stop]
        ints = isinstance(start, int) and isinstance(stop, int)
    else:
        step = spec["step"]
        if _num(src, f"{field}.step", step) == 0:
            raise ScenarioError(src, f"{field}.step", step, "must not be 0")
        n = math.ceil((stop - start) / step - 1e-9)
        if not 1 <= n <= MAX_RUNS:
            raise ScenarioError(src, field, spec, f"gives {max(n, 0)} values; it must give between 1 and {MAX_RUNS} "
                                "(stop must lie beyond start in the direction of step)")
        vals = [start + k * step for k in range(n)]
        ints = isinstance(start, int) and isinstance(step, int)
    if ints and all(float(v).is_integer() for v in vals):
        return tuple(int(round(v)) for v in vals)
    return tuple(float(f"{v:.12g}") for v in vals)  # 0.1 * 3 is 0.3, not 0.30000000000000004


def sweep_runs(spec: SweepSpec) -> list[SweepRun]:
    """Every run of the sweep with its scenario built and validated (and its controllers found).

    Raises :class:`ScenarioError` naming the sweep file and the parameter on the first invalid combination.
    """
    _check_sweep(spec)
    base = load_scenario(spec.scenario)
    base_data = tomllib.loads(to_toml(base))
    found: dict = {}
    runs = []
    for (point, seed), name in zip(spec.points, _run_names(spec)):
        data = copy.deepcopy(base_data)
        data["seed"] = seed
        if spec.t_final is not None:
            data["time"]["t_final"] = spec.t_final
        for key, value in point:
            _put(spec.source, key, data, _key_parts(spec.source, key), value)
        try:
            sc = scenario_from_dict(data, source=base.source, base_dir=base.base_dir)
            _check_controllers(sc, found)
        except ScenarioError as exc:
            raise _point_error(spec, point, exc) from None
        runs.append(SweepRun(name, point, seed, sc))
    return runs


def _check_sweep(st: SweepSpec) -> None:
    s = st.source
    if st.arch not in ARCHS:
        raise ScenarioError(s, "arch", st.arch, f"must be one of {', '.join(ARCHS)}")
    _int_in(s, "workers", st.workers, 1, 1024)
    _int_in(s, "cpus_per_task", st.cpus_per_task, 1, 1024)
    n = len(st.seeds) * math.prod(len(v) for _, v in st.parameters)
    if n > MAX_RUNS:
        raise ScenarioError(s, "parameters", {k: len(v) for k, v in st.parameters},
                            f"the grid has {n} runs; at most {MAX_RUNS} are allowed")


def _thaw(v: Any) -> Any:
    return [_thaw(x) for x in v] if isinstance(v, tuple) else v


def _put(src: str, key: str, node: dict, parts: list, value: Any) -> None:
    """Set ``key`` in the parsed scenario TOML; ``agents.x`` sets x in every [[agents]] table."""
    (name, index), rest = parts[0], parts[1:]
    field = f'parameters."{key}"'
    if not rest:
        node[name] = _thaw(value)
        return
    child = node.setdefault(name, {})
    if isinstance(child, list):
        if index is not None and index >= len(child):
            raise ScenarioError(src, field, _thaw(value), f"{name}[{index}] does not exist: the scenario has "
                                f"{len(child)} {name} (indices 0 to {len(child) - 1})")
        targets = child if index is None else [child[index]]
    elif isinstance(child, dict) and index is None:
        targets = [child]
    else:
        what = "a table, not an array" if isinstance(child, dict) else "a value, not a table"
        raise ScenarioError(src, field, _thaw(value), f"{name} is {what}")
    for t in targets:
        _put(src, key, t, rest, value)


def _check_controllers(sc: Scenario, found: dict) -> None:
    """Every controller a run would build is installed and fills its role (the plug-in's settings are its own)."""
    from .errors import PluginError
    from .plugins import find

    for k, a in enumerate(sc.agents):
        wanted = [("local", a.controller or sc.local_controller, f"agents[{k}].controller" if a.controller
                   else "controllers.local")]
        if sc.protocol == "hybrid":
            wanted.append(("tracker", a.tracker or sc.tracker, f"agents[{k}].tracker" if a.tracker
                           else "controllers.tracker"))
        for role, name, field in wanted:
            if (name, role) not in found:
                try:
                    find(name, role)
                    found[name, role] = ""
                except PluginError as exc:
                    found[name, role] = str(exc)
            if found[name, role]:
                raise ScenarioError(sc.source, field, name, found[name, role])


def _norm_field(name: str) -> str:
    return re.sub(r"\[\d+\]", "", name)


def _point_error(spec: SweepSpec, point: tuple, exc: ScenarioError) -> ScenarioError:
    """The scenario loader's complaint about one grid point, restated for the sweep file's parameter."""
    src, bad = spec.source, _norm_field(exc.field)
    what = f"{exc.field} = {exc.value!r}: {exc.allowed}"
    for key, value in point:
        if _norm_field(key) == bad:
            return ScenarioError(src, f'parameters."{key}"', _thaw(value), exc.allowed)
    for key, value in point:
        if _norm_field(key).startswith(bad + "."):
            return ScenarioError(src, f'parameters."{key}"', _thaw(value), what)
    if spec.t_final is not None and bad == "time.t_final":
        return ScenarioError(src, "t_final", spec.t_final, exc.allowed)
    if len(point) == 1:
        key, value = point[0]
        return ScenarioError(src, f'parameters."{key}"', _thaw(value), f"gives an invalid scenario: {what}")
    if point:
        return ScenarioError(src, "parameters", {k: _thaw(v) for k, v in point},
                             f"this combination gives an invalid scenario: {what}")
    return ScenarioError(src, "scenario", spec.scenario, f"gives an invalid scenario: {what}")


def _label(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, tuple):
        return "_".join(_label(x) for x in v)
    return repr(v) if isinstance(v, float) else str(v)


def _run_names(spec: SweepSpec) -> list[str]:
    """A stable folder name per point, e.g. ``c_star=10.0,sensing_range=1.5,seed=0``."""
    keys = [k for k, _ in spec.parameters]
    short = [k.rsplit(".", 1)[-1] for k in keys]
    labels = short if len(set(short)) == len(short) and "seed" not in short else keys
    named = []
    for point, seed in spec.points:
        raw = ",".join([f"{lab}={_label(v)}" for lab, (_, v) in zip(labels, point)] + [f"seed={seed}"])
        digest = hashlib.sha1(json.dumps([[k, _thaw(v)] for k, v in point] + [seed]).encode()).hexdigest()[:10]
        name = _UNSAFE_NAME.sub("_", raw)
        named.append((f"{name[:100]}-{digest}" if len(name) > 120 else name, digest))
    if len({n for n, _ in named}) < len(named):  # two values that read the same once made file-safe
        return [f"{n}-{d}" for n, d in named]
    return [n for n, _ in named]


def sweep_to_toml(spec: SweepSpec) -> str:
    """The resolved sweep (ranges expanded, scenario path absolute) as a sweep file :func:`load_sweep` reads."""
    lines = ["# the resolved sweep this folder holds (written by taichi-cov sweep; a re-run must match it)",
             f"scenario = {_toml_value(spec.scenario)}", f"seeds = {_toml_value(list(spec.seeds))}"]
    if spec.t_final is not None:
        lines.append(f"t_final = {_toml_value(spec.t_final)}")
    lines += [f"arch = {_toml_value(spec.arch)}", f"workers = {spec.workers}", f"cpus_per_task = {spec.cpus_per_task}",
              "", "[parameters]"]
    lines += [f"{_toml_value(k)} = {_toml_value(list(v))}" for k, v in spec.parameters]
    return "\n".join(lines) + "\n"


def prepare_sweep_dir(path: str | Path, spec: SweepSpec, force: bool = False) -> Path:
    """Create or reuse the sweep's folder: a non-empty one must hold this same sweep, unless ``force``."""
    from .results import LOCK_NAME, atomic_write_bytes, prepare_out_dir

    p = Path(path)
    base_toml = to_toml(load_scenario(spec.scenario))
    reuse = p.is_dir() and any(e.name != LOCK_NAME for e in p.iterdir())  # the CLI's claim is not content
    if reuse and not force:
        why = _other_sweep(p, spec, base_toml)
        if why:
            raise FileExistsError(f"--out {p}: {why}; use --force to start over or choose another --out")
    prepare_out_dir(p, force=True)
    if not reuse or force:
        atomic_write_bytes(p / SWEEP_FILE, sweep_to_toml(spec).encode())
        atomic_write_bytes(p / BASE_FILE, base_toml.encode())
    return p


def _other_sweep(p: Path, spec: SweepSpec, base_toml: str) -> str:
    """Why the non-empty folder ``p`` is not a folder of this sweep ('' if it is)."""
    if not (p / SWEEP_FILE).is_file() or not (p / BASE_FILE).is_file():
        return f"exists, is not empty and is not a sweep folder (no {SWEEP_FILE} and {BASE_FILE})"
    try:
        there = tomllib.loads((p / SWEEP_FILE).read_text(encoding="utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError):
        return f"its {SWEEP_FILE} is not a readable sweep file"
    here = tomllib.loads(sweep_to_toml(spec))
    for key in SWEEP_KEYS:  # parameters in order: their order names the run folders
        a, b = there.get(key), here.get(key)
        if key not in EXECUTION_KEYS and (a != b or (key == "parameters" and list(a or {}) != list(b or {}))):
            return f"holds another sweep ({key} = {a!r} there, {b!r} here)"
    if (p / BASE_FILE).read_text(encoding="utf-8") != base_toml:
        return f"holds a sweep of another version of the scenario ({BASE_FILE} differs from {spec.scenario})"
    return ""


# each run happens in a process of its own: a fresh Taichi runtime on the run's arch and thread count

def _sweep_one(sc: Scenario, arch: str, threads: int) -> dict:
    """Run one scenario to its t_final in this process; never raises: a failure is returned with its error."""
    try:
        import taichi as ti

        from .simulation import Simulation

        with Simulation(sc, arch=arch, threads=threads) as sim:
            res = sim.run(sc.t_final)
        return {"status": "ok", "result": res, "threads": threads, "pid": os.getpid(),
                "taichi_threads": ti.lang.impl.current_cfg().cpu_max_num_threads}
    except Exception as exc:  # noqa: BLE001 - one failed run is a row of the table, not the end of the sweep
        return _failure(exc, traceback.format_exc())


def _ray_sweep_one(sc: Scenario, arch: str) -> dict:
    """The Ray task: Taichi gets as many threads as the CPUs Ray gave it (Taichi ignores OMP_NUM_THREADS)."""
    import ray

    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 1)
    return _sweep_one(sc, arch, max(1, int(cpus)))


def _failure(exc: BaseException, tb: str = "", prefix: str = "") -> dict:
    first = (str(exc).strip().splitlines() or [""])[0]
    return {"status": "failed", "error": f"{prefix}{type(exc).__name__}: {first}", "traceback": tb}


def _run_local(todo: list[SweepRun], spec: SweepSpec):
    """(run, outcome) as runs finish, ``workers`` spawned processes at a time, one process per run."""
    if not todo:
        return
    fresh = {"max_tasks_per_child": 1} if sys.version_info >= (3, 11) else {}
    ex = ProcessPoolExecutor(max_workers=min(spec.workers, len(todo)), mp_context=_SPAWN, **fresh)
    try:
        futures = {ex.submit(_sweep_one, r.scenario, spec.arch, spec.cpus_per_task): r for r in todo}
        for fut in as_completed(futures):
            try:
                outcome = fut.result()
            except Exception as exc:  # noqa: BLE001 - e.g. the worker process died
                outcome = _failure(exc, prefix="worker process: ")
            yield futures[fut], outcome
    except BaseException:  # Ctrl-C or an error writing results: drop the runs not started, do not wait
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown()


def _require_ray():
    try:
        import ray
    except ImportError:
        raise TaichiCovError("--backend ray needs Ray: pip install -e '.[distributed]'") from None
    return ray


def _run_ray(todo: list[SweepRun], spec: SweepSpec, address: str | None):
    """(run, outcome) as Ray tasks finish: one task per run in a fresh worker process (``max_calls=1``)."""
    if not todo:
        return
    ray = _require_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    pending: dict = {}
    try:
        nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
        most_cpus = max((r.get("CPU", 0) for r in nodes), default=0)
        if most_cpus < spec.cpus_per_task:
            raise ScenarioError(spec.source, "cpus_per_task", spec.cpus_per_task,
                                f"must be <= the CPUs of the Ray cluster's largest node ({most_cpus:g})")
        gpus = 1 if spec.arch in GPU_ARCHS else 0
        if gpus and max((r.get("GPU", 0) for r in nodes), default=0) < 1:
            raise ScenarioError(spec.source, "arch", spec.arch, "asks one GPU per Ray task, but the Ray cluster "
                                "has no GPU (use cpu)")
        task = ray.remote(num_cpus=spec.cpus_per_task, num_gpus=gpus, max_calls=1)(_ray_sweep_one)
        pending = {task.remote(r.scenario, spec.arch): r for r in todo}
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            run = pending.pop(ref)
            try:
                outcome = ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - e.g. the worker died
                outcome = _failure(exc, prefix="Ray task: ")
            yield run, outcome
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


def _finished(d: Path, sc: Scenario) -> dict | None:
    """The summary of a complete earlier run of exactly this scenario in ``d``, else None."""
    s, t = d / "summary.json", d / "scenario.toml"
    if not (s.is_file() and t.is_file()) or t.read_text(encoding="utf-8") != to_toml(sc):
        return None
    return json.loads(s.read_text(encoding="utf-8"))


def _record(run: SweepRun, status: str, summary: dict | None = None, error: str = "", **extra) -> dict:
    return {"run": run.name, "parameters": {k: _thaw(v) for k, v in run.parameters}, "seed": run.seed,
            "status": status, "error": error, **extra, "summary": summary}


def _store(out: Path, run: SweepRun, outcome: dict) -> dict:
    """Write a finished run's results folder (complete or not at all) and return its table record."""
    if outcome["status"] != "ok":
        return _record(run, "failed", error=outcome["error"], traceback=outcome.get("traceback", ""))
    res = outcome["result"]
    tmp, dest = out / f".{run.name}.partial", out / run.name
    if tmp.exists():
        shutil.rmtree(tmp)
    res.save(tmp, force=True, plots=False)
    if dest.exists():  # an incomplete or --force'd earlier run of this point
        shutil.rmtree(dest)
    os.replace(tmp, dest)
    return _record(run, "ok", res.summary, threads=outcome["threads"], taichi_threads=outcome["taichi_threads"],
                   pid=outcome["pid"])


def run_sweep(spec: SweepSpec, out_dir: str | Path, backend: str = "local", address: str | None = None,
              force: bool = False, log=None) -> list[dict]:
    """Run every point of ``spec``; write each run's folder, ``sweep.csv`` and ``sweep.json`` into ``out_dir``.

    Every combination is validated before any work starts. A run that fails is recorded with status
    "failed" and its error and does not stop the others. A run whose results already exist (same
    scenario) is read back with status "skipped" unless ``force``. Returns one record per run, in grid
    order: ``run``, ``parameters``, ``seed``, ``status``, ``error``, ``summary``.
    """
    if backend not in BACKENDS:
        raise TaichiCovError(f"--backend = {backend!r}: must be one of {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise TaichiCovError(f"--address = {address!r}: only with --backend ray")
    runs = sweep_runs(spec)
    if backend == "ray":
        _require_ray()
    out = prepare_sweep_dir(out_dir, spec, force)
    log = log or (lambda msg: None)
    records: dict[str, dict] = {}
    todo = []
    for r in runs:
        summary = None if force else _finished(out / r.name, r.scenario)
        if summary is None:
            todo.append(r)
        else:
            records[r.name] = _record(r, "skipped", summary)
    if records:
        log(f"{len(records)} of {len(runs)} runs already done in {out}: skipped")
    execute = _run_ray(todo, spec, address) if backend == "ray" else _run_local(todo, spec)
    try:
        for k, (run, outcome) in enumerate(execute, 1):
            rec = records[run.name] = _store(out, run, outcome)
            how = rec["error"] if rec["status"] == "failed" else f"{rec['summary']['wall_seconds']:.1f} s wall"
            log(f"[{k}/{len(todo)}] {run.name}: {rec['status']} ({how})")
    finally:  # the table, even when interrupted: runs not reached are listed as "not run"
        rows = [records.get(r.name) or _record(r, "not run") for r in runs]
        write_sweep_tables(out, spec, rows)
    return rows


def _figures(summary: dict | None) -> dict:
    if not summary:
        return {k: None for k in FIGURES}
    tt = summary.get("time_to", {})
    er, cf = tt.get("error_reduction", {}), tt.get("covered_fraction", {})
    return {"error_reduction": summary["error_reduction"], "covered_fraction": summary["covered_fraction"],
            "collisions": summary["collisions"], "strandings": len(summary.get("strandings", [])),
            "t_error_reduction_0.5": er.get("0.5"), "t_error_reduction_0.9": er.get("0.9"),
            "t_covered_0.5": cf.get("0.5"), "t_covered_0.9": cf.get("0.9"),
            "wall_seconds": summary["wall_seconds"]}


def sweep_rows(records: list[dict]) -> list[dict]:
    """Flat table rows: run, parameter values, seed, status, error and the main summary figures."""
    rows = []
    for rec in records:
        params = {k: (json.dumps(v) if isinstance(v, list) else v) for k, v in rec["parameters"].items()}
        rows.append({"run": rec["run"], **params, "seed": rec["seed"], "status": rec["status"],
                     "error": rec["error"], **_figures(rec["summary"])})
    return rows


def write_sweep_tables(out: Path, spec: SweepSpec, records: list[dict]) -> None:
    """``sweep.csv`` (one flat row per run) and ``sweep.json`` (the resolved sweep and every record)."""
    import io

    from .results import atomic_write_bytes

    rows = sweep_rows(records)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_bytes(out / "sweep.csv", buf.getvalue().encode())
    sweep = {**asdict(spec), "parameters": {k: _thaw(v) for k, v in spec.parameters}, "seeds": list(spec.seeds)}
    doc = {"sweep": sweep, "runs": records}
    atomic_write_bytes(out / "sweep.json", (json.dumps(doc, indent=2) + "\n").encode())


def format_sweep_table(records: list[dict]) -> str:
    """A compact text table of a sweep (one line per run), failed runs' errors below it."""
    def pct(v):
        return "—" if v is None else f"{100 * v:.1f}%"

    def num(v, fmt="{:.0f}"):
        return "—" if v is None else fmt.format(v)

    head = ["run", "status", "E red.", "covered", "collisions", "strandings", "t50 E [s]", "t90 E [s]", "wall [s]"]
    body = []
    for r in sweep_rows(records):
        body.append([r["run"], r["status"], pct(r["error_reduction"]), pct(r["covered_fraction"]),
                     num(r["collisions"]), num(r["strandings"]), num(r["t_error_reduction_0.5"], "{:.1f}"),
                     num(r["t_error_reduction_0.9"], "{:.1f}"), num(r["wall_seconds"], "{:.1f}")])
    widths = [max(len(row[c]) for row in [head] + body) for c in range(len(head))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in [head] + body]
    lines += [f"failed: {r['run']}: {r['error']}" for r in records if r["status"] == "failed"]
    return "\n".join(lines)


def comparable(summary: dict) -> dict:
    """A summary without its wall-clock figures (what identical seeds must reproduce exactly)."""
    return {k: v for k, v in summary.items() if k not in WALL_CLOCK_KEYS}
