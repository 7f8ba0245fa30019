"""Record every waypoint plan of a run: (agent, time, cube, target, target_yaw), for the recorded-plans test.

usage: python benchmarks/record_plans.py SCENARIO T_FINAL OUT.npz
One recording per scenario serves every machine (issue 34: the decision path uses geometry.portable).
Works on any version of the code (it wraps HybridProtocol._plan_global), so plans of today's main
and of a branch can be compared: ``cd /tmp && PYTHONPATH=/work/main python .../record_plans.py ...``.
"""
import sys

import numpy as np


def record(name: str, t_final: float) -> dict:
    from taichi_cov.protocol.hybrid import HybridProtocol
    from taichi_cov.scenario import load_scenario
    from taichi_cov.step.simulation import Simulation

    rows, pending = [], []
    inner = HybridProtocol._plan_global

    def wrapped(self, st, team, i, read_q, *args, **kwargs):
        inner(self, st, team, i, read_q, *args, **kwargs)
        # the arrival yaw is read at the step's end: a step's eq. 51 searches may run together after its plans
        # (deviation 140); the cube and target are the plan's own
        pending.append((st, i, sim.time, int(st.cube[i]), tuple(map(float, st.target[i]))))

    def flush():
        rows.extend((i, t, cube, *target, float(st.target_yaw[i])) for st, i, t, cube, target in pending)
        pending.clear()

    HybridProtocol._plan_global = wrapped
    sim = Simulation(load_scenario(name))
    clock = sim._advance_clock

    def advance(*args, **kwargs):
        flush()
        return clock(*args, **kwargs)

    sim._advance_clock = advance  # the instance's: the step's end calls it after every search of the step
    try:
        sim.run(t_final)
        flush()
    finally:
        HybridProtocol._plan_global = inner
        sim.close()
    a = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return {"agent": a[:, 0].astype(np.int32), "time": a[:, 1], "cube": a[:, 2].astype(np.int32),
            "target": a[:, 3:6], "target_yaw": a[:, 6]}


if __name__ == "__main__":
    name, t_final, out = sys.argv[1], float(sys.argv[2]), sys.argv[3]
    rec = record(name, t_final)
    np.savez_compressed(out, **rec)
    print(f"{name}: {len(rec['agent'])} plans to t = {t_final:g} s -> {out}")
