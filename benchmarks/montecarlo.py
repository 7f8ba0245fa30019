"""Monte Carlo in one process (issue 32, item 5; deviation 103): the wall time of 1 seed alone, of 8 and 32 seeds as
one batch, and their ratios, on experiment-hardware (300 s simulated by default).

Every measurement is one sweep task in a freshly spawned process, as ``taichi-cov sweep`` runs it (start-up, imports,
kernel compilation, the run(s) and the results sent back), timed from the parent; the configurations are interleaved
over ``--rounds`` (the machine may be loaded) and the fastest of each is reported, with every round's figure. The
issue's targets: 8 seeds <= 3x one seed, 32 seeds <= 8x. ``--alone`` also times today's way for comparison: 8 seeds
as a process each, ``--workers`` at a time. ``--profile`` runs the 8-seed batch once more in this process under
cProfile and prints where its stepping time goes. ``--plans`` runs the 8-seed batch in this process twice, with its
plan cache shared by the batch's teams and with a cache per team (deviation 124), and prints the plans, the cache's
lookups and hit rate and the time in planning.

    PYTHONPATH=. python benchmarks/montecarlo.py [--t-final 300] [--rounds 2] [--alone] [--profile] [--plans]
"""
from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

from taichi_cov.scenario import load_scenario
from taichi_cov.studies.runner import run_local
from taichi_cov.studies.sweep import sweep_task


def scenarios(name: str, t_final: float, n: int):
    base = load_scenario(name)
    return [base.with_overrides(seed=s, t_final=t_final) for s in range(n)]


def timed(tasks: list, workers: int = 1) -> tuple[float, list]:
    t0 = time.perf_counter()
    out = [None] * len(tasks)
    for fin in run_local(sweep_task, tasks, workers=workers):
        if fin.error is not None:
            raise fin.error
        if fin.value["status"] != "ok":
            raise RuntimeError(fin.value["error"])
        out[fin.index] = fin.value["outcomes"]
    return time.perf_counter() - t0, out


def plan_hits(scs: list, threads: int) -> None:
    """The batch's plans and its plan cache's use: shared by the teams, per team, and off (deviation 124)."""
    from taichi_cov.protocol import planning
    from taichi_cov.step import teams
    from taichi_cov.studies import batch

    made: list = []
    real_init, real_get, real_share = planning.PlanCache.__init__, planning.PlanCache._get, teams.share_plan_cache

    def recording(self, *args, **kw):
        real_init(self, *args, **kw)
        made.append(self)

    planning.PlanCache.__init__ = recording
    try:
        for mode in ("shared by the batch", "per team", "off"):
            made.clear()
            teams.share_plan_cache = real_share if mode == "shared by the batch" else (lambda sims: None)
            planning.PlanCache._get = real_get if mode != "off" else (lambda self, table, key, make: make())
            got = batch.run_batch(scs, "cpu", threads)
            if got["status"] != "ok":
                raise RuntimeError(got.get("traceback"))
            caches = list({id(c): c for c in made}.values())
            lookups, hits = sum(c.lookups for c in caches), sum(c.hits for c in caches)
            summaries = [o["result"].summary for o in got["outcomes"]]
            plans = sum(s["waypoint_plans"] for s in summaries)
            seconds = sum(s["wall_breakdown"]["planning_seconds"] for s in summaries)
            rate = f"{lookups} lookups, {hits} hits = {100 * hits / max(lookups, 1):.1f} %" if mode != "off" else ""
            print(f"{len(scs)} seeds, plan cache {mode:>19}: {plans} plans, {seconds:.3f} s planning "
                  f"({1e3 * seconds / max(plans, 1):.2f} ms a plan); {rate}", flush=True)
    finally:
        planning.PlanCache.__init__, planning.PlanCache._get = real_init, real_get
        teams.share_plan_cache = real_share


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="experiment-hardware")
    ap.add_argument("--t-final", type=float, default=300.0)
    ap.add_argument("--sizes", default="8,32", help="batch sizes to time (comma separated)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="Taichi CPU threads of every process (the sweep's cpus_per_task)")
    ap.add_argument("--alone", action="store_true", help="also 8 seeds as a process each (today's sweep)")
    ap.add_argument("--workers", type=int, default=2, help="processes at a time for --alone")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--plans", action="store_true", help="only the plan cache's hit rate on the 8-seed batch")
    a = ap.parse_args()
    if a.plans:
        plan_hits(scenarios(a.scenario, a.t_final, 8), a.threads)
        return
    sizes = [int(x) for x in a.sizes.split(",")]
    scs = scenarios(a.scenario, a.t_final, max(sizes + [8]))
    walls: dict = {"1 alone": [], **{f"{b} batched": [] for b in sizes}}
    if a.alone:
        walls[f"8 alone ({a.workers} workers)"] = []
    split: dict = {}
    for r in range(a.rounds):
        for key in walls:
            if key == "1 alone":
                w, _ = timed([([scs[0]], "cpu", a.threads)])
            elif key.startswith("8 alone"):
                w, _ = timed([([sc], "cpu", a.threads) for sc in scs[:8]], workers=a.workers)
            else:
                b = int(key.split()[0])
                w, out = timed([(scs[:b], "cpu", a.threads)])
                if w <= min(walls[key], default=w):  # the split of the fastest round, as reported
                    split[key] = out[0][0]["batch_seconds"]
            walls[key].append(w)
            print(f"round {r + 1}: {key:>22}: {w:7.1f} s", flush=True)
    one = min(walls["1 alone"])
    print(f"\n{a.scenario}, {a.t_final:g} s simulated, {a.threads} Taichi thread(s) per process; fastest of {a.rounds}:")
    for key, ws in walls.items():
        extra = ""
        if key in split:
            s = split[key]
            extra = (f"   (in the process: setup {s['setup']:.1f} s, stepping {s['stepping']:.1f} s with the first "
                     f"launches' compilation, results {s['results']:.1f} s)")
        print(f"  {key:>22}: {min(ws):7.1f} s  = {min(ws) / one:5.2f} x one seed{extra}")
    if a.profile:
        from taichi_cov.studies.batch import run_batch

        prof = cProfile.Profile()
        prof.enable()
        run_batch(scs[:8], "cpu", a.threads)
        prof.disable()
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(18)
        print("\nprofile of the 8-seed batch in this process (by own time):")
        print("\n".join(buf.getvalue().splitlines()[:45]))


if __name__ == "__main__":
    main()
