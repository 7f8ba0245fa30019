"""Running a sweep: one fresh process per run (local or Ray), or per batch of runs of one layout (deviation
103: :mod:`.batch`), each run's folder, one table of them all.

Runs that finish are written whole (``<run>/``, via a temporary folder); ``sweep.csv`` and
``sweep.json`` are written when the sweep ends, however it ends: on Ctrl-C the workers are
killed at once and the table lists what finished (the rest ``not run``).
"""
from __future__ import annotations

import json
import os
import shutil
import traceback
from dataclasses import asdict
from pathlib import Path

from ..step.arch import GPU_ARCHS
from ..errors import ScenarioError, TaichiCovError
from ..files.results import atomic_write_bytes, prepare_out_dir
from ..scenario import Scenario, load_scenario, read_toml, to_toml
from .runner import BACKENDS, out_of_resources, require_ray, run_tasks
from .sweep_spec import EXECUTION_KEYS, SWEEP_KEYS, SweepRun, SweepSpec, _thaw, sweep_doc, sweep_runs, sweep_to_toml
from .batch import batch_groups, run_batch
from .montecarlo import coverage_bands, format_statistics, seed_statistics
from .tables import to_csv, to_json

WALL_CLOCK_KEYS = ("wall_seconds", "real_time_factor", "wall_breakdown", "controllers")
SWEEP_FILE, BASE_FILE = "sweep.toml", "base_scenario.toml"
FIGURES = ("error_reduction", "covered_fraction", "sensed_fraction", "collisions", "strandings",
           "t_error_reduction_0.5", "t_error_reduction_0.9", "t_covered_0.5", "t_covered_0.9", "t_sensed_0.5",
           "t_sensed_0.9", "wall_seconds", "t_error_reduction_0.8", "t_covered_0.8", "safety_interventions",
           "min_pair_distance", "agents_lost", "dropout_intervals", "t_sensed_0.8")
STATS_FILE, BAND_FILE = "sweep_stats.csv", "sweep_band.png"


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C during a sweep, after the workers were stopped and the tables written; ``rows`` as written."""

    def __init__(self, rows: list[dict]) -> None:
        super().__init__("sweep interrupted")
        self.rows = rows


def prepare_sweep_dir(path: str | Path, spec: SweepSpec, force: bool = False) -> Path:
    """Create or reuse the sweep's folder: a non-empty one must hold this same sweep, unless ``force``."""
    from ..files.results import LOCK_NAME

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
        there = read_toml(p / SWEEP_FILE)
    except ScenarioError:
        return f"its {SWEEP_FILE} is not a readable sweep file"
    here = sweep_doc(spec)
    for key in SWEEP_KEYS:  # parameters in order: their order names the run folders
        a, b = there.get(key), here.get(key)
        if key not in EXECUTION_KEYS and (a != b or (key == "parameters" and list(a or {}) != list(b or {}))):
            return f"holds another sweep ({key} = {a!r} there, {b!r} here)"
    if (p / BASE_FILE).read_text(encoding="utf-8") != base_toml:
        return f"holds a sweep of another version of the scenario ({BASE_FILE} differs from {spec.scenario})"
    return ""


# each run happens in a process of its own: a fresh Taichi runtime on the run's arch and thread count


def sweep_one(sc: Scenario, arch: str, threads: int | None) -> dict:
    """Run one scenario to its t_final in this process; never raises: a failure is returned with its error.

    ``threads=None`` (a Ray task): Taichi gets as many threads as the CPUs Ray assigned the task
    (Taichi ignores the ``OMP_NUM_THREADS`` Ray sets).
    """
    try:
        import taichi as ti

        from ..step.simulation import Simulation

        if threads is None:
            import ray

            threads = max(1, int(ray.get_runtime_context().get_assigned_resources().get("CPU", 1)))
        with Simulation(sc, arch=arch, threads=threads) as sim:
            res = sim.run(sc.t_final)
        return {"status": "ok", "result": res, "threads": threads, "pid": os.getpid(),
                "taichi_threads": ti.lang.impl.current_cfg().cpu_max_num_threads}
    except Exception as exc:  # noqa: BLE001 - one failed run is a row of the table, not the end of the sweep
        if out_of_resources(exc):  # a loaded machine, not a bad run: the runner runs it again
            raise
        return _failure(exc, traceback.format_exc())


