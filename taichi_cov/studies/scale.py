"""Scaling studies of whole runs: step time (kernel / planning / other), peak memory, start-up and
checkpoint cost over a grid of radius, spacing, team size and arch.

A point is the base scenario with the protocol it names (hemisphere-10: the hybrid protocol, its
schedule, agents taking off from O) on a hemisphere of the point's radius and spacing, run from
t = 0 for ``t_final`` simulated seconds (:func:`.wholerun.measure_run`). A point with a team size
replaces the team by that many copies of the first agent on rings, all airborne, under the local
law (the protocol's schedule is the base scenario's). Every point runs in a fresh process of its
own (:mod:`.runner`), serially by default so timings and peak RSS do not disturb each other, or as
Ray tasks (``executor = "ray"``).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from ..scenario.loading import unknown_key
from ..step.arch import ARCHS
from geometry import portable as pm
from ..errors import ScenarioError
from ..domain import MemoryLimitError, check_memory
from ..scenario import AgentSpec, DomainSpec, Scenario, check_team_bound, load_scenario, read_toml, validate
from .runner import require_ray, run_all
from .sweep_spec import MAX_RUNS
from .tables import write_table

AXES = ("radius", "spacing", "agents", "arch")
EXECUTORS = ("process", "ray")


@dataclass(frozen=True)
class ScaleStudy:
    """A grid of (domain radius, grid spacing, number of agents, arch) values to time."""

    base: str = "hemisphere-10"  #: built-in scenario name or path the points start from
    t_final: float = 120.0  #: simulated seconds per point (the first step, which compiles, is not timed)
    radius: tuple[float, ...] = ()  #: hemisphere radii R_D [m]; empty: the base scenario's
    spacing: tuple[float, ...] = ()  #: grid spacings [m]; empty: the base scenario's
    agents: tuple[int, ...] = ()  #: team sizes; empty: the base scenario's
    arch: tuple[str, ...] = ("cpu",)  #: Taichi backends
    allow_unsafe: bool = False  #: run points whose team exceeds Theorem 4's bound (eq. 40) for their radius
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
    data = read_toml(p)
    allowed = {f.name for f in fields(ScaleStudy)} - {"source"}
    for key in data:
        if key not in allowed:
            raise ScenarioError(src, key, data[key], unknown_key(key, sorted(allowed)))
    kw = dict(data)
    for key in ("radius", "spacing", "agents", "arch"):
        if key in kw:
            v = kw[key]
            if not isinstance(v, list) or not v:
                raise ScenarioError(src, key, v, "must be a non-empty list")
            if len(v) > MAX_RUNS:  # counted before a value is read (docs/deviations.md 92)
                raise ScenarioError(src, key, f"<{len(v)} values>", f"at most {MAX_RUNS} values (a sweep's run cap)")
            kw[key] = tuple(v)
    points = math.prod(len(kw.get(k) or (None,)) for k in ("radius", "spacing", "agents")) * len(kw.get("arch", ("cpu",)))
    if points > MAX_RUNS:  # the grid's points counted before any is built
        raise ScenarioError(src, "(points)", points, f"the study's lists give {points} points; at most {MAX_RUNS}")
    st = ScaleStudy(**kw, source=src)
    _check_study(st)
    return st


def _check_study(st: ScaleStudy) -> None:
    s = st.source
    if isinstance(st.t_final, bool) or not isinstance(st.t_final, (int, float)) or not 0 < st.t_final < 1e7:
        raise ScenarioError(s, "t_final", st.t_final, "must be a number of simulated seconds in (0, 1e7)")
    if not isinstance(st.allow_unsafe, bool):
        raise ScenarioError(s, "allow_unsafe", st.allow_unsafe, "must be true or false")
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
    if st.executor not in EXECUTORS:
        raise ScenarioError(s, "executor", st.executor, 'must be "process" or "ray"')
    base = load_scenario(st.base)
    for k, pt in enumerate(st.points, 1):  # every point must be runnable before any work starts (deviation 94)
        try:
            sc = scenario_variant(base, pt["radius"], pt["spacing"], pt["agents"])
            check_team_bound(sc, st.allow_unsafe, how="set allow_unsafe = true in the study to run it anyway")
            check_memory(sc)
        except (ScenarioError, MemoryLimitError) as exc:
            raise ScenarioError(s, "points", point_label(pt), f"point {k} of {len(st.points)} gives a scenario "
                                f"that cannot run: {exc}") from None


def point_label(pt: dict) -> dict:
    """A point's set values (its axes given in the study), for messages."""
    return {a: v for a, v in pt.items() if v is not None}


