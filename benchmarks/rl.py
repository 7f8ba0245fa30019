"""Agent-steps per second of the learning environments: ``rl.vector_env(demo, B)`` for B = 1, 8, 64.

Warm (after a reset and ``--warm`` steps, every kernel variant the window needs compiled by an untimed
first pass over the same window: the runs are deterministic; the same window of steps for every B),
shield on (the hybrid protocol flies
every agent outside local coverage), random actions in [−1, 1]. For reference, in the same run, the
bare ``Simulation.step`` of the demo with its gradient law (no observation, no actions). The B
environments are on one field with an environment axis, one footprint launch a step for all of them
(README deviation 73). Plain script::

    python benchmarks/rl.py [--num-envs 1,8,64] [--steps 40] [--warm 100] [--json FILE]

JSON: ``{"results": [{"num_envs": B, "agents": N, "agent_steps_per_s": x, ...}, ...], ...}``.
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
        t0 = time.perf_counter()
        for k in range(steps):
            venv.step(actions[k])
        dt = time.perf_counter() - t0
        acting = float(np.mean(np.stack([e.sim.acting for e in venv.envs])))
        return {"num_envs": num_envs, "agents": n, "agent_steps_per_s": num_envs * n * steps / dt,
                "steps": steps, "seconds": dt, "one_field": getattr(venv, "slabs", None) is not None,
                "acting_fraction_last_step": acting}
    finally:
        venv.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--num-envs", default="1,8,64")
    ap.add_argument("--steps", type=int, default=40, help="timed steps per batch size (the same window of "
                    "simulated time for every B: the team's workload changes along an episode)")
    ap.add_argument("--warm", type=int, default=100, help="untimed steps after the reset")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    bare = bare_rate(args.scenario, args.warm, args.steps)
    rows = [vector_rate(args.scenario, int(b), args.warm, args.steps) for b in args.num_envs.split(",") if b]
    one = next((r["agent_steps_per_s"] for r in rows if r["num_envs"] == 1), None)
    print(f"{args.scenario}: bare Simulation.step (gradient law, no observations): {bare:9.0f} agent-steps/s")
    print(f"{'B':>5} {'N':>3} {'agent-steps/s':>14} {'x B=1':>7} {'x bare':>7}  field")
    for r in rows:
        r["over_b1"] = r["agent_steps_per_s"] / one if one else None
        r["over_bare"] = r["agent_steps_per_s"] / bare
        print(f"{r['num_envs']:>5} {r['agents']:>3} {r['agent_steps_per_s']:>14.0f} "
              f"{r['over_b1'] if r['over_b1'] else float('nan'):>7.2f} {r['over_bare']:>7.2f}  "
              f"{'one, B slabs' if r['one_field'] else 'one per env'}")
    out = {"scenario": args.scenario, "bare_simulation_agent_steps_per_s": bare, "results": rows,
           "machine": machine_info("cpu")}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
