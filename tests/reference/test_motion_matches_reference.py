"""The motion stage (:mod:`taichi_cov.kernels.motion`) against its NumPy reference: ``Simulation._move`` and
``_safe_positions``, ``HybridProtocol.after_move``, ``_track_distances`` and ``_neighbours``.

Random teams (seeded): level and tilted attitudes, saturated and NaN/inf commands, grounded agents, agents
pushed out of the domain, pairs too close, wild yaws; a hemisphere (gusts and actuation noise on), a cuboid
and a union of boxes. Every result must be bitwise the reference's, the sign of zero included."""
import math

import numpy as np
import pytest

from taichi_cov.protocol.automaton import N_MODES
from taichi_cov.kernels import motion as M
from taichi_cov.scenario import scenario_from_dict
from taichi_cov.step.simulation import Simulation, _compiled

BASE = {
    "seed": 3, "grid": {"spacing": 0.5}, "time": {"dt": 0.2, "t_final": 240.0, "log_every": 1.0},
    "coverage": {"c_star": 3.0},
    "battery": {"t_star": 60.0, "lifespans": [55.0, 60.0], "schedule": "theorem3"},
    "automaton": {"eps1": 50.0, "eps2": 0.5, "eps3": 0.3, "kappa": 1.5, "scan_yaw_rate": 1.0},
    "defaults": {"sensing_range": 2.5, "body_radius": 0.3, "mu": 20.0, "u_max": 1.0, "yaw_rate_max": 1.0,
                 "k_u": 0.05, "k_v": 0.05, "k_w": 0.05, "k_s": 0.05},
}
DISTURBED = {"gust": {"sigma": 0.2, "tau": 5.0, "cap": 0.3}, "noise": {"sigma": 0.1, "cap": 0.1}}
DOMAINS = {
    "hemisphere": ({"kind": "hemisphere", "radius": 6.0}, "hybrid", DISTURBED),
    "cuboid": ({"kind": "cuboid", "size": [8.0, 6.0, 4.0]}, "local", None),
    "boxes": ({"kind": "boxes", "boxes": [[-3, -3, 0, 3, 3, 3], [2, -1, 0, 6, 1, 2]], "distance": "norm"}, "hybrid",
              None),
}


def _scenario(kind: str, n: int):
    dom, protocol, dist = DOMAINS[kind]
    d = {**BASE, "name": f"motion-{kind}", "protocol": protocol, "domain": dom,
         "agents": [{"body_radius": 0.2 + 0.05 * (i % 3), "u_max": 1.0 + 0.25 * (i % 2),
                     "yaw_rate_max": 0.5 + 0.1 * i, "position": [-3.0 + i, 0.5 * (i % 2), 1.0]} for i in range(n)]}
    if dist:
        d["disturbances"] = dist
    return scenario_from_dict(d, source=f"motion-{kind}")


@pytest.fixture(scope="module", params=sorted(DOMAINS))
def sim(request, arch):
    if arch != "cpu":
        pytest.skip(f"the motion stage runs on the CPU only (arch {arch}: NumPy)")
    with Simulation(_scenario(request.param, 7), arch=arch, allow_unsafe=True) as s:
        assert s.motion is not None
        yield s


def _case(sim, rng: np.random.Generator, level: bool) -> dict:
    """A random team state (the arrays of AgentState), commands and collision flags."""
    st = sim.state
    n = st.n
    lo, hi = sim.domain.bounds
    arrays = st.arrays()
    pos = lo + (hi - lo) * rng.uniform(-0.15, 1.15, (n, 3))  # some outside the domain
    pos[rng.random(n) < 0.3] = pos[0] + rng.normal(0.0, 0.2, 3)  # pairs too close
    pos[rng.random((n, 3)) < 0.05] = -0.0
    arrays["position"] = pos
    arrays["airborne"] = rng.random(n) < 0.8
    arrays["yaw"] = np.where(rng.random(n) < 0.2, rng.uniform(-1e4, 1e4, n), rng.uniform(-math.pi, math.pi, n))
    arrays["yaw"][rng.random(n) < 0.1] = rng.choice([math.pi, -math.pi, 3 * math.pi, -0.0, 0.0])
    tilt = np.zeros(n) if level else np.where(rng.random(n) < 0.7, rng.uniform(-0.4, 0.4, n), 0.0)
    arrays["roll"], arrays["pitch"] = tilt.copy(), tilt[::-1].copy()
    arrays["energy"] = rng.uniform(0, 50, n)
    arrays["mode"] = rng.integers(0, N_MODES, n)
    arrays["gamma_acc"] = rng.uniform(0, 20, n)
    arrays["yaw_swept"] = rng.uniform(0, 6, n)
    arrays["mode_time"] = rng.uniform(0, 100, (n, N_MODES))
    arrays["gust"] = rng.normal(0.0, 0.2, (n, 3))
    cmd = rng.normal(0.0, 1.5, (n, 4)) * (rng.random((n, 1)) < 0.9)  # saturating, some all zero
    cmd[rng.random((n, 4)) < 0.1] = rng.choice([np.nan, np.inf, -np.inf, -0.0])
    still = rng.random(n) < 0.25  # signed zeros all through eq. 1: the sign of a zero velocity shows at p = −0
    cmd[still] = rng.choice([0.0, -0.0], (int(still.sum()), 4))
    pos[still & (rng.random(n) < 0.7)] = rng.choice([0.0, -0.0], 3)
    coll = np.triu(rng.random((n, n)) < 0.3, 1)
    return {"arrays": arrays, "cmd": cmd, "coll": coll, "min": float(rng.uniform(0.5, 3.0))}


