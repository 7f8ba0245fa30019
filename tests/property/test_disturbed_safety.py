"""Property tests (hypothesis): the discrete safety guard keeps agents apart under disturbances (issue 17).

The documented bound (README "Deviations and choices" 36): a disturbed agent's displacement per step is
``(v + g + n) dt`` with ``|v| <= U_max`` (saturated command), ``|g| <= gust.cap U_max`` and every
component of ``n`` within ``noise.cap U_max``, where the loader requires ``gust.cap + sqrt(3) noise.cap < 1``,
so ``|v + g + n| < 2 U_max``. ``Simulation._safe_positions`` must leave no airborne pair closer than
r_i + r_j for any such step from a safe configuration; the second property shows the guard does not
actually need the bound (it reverts to the previous, safe positions), and the third runs whole
disturbed hybrid scenarios at the caps.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, note, settings
from hypothesis import strategies as st

from taichi_cov.protocol.battery import LipoCurve
from taichi_cov.model.bounds import kappa_limit
from taichi_cov.scenario import scenario_from_dict
from taichi_cov.step.simulation import Simulation

N, BODY, U_MAX, DT = 5, 0.3, 1.0, 0.2
SIZE = (4.0, 4.0, 3.0)
PROFILE = dict(deadline=None, derandomize=True, database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                      HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def sim(arch):
    data = {"name": "guard", "protocol": "local", "domain": {"kind": "cuboid", "size": list(SIZE)},
            "grid": {"spacing": 0.25}, "time": {"dt": DT, "t_final": 1.0}, "coverage": {"c_star": 3.0},
            "defaults": {"sensing_range": 1.0, "body_radius": BODY, "mu": 20.0, "u_max": U_MAX},
            "agents": [{"position": [-1.5 + 0.75 * k, 0.0, 1.0]} for k in range(N)]}
    s = Simulation(scenario_from_dict(data), arch=arch)
    yield s
    s.close()


def _point(draw):
    return [draw(st.floats(-SIZE[0] / 2 + BODY, SIZE[0] / 2 - BODY)),
            draw(st.floats(-SIZE[1] / 2 + BODY, SIZE[1] / 2 - BODY)), draw(st.floats(BODY, SIZE[2] - BODY))]


def _ball(draw, radius):
    v = np.array([draw(st.floats(-1.0, 1.0)) for _ in range(3)])
    return v / max(np.linalg.norm(v), 1e-12) * radius * draw(st.floats(0.0, 1.0))


@st.composite
def disturbed_step(draw, factor: float):
    """Safe positions (clustered, so pairs interact) and per-agent displacements within the bound × factor."""
    pts = [np.array(_point(draw)) * 0.5]
    for _ in range(N - 1):  # each agent a small gap from an earlier one: the steps below make pairs meet
        u = _ball(draw, 1.0)
        u /= max(np.linalg.norm(u), 1e-9)
        p = pts[draw(st.integers(0, len(pts) - 1))] + u * (2 * BODY + draw(st.floats(1e-3, 0.15)))
        pts.append(np.clip(p, [-SIZE[0] / 2 + BODY, -SIZE[1] / 2 + BODY, BODY],
                           [SIZE[0] / 2 - BODY, SIZE[1] / 2 - BODY, SIZE[2] - BODY]))
    pts = np.array(pts)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)[np.triu_indices(N, 1)]
    assume(np.all(d > 2 * BODY + 1e-6))
    gust_cap = draw(st.floats(0.0, 0.95))
    noise_cap = draw(st.floats(0.0, (1.0 - gust_cap) / math.sqrt(3) * 0.999))
    disp = []
    for _ in range(N):
        v = _ball(draw, U_MAX)
        g = _ball(draw, gust_cap * U_MAX)
        n = np.array([draw(st.floats(-noise_cap, noise_cap)) for _ in range(3)]) * U_MAX
        disp.append((v + g + n) * DT * factor)
    return pts, np.array(disp)


def _check_guard(sim, pts, disp):
    st_ = sim.state
    st_.position[:] = pts
    st_.airborne[:] = True
    new = sim._safe_positions(pts + disp)
    d = np.linalg.norm(new[:, None] - new[None], axis=-1)
    iu = np.triu_indices(N, 1)
    assert np.all(d[iu] > 2 * BODY), (np.min(d[iu]), pts.tolist(), disp.tolist())
    assert np.allclose(sim.domain.clamp(new, 0.0), new)


def test_the_guard_keeps_agents_apart_for_disturbances_within_the_bound(sim):
    @settings(max_examples=300, **PROFILE)
    @given(disturbed_step(1.0))
    def run(case):
        _check_guard(sim, *case)

    run()


def test_the_guard_keeps_agents_apart_even_beyond_the_bound(sim):
    @settings(max_examples=100, **PROFILE)
    @given(disturbed_step(5.0))
    def run(case):
        _check_guard(sim, *case)

    run()


@st.composite
def disturbed_hybrid(draw):
    gust_cap = draw(st.floats(0.1, 0.5))
    gust_cap = round(gust_cap, 4)
    noise_cap = round((1.0 - gust_cap) / math.sqrt(3) * draw(st.floats(0.2, 0.95)), 4)
    u_eff = U_MAX * (1.0 - gust_cap - math.sqrt(3) * noise_cap)
    kappa = 0.5 * kappa_limit(u_eff, LipoCurve(v0=12.6, v_cutoff=10.0).rate_at_cutoff(47.0))  # Theorem 2 at U_eff
    return {
        "name": "disturbed-prop", "protocol": "hybrid", "seed": draw(st.integers(0, 2 ** 16)),
        "domain": {"kind": "hemisphere", "radius": 4.0}, "grid": {"spacing": 0.5},
        "time": {"dt": DT, "t_final": 80.0}, "coverage": {"c_star": 3.0},
        "battery": {"t_star": 60.0, "lifespans": [55.0, 60.0]},
        "automaton": {"eps1": 50.0, "eps2": 0.5, "kappa": kappa, "scan_yaw_rate": 1.0},
        "defaults": {"sensing_range": 2.0, "body_radius": BODY, "mu": 20.0, "u_max": U_MAX},
        "agents": [{} for _ in range(draw(st.integers(2, 4)))],
        "disturbances": {"gust": {"sigma": gust_cap, "tau": draw(st.floats(1.0, 10.0)), "cap": gust_cap},
                         "noise": {"sigma": noise_cap, "cap": noise_cap},
                         "battery": {"spread": 4.0}, "dropout": {"rate": 0.02}},
    }


def test_disturbed_hybrid_runs_at_the_caps_never_collide(arch):
    @settings(max_examples=3, **PROFILE)
    @given(disturbed_hybrid())
    def run(data):
        note(repr(data))
        sc = scenario_from_dict(data)
        with Simulation(sc, arch=arch) as s:
            safe = s.body[:, None] + s.body[None, :]
            iu = np.triu_indices(sc.n_agents, 1)
            for _ in range(int(round(sc.t_final / sc.dt))):
                s.step(1)
                air = s.airborne
                d = np.linalg.norm(s.pos[:, None] - s.pos[None], axis=-1)
                assert not ((air[:, None] & air[None, :]) & (d < safe))[iu].any(), s.time
            summary = s.summary()
        assert summary["collisions"] == 0
        assert summary["min_pair_distance"] is None or summary["min_pair_distance"] >= 2 * BODY

    run()