def _failure(exc: BaseException, tb: str = "", prefix: str = "") -> dict:
    first = (str(exc).strip().splitlines() or [""])[0]
    return {"status": "failed", "error": f"{prefix}{type(exc).__name__}: {first}", "traceback": tb}


def sweep_task(scenarios: list[Scenario], arch: str, threads: int | None) -> dict:
    """One task of a local sweep: one run (:func:`sweep_one`) or a batch of runs of one layout in this process
    (:func:`~taichi_cov.studies.batch.run_batch`, deviation 103): ``{"outcomes": [...]}`` (one per scenario), or a
    batch's ``{"status": "failed", ...}`` (its runs are then run alone)."""
    if len(scenarios) == 1:
        return {"status": "ok", "outcomes": [sweep_one(scenarios[0], arch, threads)]}
    return run_batch(scenarios, arch, threads)


def _execute(todo: list[SweepRun], tasks: list[list[int]], spec: SweepSpec, backend: str, address: str | None):
    """The runner over ``tasks`` (lists of indices into ``todo``): local processes (``workers`` at a time, each a
    run or a batch of runs) or one Ray task per run."""
    if backend == "local":
        return run_tasks(sweep_task, [([todo[k].scenario for k in t], spec.arch, spec.cpus_per_task) for t in tasks],
                         "local", workers=min(spec.workers, max(len(tasks), 1)))
    gpus = 1 if spec.arch in GPU_ARCHS else 0

    def check_cluster(nodes: list[dict]) -> None:
        most_cpus = max((r.get("CPU", 0) for r in nodes), default=0)
        if most_cpus < spec.cpus_per_task:
            raise ScenarioError(spec.source, "cpus_per_task", spec.cpus_per_task,
                                f"must be <= the CPUs of the Ray cluster's largest node ({most_cpus:g})")
        if gpus and max((r.get("GPU", 0) for r in nodes), default=0) < 1:
            raise ScenarioError(spec.source, "arch", spec.arch, "asks one GPU per Ray task, but the Ray cluster "
                                "has no GPU (use cpu)")

    return run_tasks(sweep_one, [(todo[t[0]].scenario, spec.arch, None) for t in tasks], "ray",
                     num_cpus=spec.cpus_per_task, num_gpus=gpus, address=address, check_cluster=check_cluster)


def _outcomes(fin, task: list[int], backend: str) -> list[dict] | None:
    """Each run's outcome of a finished task; None for a batch that failed (its runs are to be run alone)."""
    if fin.error is not None:  # the worker died or could not be read: every run of the task failed with it
        return [_failure(fin.error, fin.traceback, prefix="worker: ")] * len(task)
    if backend != "local":
        return [fin.value]
    if fin.value["status"] != "ok":
        return None
    return fin.value["outcomes"]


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
    res.save(tmp, force=True)
    if dest.exists():  # an incomplete or --force'd earlier run of this point
        shutil.rmtree(dest)
    os.replace(tmp, dest)
    return _record(run, "ok", res.summary, threads=outcome["threads"], taichi_threads=outcome["taichi_threads"],
                   pid=outcome["pid"], batch=outcome.get("batch", 1))


