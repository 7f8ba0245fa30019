"""MPC tracker solve time per call: median and p95 for horizon 10/20, 0/9/29 neighbours, both formulations.

Run: ``python benchmarks/mpc.py [--steps 150]``. Each case flies one agent 150 closed-loop steps (Euler,
dt = 0.1 s) from (−8, 0, 5) towards (8, 0, 5) through a field of slowly drifting neighbours, so the warm start
and the neighbour prediction work as in a simulation. The barrier tracker (eq. 55–56) is timed on the same
problems for comparison.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from controllers.lyapunov_barrier import LyapunovBarrierTracker
from controllers.mpc import MPCTracker
from taichi_cov.control import TrackerView
from taichi_cov.model.reference import rotation


def neighbours(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n neighbours scattered around the straight path (some on it), with small random velocities."""
    pos = np.column_stack([rng.uniform(-6, 6, n), rng.uniform(-4, 4, n), rng.uniform(3, 7, n)])
    vel = rng.normal(0.0, 0.2, (n, 3))
    return pos, vel


def run(tracker, n: int, steps: int, seed: int = 0) -> tuple[list[float], float]:
    rng = np.random.default_rng(seed)
    others, vel = neighbours(n, rng)
    p, yaw, dt = np.array([-8.0, 0.0, 5.0]), 0.0, 0.1
    times = []
    dmin = np.inf
    for _ in range(steps):
        view = TrackerView(position=p, yaw=yaw, target=np.array([8.0, 0.0, 5.0]), target_yaw=1.0, others=others,
                           r_self=0.5, r_others=np.full(n, 0.5), sensing_range=10.0, u_max=1.0, yaw_rate_max=1.0,
                           yaw_gain=1.0, r_z_fraction=0.5, slow_radius=0.5)
        t0 = time.perf_counter()
        c = tracker.command(view)
        times.append(time.perf_counter() - t0)
        p = p + dt * rotation(0.0, 0.0, yaw) @ c[:3]
        yaw += dt * c[3]
        others = others + dt * vel
        if n:
            dmin = min(dmin, float(np.min(np.linalg.norm(others - p, axis=1))))
    return times, dmin


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150)
    args = ap.parse_args()
    print(f"{'controller':<18}{'N':>4}{'M':>4}{'median ms':>11}{'p95 ms':>9}{'build s':>9}{'fallbk':>8}{'min d':>7}")
    for solver in ("osqp", "ipopt"):
        for N in (10, 20):
            for n in (0, 9, 29):
                tr = MPCTracker(mpc={"solver": solver, "horizon": N, "max_neighbours": max(n, 1)})
                times, dmin = run(tr, n, args.steps)
                t = np.array(times[1:]) * 1e3  # first call includes the build
                print(f"{'mpc-' + solver:<18}{N:>4}{n:>4}{np.median(t):>11.3f}{np.percentile(t, 95):>9.3f}"
                      f"{tr.build_time:>9.3f}{tr.fallbacks:>8d}{dmin:>7.2f}", flush=True)
    for n in (0, 9, 29):
        times, dmin = run(LyapunovBarrierTracker(), n, args.steps)
        t = np.array(times) * 1e3
        print(f"{'lyapunov_barrier':<18}{'-':>4}{n:>4}{np.median(t):>11.3f}{np.percentile(t, 95):>9.3f}"
              f"{0.0:>9.3f}{0:>8d}{dmin:>7.2f}")


if __name__ == "__main__":
    main()