def _ring_positions(n: int, R_D: float, z: float) -> list[tuple[float, float, float]]:
    """n start positions on concentric rings inside a hemisphere of radius R_D, at height z."""
    out: list[tuple[float, float, float]] = []
    ring = 1
    while len(out) < n:
        r = R_D * 0.7 * ring / (1 + math.ceil(math.sqrt(n)))
        k = min(n - len(out), 6 * ring)
        s, c = pm.sincos(2 * math.pi * np.arange(k) / k)  # not libm's: the same positions everywhere (issue 34)
        out += [(r * float(c[j]), r * float(s[j]), z) for j in range(k)]
        ring += 1
    return out


def scenario_variant(base: Scenario, radius: float | None, spacing: float | None, agents: int | None) -> Scenario:
    """The base scenario on a hemisphere of ``radius`` with grid ``spacing``; with ``agents``, that many copies
    of its first agent on rings, all airborne under the local law."""
    dom = base.domain if radius is None else DomainSpec(kind="hemisphere", radius=float(radius))
    R_D = dom.radius if dom.kind == "hemisphere" else max(dom.size)
    sp = base.spacing if spacing is None else (float(spacing),) * 3
    changes = {"domain": dom, "spacing": sp}
    if agents is not None:
        n = int(agents)
        template: AgentSpec = base.agents[0]
        z = min(0.25 * R_D, template.sensing_range)
        changes["agents"] = tuple(replace(template, position=p, yaw=float(pm.atan2(p[1], p[0])))
                                  for p in _ring_positions(n, R_D, z))
        changes["protocol"] = "local"
    n = len(changes.get("agents", base.agents))
    sc = replace(base, **changes, name=f"{base.name}-R{R_D:g}-h{sp[0]:g}-N{n}")
    validate(sc)
    return sc


def measure_point(base: str, point: dict, t_final: float, allow_unsafe: bool = False,
                  seed: int | None = None) -> dict:
    """One whole run of the point in this process (see :func:`.wholerun.measure_run`; ``seed``: the base's if None)."""
    from .wholerun import measure_run

    sc = scenario_variant(load_scenario(base), point["radius"], point["spacing"], point["agents"])
    if seed is not None:
        sc = sc.with_overrides(seed=seed)
    row = measure_run(sc, None, None, t_final, arch=point["arch"], allow_unsafe=allow_unsafe)
    return {**point, **row, "arch_used": row.get("arch", point["arch"]),
            "real_time_factor": sc.dt / (1e-3 * row["step_ms"])}


def _run_points(st: ScaleStudy, seed: int | None = None, on_done=None, on_fail=None) -> list[dict]:
    tasks = [(st.base, p, st.t_final, st.allow_unsafe, seed) for p in st.points]
    if st.executor == "ray":
        try:
            require_ray()
        except Exception:  # noqa: BLE001 - restated for the study file's field
            raise ScenarioError(st.source, "executor", "ray",
                                "needs Ray installed (pip install -e '.[distributed]')") from None
        return run_all(measure_point, tasks, "ray", on_done=on_done, on_fail=on_fail)
    return run_all(measure_point, tasks, "local", workers=1, on_done=on_done, on_fail=on_fail)  # serial: timings must not disturb each other


