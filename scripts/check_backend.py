"""One step of the demo on a backend against the NumPy reference: ``python scripts/check_backend.py ARCH``.

Runs the demo scenario on ARCH (cpu, cuda, vulkan) until its agents sense, takes the first step in
which they do, and compares the field's Q after it with :func:`taichi_cov.model.reference.coverage_update`
from the Q before it at the poses that step used (f32: relative error <= 1e-5, as the reference
tests). Prints one line; exit 1 on a mismatch or when ARCH is not the backend that ran.
"""
import sys

import numpy as np

from taichi_cov import load_scenario
from taichi_cov.model import reference as ref
from taichi_cov.step.simulation import Simulation

TOL = 1e-5  # relative, f32 (tests/reference/test_kernel_matches_reference.py)
MAX_STEPS = 2000


def main(arch: str) -> int:
    sc = load_scenario("demo")
    with Simulation(sc, arch=arch) as sim:
        if sim.arch != arch:
            print(f"check_backend: {arch} requested, {sim.arch} ran")
            return 1
        seen = {}
        step = sim.field.footprint_step

        def capture(agents, active, neighbours, dt, t=None):
            seen.update(agents=agents.copy(), active=active.copy(), dt=dt)
            return step(agents, active, neighbours, dt, t=t)

        sim.field.footprint_step = capture
        for n in range(MAX_STEPS):
            before = sim.coverage
            sim.step(1)
            if seen["active"].any():
                break
        else:
            print(f"check_backend: no agent sensed in {MAX_STEPS} steps")
            return 1
        a, on = seen["agents"], np.flatnonzero(seen["active"])
        poses = [ref.Pose(a["position"][i], float(a["yaw"][i]), float(a["pitch"][i])) for i in on]
        sensors = [ref.Sensor(float(a["sensing_range"][i]), float(a["half_angle"][i]), float(a["mu"][i]),
                              sc.c1_units == "normalised") for i in on]
        want = ref.coverage_update(before, sim.grid.mask, sim.grid.centres(), poses, sensors, seen["dt"])
        got = sim.coverage
        err = float(np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want))))
        changed = int(np.count_nonzero(got != before))
        ok = err <= TOL and changed > 0
        print(f"check_backend: {arch}: step {n + 1}, {len(on)} agents sensing, {changed} voxels updated, "
              f"max relative |Q - Q_ref| = {err:.2e} ({'ok' if ok else 'MISMATCH'}, tolerance {TOL:g})")
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "cpu"))
