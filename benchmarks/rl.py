"""Env-steps and agent-steps per second of the learning environments: ``rl.vector_env(demo, B)`` for B = 1, 8, 64,
512, the kernel's share of the step, and the memory per team at B = 512 (issue 32).

Warm (after a reset and ``--warm`` steps, every kernel variant the window needs compiled by an untimed
first pass over the same window: the runs are deterministic; the same window of steps for every B),
shield on (the hybrid protocol flies
every agent outside local coverage), random actions in [−1, 1]. For reference, in the same run, the
bare ``Simulation.step`` of the demo with its gradient law (no observation, no actions). The B
environments are on one field with an environment axis, one footprint launch a step for all of them
(README deviation 73). The kernel's share: the footprint launches' wall time (``Simulation.kernel_seconds``, summed
over the B teams) over the window's. ``--warm`` may list several windows (the issue's W = 30, 100, 1500: the later
in the episode, the more agents fly). ``--memory B0,B1``: the resident memory per team, (RSS(B1) − RSS(B0)) /
(B1 − B0) after a reset and three steps, each B in a fresh process, beside the vector env's estimate
(``rl.vector.estimate_batch_memory``). Plain script::

    python benchmarks/rl.py [--num-envs 1,8,64,512] [--steps 40] [--warm 100[,1500]] [--memory 8,512] [--json FILE]

JSON: ``{"results": [{"num_envs": B, "warm": W, "agents": N, "agent_steps_per_s": x, "env_steps_per_s": y,
"kernel_share": k, ...}, ...], "memory": {...}, ...}``.
"""
from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _workload import machine_info  # noqa: E402


def bare_rate(scenario: str, warm: int, steps: int) -> float:
    from taichi_cov import load_scenario
    from taichi_cov.step.simulation import Simulation

    sc = load_scenario(scenario).with_overrides(snapshot_every=0.0)
    for _ in range(2):  # the first (untimed) pass compiles every kernel variant the window needs (runs are exact)
        with Simulation(sc) as sim:
            sim.step(warm)
            gc.collect()  # no garbage pending when the window starts: one full collection costs ~50 ms here
            t0 = time.perf_counter()
            sim.step(steps)
            dt = time.perf_counter() - t0
    return sc.n_agents * steps / dt


def vector_rate(scenario: str, num_envs: int, warm: int, steps: int, seed: int = 0) -> dict:
    for _ in range(2):  # as bare_rate: an untimed pass first, the same window
        row = _vector_window(scenario, num_envs, warm, steps, seed)
    return row


def _vector_window(scenario: str, num_envs: int, warm: int, steps: int, seed: int) -> dict:
    from taichi_cov import rl

    venv = rl.vector_env(scenario, num_envs, seed=seed)
    try:
        venv.reset(seed=seed)
        rng = np.random.default_rng(seed)
        shape = venv.action_space.shape
        for _ in range(warm):
            venv.step(rng.uniform(-1, 1, shape))
        n = venv.n
        actions = rng.uniform(-1, 1, (steps, *shape))
        gc.collect()
        k0 = sum(e.sim.kernel_seconds for e in venv.envs)
        t0 = time.perf_counter()
        for k in range(steps):
            venv.step(actions[k])
        dt = time.perf_counter() - t0
        kernel = sum(e.sim.kernel_seconds for e in venv.envs) - k0
        acting = float(np.mean(np.stack([e.sim.acting for e in venv.envs])))
        return {"num_envs": num_envs, "warm": warm, "agents": n, "agent_steps_per_s": num_envs * n * steps / dt,
                "env_steps_per_s": num_envs * steps / dt, "kernel_share": kernel / dt,
                "steps": steps, "seconds": dt, "one_field": getattr(venv, "slabs", None) is not None,
                "acting_fraction_last_step": acting}
    finally:
        venv.close()


def _rss_after(scenario: str, num_envs: int) -> int:
    """This process's resident bytes after ``num_envs`` environments are made, reset and stepped three times."""
    import psutil

    from taichi_cov import rl

    venv = rl.vector_env(scenario, num_envs, seed=0)
    venv.reset(seed=0)
    for _ in range(3):
        venv.step(np.zeros(venv.action_space.shape))
    gc.collect()
    return psutil.Process().memory_info().rss


def memory_per_team(scenario: str, sizes: "tuple[int, int]") -> dict:
    """Resident bytes per team between two batch sizes, each in a fresh interpreter, and the estimate's."""
    import subprocess

    from taichi_cov import load_scenario
    from taichi_cov.rl.vector import estimate_batch_memory

    rss = {}
    for b in sizes:
        code = (f"import sys; sys.path.insert(0, {str(Path(__file__).resolve().parent)!r}); import rl; "
                f"print(rl._rss_after({scenario!r}, {int(b)}))")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        rss[b] = int(out.stdout.strip().splitlines()[-1])
    b0, b1 = sizes
    measured = (rss[b1] - rss[b0]) / (b1 - b0)
    estimate = estimate_batch_memory(load_scenario(scenario), b1)[1]
    return {"sizes": list(sizes), "rss": {str(k): v for k, v in rss.items()}, "bytes_per_team": measured,
            "estimate_bytes_per_team": estimate}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--num-envs", default="1,8,64,512")
    ap.add_argument("--steps", type=int, default=40, help="timed steps per batch size (the same window of "
                    "simulated time for every B: the team's workload changes along an episode)")
    ap.add_argument("--warm", default="100", help="untimed steps after the reset: one window W or several, W1,W2,…")
    ap.add_argument("--memory", default="", help="B0,B1: the memory per team between these batch sizes (8,512)")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    windows = [int(w) for w in str(args.warm).split(",") if w]
    bare = bare_rate(args.scenario, windows[0], args.steps)
    rows = [vector_rate(args.scenario, int(b), w, args.steps) for w in windows for b in args.num_envs.split(",") if b]
    print(f"{args.scenario}: bare Simulation.step (gradient law, no observations, W = {windows[0]}): {bare:9.0f} "
          "agent-steps/s")
    print(f"{'W':>5} {'B':>5} {'N':>3} {'env-steps/s':>12} {'agent-steps/s':>14} {'x B=1':>7} {'x bare':>7} "
          f"{'kernel':>7}  field")
    for r in rows:
        one = next((q["agent_steps_per_s"] for q in rows if q["num_envs"] == 1 and q["warm"] == r["warm"]), None)
        r["over_b1"] = r["agent_steps_per_s"] / one if one else None
        r["over_bare"] = r["agent_steps_per_s"] / bare
        print(f"{r['warm']:>5} {r['num_envs']:>5} {r['agents']:>3} {r['env_steps_per_s']:>12.0f} "
              f"{r['agent_steps_per_s']:>14.0f} {r['over_b1'] if r['over_b1'] else float('nan'):>7.2f} "
              f"{r['over_bare']:>7.2f} {100 * r['kernel_share']:>6.1f}%  "
              f"{'one, B slabs' if r['one_field'] else 'one per env'}")
    out = {"scenario": args.scenario, "bare_simulation_agent_steps_per_s": bare, "results": rows,
           "machine": machine_info("cpu")}
    if args.memory:
        b0, b1 = (int(b) for b in args.memory.split(","))
        mem = out["memory"] = memory_per_team(args.scenario, (b0, b1))
        print(f"memory per team (RSS, B = {b0} -> {b1}): {mem['bytes_per_team'] / 2 ** 20:.3f} MiB; the vector "
              f"env's estimate: {mem['estimate_bytes_per_team'] / 2 ** 20:.3f} MiB")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
