"""Sweep files: a scenario, seeds and parameter values, read and validated into every run's scenario.

A sweep is every combination of its ``[parameters]`` values times every seed; each combination is
built as a scenario (through :mod:`taichi_cov.scenario`) and validated before any run starts.
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..scenario.loading import unknown_key
from ..step.arch import ARCHS
from ..errors import ScenarioError
from ..scenario import (Scenario, builtin_names, load_scenario, number, read_toml, scenario_data,
                        scenario_from_dict, toml_dumps)

SWEEP_KEYS = ("scenario", "seeds", "t_final", "arch", "workers", "cpus_per_task", "parameters")
EXECUTION_KEYS = ("workers", "cpus_per_task")  #: how a sweep runs, not what it computes: may change on a re-run
MAX_RUNS = 10_000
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
    data = read_toml(p)
    for key in data:
        if key not in SWEEP_KEYS:
            raise ScenarioError(src, key, data[key], unknown_key(key, SWEEP_KEYS))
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
        t_final = number(src, "t_final", t_final)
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
        span = range(start, stop, step)  # counted before it is expanded (issue 24: a billion seeds)
        try:
            count = len(span)
        except OverflowError:  # more than sys.maxsize
            count = MAX_RUNS + 1
        if not 1 <= count <= MAX_RUNS:
            raise ScenarioError(src, "seeds", value, f"must give between 1 and {MAX_RUNS} seeds (gives "
                                f"{count if count <= MAX_RUNS else 'more'})")
        seeds = list(span)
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
    number(src, f"{field}.start", start)
    number(src, f"{field}.stop", stop)
    if "num" in spec:
        num = _int_in(src, f"{field}.num", spec["num"], 1, MAX_RUNS)
        vals = [start] if num == 1 else [start + k * (stop - start) / (num - 1) for k in range(num - 1)] + [stop]
        ints = isinstance(start, int) and isinstance(stop, int)
    else:
        step = spec["step"]
        if number(src, f"{field}.step", step) == 0:
            raise ScenarioError(src, f"{field}.step", step, "must not be 0")
        ratio = (stop - start) / step
        n = math.ceil(ratio - 1e-9) if math.isfinite(ratio) else MAX_RUNS + 1  # counted before it is expanded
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
    base_data = scenario_data(base)
    found: dict = {}
    reach: dict = {}  # (domain, spacing) -> R_D: each grid checked once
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
            _check_runnable(sc, reach)
        except ScenarioError as exc:
            raise _point_error(spec, point, exc) from None
        runs.append(SweepRun(name, point, seed, sc))
    return runs


def _check_runnable(sc: Scenario, reach: dict) -> None:
    """What a run checks on starting, checked for every run before the first starts (deviation 94): its
    grid fits in memory and a hybrid team is within Theorem 4's bound (a sweep has no allow_unsafe)."""
    from ..domain import MemoryLimitError, check_memory
    from ..scenario import check_team_bound
    from ..scenario.schema import domain_reach

    key = (repr(sc.domain), sc.spacing)
    if key not in reach:
        try:
            check_memory(sc)
        except MemoryLimitError as exc:
            why = str(exc).removeprefix(f"{sc.source}: grid.spacing = {list(sc.spacing)} ")
            raise ScenarioError(sc.source, "grid.spacing", list(sc.spacing), why) from None
        reach[key] = domain_reach(sc) if sc.protocol == "hybrid" else None
    check_team_bound(sc, R_D=reach[key], how="a sweep runs no team beyond it (a smaller team, a smaller domain)")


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
    from ..errors import PluginError
    from ..control.registry import find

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




def sweep_doc(spec: SweepSpec) -> dict[str, Any]:
    """The resolved sweep (ranges expanded, scenario path absolute) as the table a sweep file parses to."""
    doc: dict[str, Any] = {"scenario": spec.scenario, "seeds": list(spec.seeds)}
    if spec.t_final is not None:
        doc["t_final"] = spec.t_final
    doc.update(arch=spec.arch, workers=spec.workers, cpus_per_task=spec.cpus_per_task,
               parameters={k: _thaw(v) for k, v in spec.parameters})
    return doc


def sweep_to_toml(spec: SweepSpec) -> str:
    """:func:`sweep_doc` as a sweep file :func:`load_sweep` reads."""
    return ("# the resolved sweep this folder holds (written by taichi-cov sweep; a re-run must match it)\n"
            + toml_dumps(sweep_doc(spec)))
