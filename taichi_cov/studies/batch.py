"""Monte Carlo in one process (issue 32, item 5; deviation 103): a sweep's runs that differ only in their seeds
(or their disturbances) run as one batch of simulations on slabs of one coverage field, stepped together.

Runs of one layout (the same scenario but for ``seed`` and ``[disturbances]``) are grouped (:func:`batch_groups`);
each group, in chunks of at most ``batch`` runs, is one task of the sweep's runner: one spawned process compiles
the kernels once, builds one field of B environments (:func:`taichi_cov.step.teams.batch_field`) and steps
the B simulations with :func:`taichi_cov.step.teams.step_teams`, whose every step is each simulation's step
alone, in the same order, on the same numbers: run b of a batch is bitwise the run of its seed alone (its results
folder holds the same files, but for the wall-clock figures; ``tests/system/test_sweep_batch.py``).

Where a batch cannot hold a run exactly as it runs alone — information decay or a geodesic ρ (one field clock, a
grid per run), a plug-in call time limit (the run loop's watchdog ends the process of a plug-in that ignores it),
a single run — the run keeps a process of its own. A batch that fails (a plug-in failure, a
simulation error) is given up whole and each of its runs is run again alone, so that the failing run reports what
it reports alone and the others still finish.
"""
from __future__ import annotations

import dataclasses
import gc
import os
import time
import traceback

from ..scenario import Scenario, to_toml

#: runs per batch at most, where the sweep asks for ``batch = "auto"`` (one field of B slabs: B × the field's memory)
AUTO_BATCH = 32


def layout_of(sc: Scenario) -> str | None:
    """What runs must share to be one batch (their scenario but for seed and disturbances, as TOML); None where
    the scenario cannot share a field with others (information decay, a geodesic domain distance) or sets a
    plug-in call time limit (its watchdog, which ends a process whose plug-in ignores the limit, is a run's own)."""
    if sc.decay_rate or sc.decay_map or sc.domain.distance == "geodesic" or sc.call_time_limit is not None:
        return None
    from ..protocol.disturbances import DisturbanceSpec

    return to_toml(dataclasses.replace(sc, seed=0, disturbances=DisturbanceSpec()))


def batch_groups(scenarios: list[Scenario], batch: int | None, workers: int = 1) -> list[list[int]]:
    """The runs (indices into ``scenarios``) as tasks: lists of two or more of one layout (:func:`layout_of`), at
    most ``batch`` each (None: ``AUTO_BATCH``, split evenly over ``workers``), and lists of one (a process of its
    own). ``batch = 1`` gives every run a process of its own. Tasks keep the runs' order within them."""
    if batch == 1:
        return [[k] for k in range(len(scenarios))]
    groups: dict = {}
    alone = []
    for k, sc in enumerate(scenarios):
        key = layout_of(sc)
        if key is None:
            alone.append([k])
        else:
            groups.setdefault(key, []).append(k)
    tasks = []
    for members in groups.values():
        size = batch
        if size is None:  # every worker busy, at most AUTO_BATCH a batch
            per_worker = -(-len(members) // max(1, workers))
            size = max(1, min(AUTO_BATCH, per_worker))
        chunks = [members[i:i + size] for i in range(0, len(members), size)]
        tasks.extend(chunks)
    return sorted(tasks + alone, key=lambda t: t[0])


def run_batch(scenarios: list[Scenario], arch: str, threads: int | None) -> dict:
    """Run every scenario (one layout: :func:`layout_of`) to its t_final as one batch in this process.

    Returns ``{"status": "ok", "outcomes": [...]}`` with one :func:`~taichi_cov.studies.sweep.sweep_one`-like
    outcome per scenario, or ``{"status": "failed", "error": ..., "traceback": ...}`` when the batch could not be
    carried through (its runs are then run alone). Never raises but for a loaded machine (the runner retries)."""
    from .runner import out_of_resources

    sims, slabs = [], None
    try:
        import taichi as ti

        from ..control.registry import one_lookup
        from ..step.arch import init_taichi
        from ..step.teams import batch_field, release_batch, share_plan_cache, step_teams
        from ..step.simulation import Simulation

        t_final = {sc.t_final for sc in scenarios}
        if len(t_final) != 1 or len({layout_of(sc) for sc in scenarios}) != 1 or layout_of(scenarios[0]) is None:
            raise ValueError("a batch needs runs of one layout and one t_final")
        t0 = time.perf_counter()
        arch = init_taichi(arch, threads)
        slabs = batch_field(scenarios[0], len(scenarios), arch)
        try:
            with one_lookup():  # the plug-ins' entry points read once for the B simulations
                from ..protocol.state import BatchState

                batch = BatchState(len(scenarios), scenarios[0].n_agents)  # one (B, N, …) state (deviation 134)
                sims = [Simulation(sc, arch=arch, threads=threads, field=slab, state=batch.row(b))
                        for b, (sc, slab) in enumerate(zip(scenarios, slabs))]
            share_plan_cache(sims)  # the plans' Q-free parts computed once for the batch (deviation 124)
            n_total = int(round(scenarios[0].t_final / sims[0].dt))  # Simulation.run's count from t = 0
            commands = [None] * len(sims)
            gc.collect()
            gc.freeze()  # the B simulations' long-lived objects out of the collector's way (time only)
            t1 = time.perf_counter()
            try:
                for _ in range(max(0, n_total)):
                    step_teams(sims, commands)
            finally:
                gc.unfreeze()
            t2 = time.perf_counter()
            results = [sim.result() for sim in sims]
            t3 = time.perf_counter()
        finally:
            for sim in sims:
                sim.close()
            release_batch(slabs)
        info = {"threads": threads, "pid": os.getpid(), "taichi_threads": ti.lang.impl.current_cfg().cpu_max_num_threads,
                "batch": len(scenarios),  # where the batch's time went (benchmarks/montecarlo.py)
                "batch_seconds": {"setup": t1 - t0, "stepping": t2 - t1, "results": t3 - t2}}
        return {"status": "ok", "outcomes": [{"status": "ok", "result": r, **info} for r in results]}
    except Exception as exc:  # noqa: BLE001 - the batch's runs are then run alone, each reporting its own outcome
        if out_of_resources(exc):
            raise
        first = (str(exc).strip().splitlines() or [""])[0]
        return {"status": "failed", "error": f"{type(exc).__name__}: {first}", "traceback": traceback.format_exc()}