def run_sweep(spec: SweepSpec, out_dir: str | Path, backend: str = "local", address: str | None = None,
              force: bool = False, log=None, on_start=None, on_done=None, batch: int | None = None) -> list[dict]:
    """Run every point of ``spec``; write each run's folder, ``sweep.csv`` and ``sweep.json`` into ``out_dir``.

    Every combination is validated before any work starts. A run that fails is recorded with status
    "failed" and its error and does not stop the others. A run whose results already exist (same
    scenario) is read back with status "skipped" unless ``force``. Returns one record per run, in grid
    order: ``run``, ``parameters``, ``seed``, ``status``, ``error``, ``summary``. ``on_start(n_todo, n_runs)``
    is called once the runs to do are known, ``on_done(line)`` after each one finishes (progress bars).

    ``batch`` (local backend; deviation 103): runs that differ only in seed (or disturbances) run as batches of at
    most ``batch`` in one process each (:mod:`~taichi_cov.studies.batch`), each run bitwise its run alone; None
    (auto): batches of up to ``batch.AUTO_BATCH``, split evenly over the workers; 1: a process per run.
    """
    if backend not in BACKENDS:
        raise TaichiCovError(f"--backend = {backend!r}: must be one of {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise TaichiCovError(f"--address = {address!r}: only with --backend ray")
    if batch is not None and (isinstance(batch, bool) or not isinstance(batch, int) or batch < 1):
        raise TaichiCovError(f"--batch = {batch!r}: must be auto, off or an integer >= 1 (runs per batch at most)")
    if batch is not None and batch > 1 and backend != "local":
        raise TaichiCovError(f"--batch = {batch}: only with --backend local (a Ray task holds one run)")
    runs = sweep_runs(spec)
    if backend == "ray":
        require_ray()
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
    if on_start is not None:
        on_start(len(todo), len(runs))
    tasks = (batch_groups([r.scenario for r in todo], batch, spec.workers) if backend == "local"
             else [[k] for k in range(len(todo))])
    batched = sum(len(t) for t in tasks if len(t) > 1)
    if batched:
        log(f"{batched} runs of one layout in {sum(len(t) > 1 for t in tasks)} batch(es) of one process each")
    interrupted, execute, done = False, None, 0
    try:
        while tasks:
            execute, alone = _execute(todo, tasks, spec, backend, address), []
            for fin in execute:
                task = tasks[fin.index]
                outcomes = _outcomes(fin, task, backend)
                if outcomes is None:  # the batch could not be carried through: each of its runs alone
                    log(f"a batch of {len(task)} runs failed ({fin.value['error']}): running them one by one")
                    alone += [[k] for k in task]
                    continue
                for k, outcome in zip(task, outcomes):
                    run = todo[k]
                    rec = records[run.name] = _store(out, run, outcome)
                    done += 1
                    how = rec["error"] if rec["status"] == "failed" else f"{rec['summary']['wall_seconds']:.1f} s wall"
                    log(f"[{done}/{len(todo)}] {run.name}: {rec['status']} ({how})")
                    if on_done is not None:
                        on_done(f"{run.name}: {rec['status']}")
            tasks = alone
    except KeyboardInterrupt:
        interrupted = True
    finally:  # stop the workers now; then the table, even when interrupted: runs not reached are "not run"
        close = getattr(execute, "close", None)
        if close is not None:
            close()
        rows = [records.get(r.name) or _record(r, "not run") for r in runs]
        write_sweep_tables(out, spec, rows)
    if interrupted:
        raise SweepInterrupted(rows)
    return rows


def _figures(summary: dict | None) -> dict:
    if not summary:
        return {k: None for k in FIGURES}
    tt = summary.get("time_to", {})
    er, cf, sf = tt.get("error_reduction", {}), tt.get("covered_fraction", {}), tt.get("sensed_fraction", {})
    return {"error_reduction": summary["error_reduction"], "covered_fraction": summary["covered_fraction"],
            "sensed_fraction": summary.get("sensed_fraction"),
            "collisions": summary["collisions"], "strandings": len(summary.get("strandings", [])),
            "t_error_reduction_0.5": er.get("0.5"), "t_error_reduction_0.9": er.get("0.9"),
            "t_covered_0.5": cf.get("0.5"), "t_covered_0.9": cf.get("0.9"),
            "t_sensed_0.5": sf.get("0.5"), "t_sensed_0.9": sf.get("0.9"),
            "wall_seconds": summary["wall_seconds"], "t_error_reduction_0.8": er.get("0.8"),
            "t_covered_0.8": cf.get("0.8"), "safety_interventions": summary.get("safety_interventions"),
            "min_pair_distance": summary.get("min_pair_distance"),
            "agents_lost": len(summary.get("disturbances", {}).get("losses", [])),
            "dropout_intervals": summary.get("disturbances", {}).get("dropout_intervals", 0),
            "t_sensed_0.8": sf.get("0.8")}


def sweep_rows(records: list[dict]) -> list[dict]:
    """Flat table rows: run, parameter values, seed, status, error and the main summary figures."""
    rows = []
    for rec in records:
        params = {k: (json.dumps(v) if isinstance(v, list) else v) for k, v in rec["parameters"].items()}
        rows.append({"run": rec["run"], **params, "seed": rec["seed"], "status": rec["status"],
                     "error": rec["error"], **_figures(rec["summary"])})
    return rows


def write_sweep_tables(out: Path, spec: SweepSpec, records: list[dict]) -> None:
    """``sweep.csv`` (one flat row per run), ``sweep_stats.csv`` (each figure's distribution over the seeds of
    every parameter point), ``sweep.json`` (the resolved sweep, every record and the statistics) and, with two
    seeds or more, ``sweep_band.png`` (the band of coverage curves over seeds)."""
    rows = sweep_rows(records)
    atomic_write_bytes(out / "sweep.csv", to_csv(rows).encode())
    keys = [k for k, _ in spec.parameters]
    stats = seed_statistics(rows, keys)
    atomic_write_bytes(out / STATS_FILE, to_csv(stats).encode())
    sweep = {**asdict(spec), "parameters": {k: _thaw(v) for k, v in spec.parameters}, "seeds": list(spec.seeds)}
    atomic_write_bytes(out / "sweep.json", to_json({"sweep": sweep, "runs": records, "statistics": stats}).encode())
    if len(spec.seeds) > 1:
        bands = coverage_bands(out, records)
        if bands:
            from ..pictures.plots import plot_seed_band

            plot_seed_band(out / BAND_FILE, bands, title=f"{Path(spec.scenario).stem}: coverage over seeds")


def format_sweep_table(records: list[dict]) -> str:
    """A compact text table of a sweep (one line per run), failed runs' errors below it."""
    def pct(v):
        return "—" if v is None else f"{100 * v:.1f}%"

    def num(v, fmt="{:.0f}"):
        return "—" if v is None else fmt.format(v)

    head = ["run", "status", "E red.", "covered", "sensed", "collisions", "strandings", "t50 E [s]", "t90 E [s]", "wall [s]"]
    body = []
    for r in sweep_rows(records):
        body.append([r["run"], r["status"], pct(r["error_reduction"]), pct(r["covered_fraction"]),
                     pct(r["sensed_fraction"]),
                     num(r["collisions"]), num(r["strandings"]), num(r["t_error_reduction_0.5"], "{:.1f}"),
                     num(r["t_error_reduction_0.9"], "{:.1f}"), num(r["wall_seconds"], "{:.1f}")])
    widths = [max(len(row[c]) for row in [head] + body) for c in range(len(head))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in [head] + body]
    lines += [f"failed: {r['run']}: {r['error']}" for r in records if r["status"] == "failed"]
    keys = list(records[0]["parameters"]) if records else []
    if len({r["seed"] for r in records}) > 1:  # a Monte Carlo sweep: each figure's distribution over seeds
        stats = [s for s in seed_statistics(sweep_rows(records), keys) if s["figure"] in SHOWN_STATS]
        lines += ["", "over seeds (time-to figures over the runs that reached them: n/runs):",
                  format_statistics(stats, keys)]
    return "\n".join(lines)


SHOWN_STATS = ("t_error_reduction_0.5", "t_error_reduction_0.8", "t_error_reduction_0.9", "t_covered_0.5",
               "t_covered_0.8", "t_covered_0.9", "covered_fraction", "strandings", "collisions",
               "safety_interventions", "min_pair_distance", "agents_lost")


def comparable(summary: dict) -> dict:
    """A summary without its wall-clock figures (what identical seeds must reproduce exactly)."""
    return {k: v for k, v in summary.items() if k not in WALL_CLOCK_KEYS}
