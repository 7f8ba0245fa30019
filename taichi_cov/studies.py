"""Scaling studies and parameter sweeps: many short simulations, one per grid point.

Every point runs in its own worker process (Taichi's runtime is per process and an arch is
fixed at start-up), serially by default so timings do not disturb each other, or on Ray
(``executor = "ray"``) to spread points over a cluster.
"""
from __future__ import annotations

import csv
import itertools
import json
import math
import tomllib
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from .errors import ScenarioError
from .scenario import AgentSpec, DomainSpec, Scenario, load_scenario, validate

AXES = ("radius", "spacing", "agents", "arch")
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
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ScenarioError(src, "(file)", src, "does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(src, "(file)", "", f"is not valid TOML: {exc}") from None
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
        if a not in ("cpu", "cuda", "vulkan", "auto"):
            raise ScenarioError(s, "arch", a, "must be cpu, cuda, vulkan or auto")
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
                                "needs Ray installed (pip install 'taichi-cov[sweep]')") from None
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


# ----------------------------------------------------------------------------- seed / parameter sweeps

WALL_CLOCK_KEYS = ("wall_seconds", "real_time_factor", "controllers")


def _sweep_one(scenario_path: str, seed: int, t_final: float | None, out_dir: str | None) -> dict:
    from .simulation import Simulation

    sc = load_scenario(scenario_path).with_overrides(seed=int(seed))
    if t_final is not None:
        sc = sc.with_overrides(t_final=float(t_final))
    with Simulation(sc) as sim:
        res = sim.run(sc.t_final)
    if out_dir is not None:
        res.save(Path(out_dir) / f"seed-{seed}", force=True, plots=False)
    return res.summary


def run_sweep(scenario: str, seeds: list[int], executor: str = "process", t_final: float | None = None,
              out_dir: str | Path | None = None, workers: int = 1) -> list[dict]:
    """One full run per seed; each in a fresh process ("process", ``workers`` at a time) or a Ray task."""
    load_scenario(scenario)  # refuse a bad scenario before any work starts
    out = None if out_dir is None else str(out_dir)
    if executor == "ray":
        try:
            import ray
        except ImportError:
            raise ScenarioError(str(scenario), "executor", "ray",
                                "needs Ray installed (pip install 'taichi-cov[sweep]')") from None
        ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(_sweep_one)
        return ray.get([remote.remote(str(scenario), s, t_final, out) for s in seeds])
    if executor != "process":
        raise ScenarioError(str(scenario), "executor", executor, 'must be "process" or "ray"')
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=_SPAWN) as ex:
        return list(ex.map(_sweep_one, [str(scenario)] * len(seeds), seeds, [t_final] * len(seeds),
                           [out] * len(seeds)))


def comparable(summary: dict) -> dict:
    """A summary without its wall-clock figures (what identical seeds must reproduce exactly)."""
    return {k: v for k, v in summary.items() if k not in WALL_CLOCK_KEYS}