def _load(sim, case: dict, rng_states: dict) -> None:
    sim.state.load(case["arrays"])
    sim._in_collision = case["coll"].copy()
    sim.min_pair_distance, sim.collisions, sim.safety_interventions = case["min"], 0, 0
    sim._distances = None
    for k, g in sim._dist_rng.items():
        g.bit_generator.state = rng_states[k]


def _step(sim, cmd: np.ndarray, compiled: bool) -> dict:
    """The act half of a step by the motion stage or by the NumPy reference; everything it changes."""
    stage = sim.motion
    sim.motion = stage if compiled else None
    try:
        old = sim.state.position.copy()
        applied = sim._move(cmd.copy())
        if sim.protocol is not None and not compiled:
            sim.protocol.after_move(sim.state, applied, old, sim.dt)
        sim._track_distances()
        out = {"applied": applied, "neighbours": sim._neighbours().copy(),
               "distances": sim._pair_distances().copy(), "in_collision": sim._in_collision.copy(),
               "counters": (sim.min_pair_distance, sim.collisions, sim.safety_interventions),
               "rng": {k: g.bit_generator.state for k, g in sim._dist_rng.items()}}
        out.update(sim.state.arrays())
        return out
    finally:
        sim.motion = stage


def _bits(a: np.ndarray) -> np.ndarray:
    """Float arrays as their bit patterns (NaNs as one pattern): equal bits, the sign of zero included."""
    a = np.asarray(a)
    if a.dtype.kind != "f":
        return a
    a = np.where(np.isnan(a), np.nan, a)
    return a.view(np.uint64)


def test_the_motion_stage_gives_bitwise_the_numpy_reference_on_random_teams(sim):
    rng = np.random.default_rng(22)
    stage = sim.motion
    before = dict(stage.fallbacks)
    steps = {"clamped": 0, "separated": 0, "tilted": 0}
    for k in range(60):
        case = _case(sim, rng, level=k % 2 == 0)
        states = {name: g.bit_generator.state for name, g in sim._dist_rng.items()}
        _load(sim, case, states)
        want = _step(sim, case["cmd"], compiled=False)
        _load(sim, case, states)
        got = _step(sim, case["cmd"], compiled=True)
        for key, w in want.items():
            if key in ("counters", "rng"):
                assert got[key] == w, (k, key)
            else:
                np.testing.assert_array_equal(_bits(got[key]), _bits(w), err_msg=f"case {k}: {key}")
        steps["separated"] += want["counters"][2] > 0
        steps["tilted"] += bool(case["arrays"]["roll"].any())
        air = case["arrays"]["airborne"]
        steps["clamped"] += bool(np.any(~sim.domain.contains(case["arrays"]["position"][air])))
    assert steps["separated"] and steps["tilted"] and steps["clamped"], steps  # the cases reach every branch
    kind = type(sim.domain).__name__
    if kind != "Cuboid":  # the cuboid is clipped in the kernel; the others clamp on the host
        assert stage.fallbacks["clamp"] > before["clamp"]
    assert stage.fallbacks["guard"] > before["guard"]


def test_compiled_and_numpy_runs_are_bitwise_the_same(arch):
    if arch != "cpu":
        pytest.skip(f"the motion stage runs on the CPU only (arch {arch}: NumPy)")
    sc = _scenario("hemisphere", 3)
    with Simulation(sc, arch=arch, compiled_stages=False) as a, Simulation(sc, arch=arch) as b:
        assert a.motion is None and b.motion is not None
        for _ in range(8):
            a.step(50)
            b.step(50)
            for key, val in a.state.arrays().items():
                np.testing.assert_array_equal(_bits(b.state.arrays()[key]), _bits(val), err_msg=key)
            assert (b.E, b.covered, b.min_pair_distance, b.collisions, b.safety_interventions) == \
                (a.E, a.covered, a.min_pair_distance, a.collisions, a.safety_interventions)
        assert b.state.airborne.sum() >= 2


def test_compiled_stages_default_to_the_cpu_and_are_refused_on_vulkan():
    assert _compiled(None, "cpu") and not _compiled(None, "vulkan") and not _compiled(None, "cuda")
    assert not _compiled(False, "cpu") and _compiled(True, "cuda")
    with pytest.raises(ValueError, match="64-bit cos"):
        _compiled(True, "vulkan")


def test_the_stage_matrix_has_one_row_per_agent_and_named_blocks():
    from geometry.domains import Hemisphere

    n = 4
    m = M.MotionStage(n, 0.1, np.ones(n), np.ones(n), np.full(n, 0.3), np.full(n, 2.0), (1, 2, 3, 4),
                      Hemisphere(5.0), noise=False, gust=False, hybrid=True, n_modes=N_MODES, scan_mode=4)
    assert m.io.shape == (n, M.FIXED + N_MODES + 3 * n)
    assert (m.c_time, m.c_dist, m.c_reach, m.c_coll) == (M.FIXED, M.FIXED + N_MODES, M.FIXED + N_MODES + n,
                                                        M.FIXED + N_MODES + 2 * n)