def fit_slope(x, y) -> float:
    """Slope of log y against log x (least squares), NaN with fewer than two distinct x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = (x > 0) & (y > 0)
    if len(np.unique(x[ok])) < 2:
        return float("nan")
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])



def run_study(st: ScaleStudy, out_dir: str | Path, force: bool = False, seed: int | None = None,
              on_done=None, log=None) -> dict:
    """Run every point and write ``scale.csv``, ``scale.json`` and log-log plots into ``out_dir``.

    ``seed``: every point's (default the base scenario's); ``on_done(index, row)`` as each point finishes.
    A point that fails ends the study with its error; the points finished before it are written first
    (``scale.csv``, and ``scale.json`` with ``"complete": false`` and the failed point), and ``log(line)``
    says so (deviation 94)."""
    from ..files.results import prepare_out_dir

    out = prepare_out_dir(out_dir, force)
    done: dict[int, dict] = {}

    def keep(k: int, row: dict) -> None:
        done[k] = row
        if on_done is not None:
            on_done(k, row)

    def lost(k: int, exc: BaseException) -> None:
        pts = st.points
        first = (str(exc).strip().splitlines() or [""])[0]
        failed = {"index": k, "point": point_label(pts[k]), "error": f"{type(exc).__name__}: {first}"}
        rows = [done[i] for i in sorted(done)]
        if rows:
            write_table(out / "scale.csv", rows)
            write_table(out / "scale.json", rows, doc={"study": asdict(st), "points": rows, "complete": False,
                                                      "failed": failed})
        if log is not None:
            log(f"point {k + 1} of {len(pts)} ({point_label(pts[k])}) failed; "
                + (f"the {len(rows)} finished point(s) are in {out / 'scale.csv'}" if rows
                   else "no point had finished"))

    rows = _run_points(st, seed, keep, lost)
    write_table(out / "scale.csv", rows)
    slopes = {}
    axis_x = {"radius": "domain_voxels", "spacing": "domain_voxels", "agents": "agents"}
    for axis, xkey in axis_x.items():
        if len(getattr(st, axis)) < 2:
            continue
        sel = _along(rows, st, axis)
        x = [r[xkey] for r in sel]
        slopes[axis] = {y: fit_slope(x, [r[y] for r in sel]) for y in _SLOPED}
    summary = {"study": asdict(st), "points": rows, "slopes": slopes}
    write_table(out / "scale.json", rows, doc=summary)
    _plot(rows, slopes, axis_x, st, out)
    return summary


def slope_against(axis: str) -> str:
    """What ``axis``'s slopes are fitted against: the domain voxels for radius and spacing (the work a step
    does grows with them, not with R_D or h themselves), the team size for agents."""
    return "domain voxels" if axis in ("radius", "spacing") else "agents"


_SLOPED = ("step_ms", "planning_ms", "memory_bytes", "peak_rss", "startup_s")


def _along(rows: list[dict], st: ScaleStudy, axis: str) -> list[dict]:
    """The rows that vary only ``axis``, the other axes held at their first value."""
    pts = st.points
    first = pts[0]
    return [r for r, p in zip(rows, pts) if all(p[a] == first[a] for a in AXES if a != axis)]


def _plot(rows, slopes, axis_x, st, out: Path) -> None:
    import matplotlib.pyplot as plt

    for axis, xkey in axis_x.items():
        if axis not in slopes:
            continue
        fig = scale_figure(rows, slopes, axis, xkey, st)
        fig.savefig(out / f"scale_{axis}.png", dpi=100)
        plt.close(fig)


def _short(x: float) -> str:
    """3 significant digits, short exponents: 0.125, 350, 1.68e4."""
    if x == 0 or 1e-2 <= abs(x) < 1e4:
        return f"{x:.3g}"
    e = int(math.floor(math.log10(abs(x))))
    return f"{x / 10 ** e:.3g}e{e}"


def _log_ticks(ax_axis, values) -> None:
    """Ticks at measured values at least a quarter of the axis's decades apart, no minor labels: no overlap."""
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    v = np.unique(np.asarray([x for x in values if x > 0], float))
    keep: list[float] = []
    if len(v):
        gap = max(np.log10(v[-1] / v[0]), 0.3) / 4
        for x in v:
            if not keep or np.log10(x / keep[-1]) >= gap:
                keep.append(float(x))
    ax_axis.set_major_locator(FixedLocator(keep))
    ax_axis.set_major_formatter(lambda x, pos: _short(x))
    ax_axis.set_minor_locator(NullLocator())
    ax_axis.set_minor_formatter(NullFormatter())


def scale_figure(rows, slopes, axis: str, xkey: str, st):
    """One axis's figure: whole step time, peak RSS and start-up against the axis, log-log, with the slopes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
    for ax, (ykey, label, unit) in zip(axes, (("step_ms", "whole step [ms]", 1.0),
                                              ("peak_rss", "peak RSS [MiB]", 2.0 ** -20),
                                              ("startup_s", "start-up [s]", 1.0))):
        sel = _along(rows, st, axis)
        xs, ys = [r[xkey] for r in sel], [r[ykey] * unit for r in sel]
        ax.loglog(xs, ys, "o-")
        _log_ticks(ax.xaxis, xs)
        _log_ticks(ax.yaxis, ys)
        ax.set_xlabel(f"{slope_against(axis)} (varying {axis})" if xkey == "domain_voxels" else "agents")
        ax.set_ylabel(label)
        ax.set_title(f"log-log slope against {slope_against(axis)}: {slopes[axis][ykey]:.2f}")
        ax.grid(alpha=0.3, which="both")
    fig.suptitle(f"scaling with {axis} (base {st.base})")
    return fig
