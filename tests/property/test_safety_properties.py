"""Property-based tests (hypothesis) of the paper's safety promises over random scenarios.

Each example builds a small random scenario with :func:`scenario_from_dict` (both protocols, both
analytic domain kinds, random team size within Theorem 4's bound, random batteries ≤ T*, random
sensor/body/speed, random initial poses for the local protocol), steps it manually and checks, at
every step:

* no pair of airborne agents is closer than r_i + r_j (Remark 2, no collision);
* airborne agents stay in the domain and their state stays finite;
* E never increases (eq. 8–12; 1e-9 relative slack for rounding);
* covered_fraction lies in [0, 1];
* Q never decreases (compared every ``Q_EVERY`` steps, elementwise);

and at the end of the run: no stranding, every landing within ε_2 of O, ``collisions == 0``.

Fast suite: ``FAST_PER_CASE`` (3) examples for each of the 4 (protocol, domain) cases, 12 scenarios
in all (~20 s on 2 cores). Slow suite (``-m slow``): ``SLOW_PER_CASE`` (15) per case, 60 scenarios.
Both are derandomized, so a run is reproducible; the environment variables
``TAICHI_COV_PROPERTY_FAST`` / ``TAICHI_COV_PROPERTY_SLOW`` change the per-case counts.
"""
from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, note, settings
from hypothesis import strategies as st

from taichi_cov.protocol.battery import LipoCurve
from taichi_cov.model.bounds import kappa_limit, max_agents
from taichi_cov.scenario import scenario_from_dict
from taichi_cov.step.simulation import Simulation

FAST_PER_CASE = int(os.environ.get("TAICHI_COV_PROPERTY_FAST", "3"))
SLOW_PER_CASE = int(os.environ.get("TAICHI_COV_PROPERTY_SLOW", "15"))
CASES = [("hybrid", "hemisphere"), ("hybrid", "cuboid"), ("local", "hemisphere"), ("local", "cuboid")]
DT = 0.2
SPACING = 0.5
Q_EVERY = 20
E_SLACK = 1e-9
V0, V_CUTOFF = 12.6, 10.0

settings.register_profile("safety-fast", max_examples=FAST_PER_CASE, deadline=None, derandomize=True,
                          database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
settings.register_profile("safety-slow", max_examples=SLOW_PER_CASE, deadline=None, derandomize=True,
                          database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


def _r(x: float, nd: int = 2) -> float:
    return round(float(x), nd)


def _inside_point(draw, kind: str, dom: dict, margin: float) -> list[float]:
    """A point of the domain at least ``margin`` from its boundary (drawn constructively, no rejection)."""
    if kind == "hemisphere":
        r_max = dom["radius"] - margin
        rho = r_max * draw(st.floats(0.0, 1.0)) ** (1.0 / 3.0)
        polar = math.acos(draw(st.floats(0.0, 1.0)))  # uniform on the upper half sphere
        az = draw(st.floats(-math.pi, math.pi))
        p = [rho * math.sin(polar) * math.cos(az), rho * math.sin(polar) * math.sin(az),
             max(margin, rho * math.cos(polar))]
        n = math.sqrt(sum(c * c for c in p))
        if n > r_max:  # lifting z to the margin may push it past the sphere
            p = [c * r_max / n for c in p]
            p[2] = max(p[2], margin)
        return [_r(c, 3) for c in p]
    lx, ly, lz = dom["size"]
    return [_r(draw(st.floats(-lx / 2 + margin, lx / 2 - margin)), 3),
            _r(draw(st.floats(-ly / 2 + margin, ly / 2 - margin)), 3),
            _r(draw(st.floats(margin, lz - margin)), 3)]


@st.composite
def random_scenario(draw, protocol: str, kind: str) -> dict:
    """A scenario table (as parsed TOML) that the loader accepts."""
    if kind == "hemisphere":
        dom = {"kind": "hemisphere", "radius": _r(draw(st.floats(4.0, 8.0)))}
        R_D = dom["radius"]
    else:
        dom = {"kind": "cuboid", "size": [_r(draw(st.floats(4.0, 8.0))) for _ in range(3)]}
        R_D = dom["size"][2]  # shell_norm's R_D for a cuboid
    sensing = _r(draw(st.floats(4 * SPACING, 3.0)))
    body = _r(draw(st.floats(0.2, 0.4)))
    u_max = _r(draw(st.floats(0.8, 1.5)))
    t_star = _r(draw(st.floats(40.0, 80.0)), 1)
    n_hi = min(4, max(1, max_agents(u_max, t_star, R_D)))
    lo = 1 if protocol == "hybrid" else 2
    n = draw(st.sampled_from(list(range(n_hi, lo - 1, -1))))  # shrinks toward the largest team
    default_lifes = [_r(draw(st.floats(0.5 * t_star, t_star)), 1) for _ in range(draw(st.integers(1, 3)))]
    default_lifes = [min(x, t_star) for x in default_lifes]
    agents = []
    for _ in range(n):
        a: dict = {}
        if draw(st.booleans()):  # a per-agent battery pack
            a["lifespans"] = [min(t_star, _r(draw(st.floats(0.5 * t_star, t_star)), 1))
                              for _ in range(draw(st.integers(1, 2)))]
        agents.append(a)
    if protocol == "local":
        pts = [_inside_point(draw, kind, dom, body) for _ in range(n)]
        for i in range(n):
            for j in range(i + 1, n):
                assume(math.dist(pts[i], pts[j]) > 2 * body + 0.05)
        for a, p in zip(agents, pts):
            a["position"] = p
            a["yaw_deg"] = _r(draw(st.floats(-180.0, 180.0)), 1)
    curve = LipoCurve(v0=V0, v_cutoff=V_CUTOFF)
    lifes = default_lifes + [x for a in agents for x in a.get("lifespans", [])]
    limit = min(kappa_limit(u_max, curve.rate_at_cutoff(x)) for x in lifes)  # Theorem 2, eq. 32
    kappa = limit * draw(st.floats(0.2, 0.8))
    t_final = DT * round(draw(st.floats(60.0, 120.0)) / DT)
    return {
        "name": f"prop-{protocol}-{kind}", "protocol": protocol, "seed": draw(st.integers(0, 2 ** 16)),
        "domain": dom,
        "grid": {"spacing": SPACING},
        "time": {"dt": DT, "t_final": _r(t_final, 1), "log_every": 1.0},
        "coverage": {"c_star": _r(draw(st.floats(2.0, 5.0)))},
        "battery": {"t_star": t_star, "v0": V0, "v_cutoff": V_CUTOFF, "lifespans": default_lifes,
                    "schedule": draw(st.sampled_from(["theorem3", "virtual"]))},
        "automaton": {"eps1": _r(draw(st.floats(20.0, 80.0)), 1), "eps2": _r(draw(st.floats(0.3, 0.6))),
                      "eps3": 0.3, "kappa": kappa, "scan_yaw_rate": 1.0},
        "defaults": {"sensing_range": sensing, "body_radius": body, "mu": 20.0, "u_max": u_max,
                     "yaw_rate_max": 1.0, "k_u": 0.05, "k_v": 0.05, "k_w": 0.05, "k_s": 0.05},
        "agents": agents,
    }


def check_safety(data: dict, notes: bool = True) -> dict:
    """Run the scenario step by step, asserting every invariant; return the summary."""
    if notes:  # hypothesis notes exist only inside a test (not in a worker process)
        note(repr(data))
    sc = scenario_from_dict(data, source=data["name"])
    sim = Simulation(sc, arch="cpu")
    try:
        return _check_run(sim, sc)
    finally:
        if hasattr(sim, "close"):  # free the Taichi field now: a process holds only so many SNode trees
            sim.close()


def _check_run(sim: Simulation, sc) -> dict:
    n_steps = int(round(sc.t_final / sc.dt))
    safe = sim.body[:, None] + sim.body[None, :]
    iu = np.triu_indices(sc.n_agents, 1)
    E_prev = sim.E
    Q_prev = sim.coverage
    for k in range(1, n_steps + 1):
        sim.step(1)
        where = f"step {k} (t = {sim.time:.1f} s)"
        air = sim.airborne
        assert np.all(np.isfinite(sim.pos)) and np.all(np.isfinite(sim.yaw)), where
        # no collision among airborne agents
        both = air[:, None] & air[None, :]
        d = np.linalg.norm(sim.pos[:, None, :] - sim.pos[None, :, :], axis=-1)
        close = both & (d < safe)
        assert not close[iu].any(), f"{where}: pairs closer than r_i + r_j: {np.argwhere(np.triu(close, 1))}"
        # airborne agents in the domain (the guard projects them)
        if air.any():
            p = sim.pos[air]
            assert np.allclose(sim.domain.clamp(p, 0.0), p, atol=1e-9), f"{where}: agent outside the domain"
        # E never increases, covered fraction in [0, 1]
        assert sim.E <= E_prev * (1 + E_SLACK) + 1e-12, f"{where}: E rose from {E_prev!r} to {sim.E!r}"
        E_prev = sim.E
        assert 0.0 <= sim.covered_fraction <= 1.0, f"{where}: covered_fraction {sim.covered_fraction}"
        assert sim.E >= 0.0, f"{where}: E = {sim.E}"
        # Q never decreases
        if k % Q_EVERY == 0 or k == n_steps:
            Q = sim.coverage
            drop = Q_prev - Q
            assert np.all(drop <= 0.0), f"{where}: Q decreased by up to {drop.max()} at {np.argwhere(drop > 0)[:3]}"
            Q_prev = Q
    s = sim.summary()
    assert s["collisions"] == 0
    if sc.protocol == "hybrid" and sc.battery.schedule == "virtual":
        # "virtual" launches at the virtual points (README, choice 11): cutoffs may then fall closer
        # than Theorem 3's T*/N, which voids the no-stranding guarantee (see
        # test_the_virtual_schedule_can_strand_and_says_so); a stranding must still be recorded, never hidden
        for rec in s["strandings"]:
            assert rec["distance_from_O"] > sc.automaton.eps2 and not sim.airborne[rec["agent"]], rec
    else:
        assert s.get("strandings", []) == [], f"stranded: {s['strandings']}"
    if sc.protocol == "hybrid":
        eps2 = sc.automaton.eps2
        for rec in s["landings"]:
            assert rec["distance_from_O"] <= eps2, rec
        for dep in s["deployments"]:
            if dep["landing"] is not None:
                stranded = any(r["agent"] == dep["agent"] and r["time"] == dep["landing"] for r in s["strandings"])
                assert dep["landed_at_O"] != stranded, dep
        assert all(0.0 <= v for v in sim.voltage[sim.airborne])
    return s


@pytest.mark.parametrize("protocol,kind", CASES)
def test_safety_properties_hold_on_random_scenarios(arch, protocol, kind):
    """Fast suite: FAST_PER_CASE random scenarios per (protocol, domain) case."""

    @settings(settings.get_profile("safety-fast"))
    @given(random_scenario(protocol, kind))
    def run(data):
        check_safety(data)

    run()


def _check_in_worker(data: dict) -> dict:
    from taichi_cov.step.arch import init_taichi

    init_taichi("cpu")
    return check_safety(data, notes=False)


@pytest.fixture(scope="module")
def worker_pool():
    """Spawned worker processes, each recycled after WORKER_TASKS scenarios.

    Before 4ee5918 a process segfaulted while building its 46th Simulation (Taichi 1.7 heap
    corruption); the slow suite builds 60, so it keeps them in recycled workers regardless.
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"),
                             max_tasks_per_child=WORKER_TASKS) as pool:
        yield pool


WORKER_TASKS = 20


@pytest.mark.slow
@pytest.mark.parametrize("protocol,kind", CASES)
def test_safety_properties_hold_on_many_random_scenarios(worker_pool, protocol, kind):
    """Slow suite (``-m slow``): SLOW_PER_CASE random scenarios per case, each in a worker process."""

    @settings(settings.get_profile("safety-slow"))
    @given(random_scenario(protocol, kind))
    def run_many(data):
        note(repr(data))
        worker_pool.submit(_check_in_worker, data).result()

    run_many()


def test_the_generator_respects_theorem_4_and_t_star():
    """The strategy itself: N within eq. 40's bound (≤ 4), lifespans ≤ T*, loader accepts every draw."""

    @settings(max_examples=40, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
    @given(st.sampled_from(CASES).flatmap(lambda c: random_scenario(*c)))
    def gen(data):
        sc = scenario_from_dict(data)
        from taichi_cov.scenario import team_size_check

        if sc.protocol == "hybrid":
            assert team_size_check(sc).feasible
        assert 1 <= sc.n_agents <= 4
        for a in sc.agents:
            assert all(0 < x <= sc.battery.t_star for x in (a.lifespans or sc.battery.lifespans))

    gen()


VIRTUAL_STRANDING = {  # found by the fast suite (hybrid-cuboid, 3rd example), shrunk by hypothesis
    "name": "virtual-strands", "protocol": "hybrid", "seed": 0,
    "domain": {"kind": "cuboid", "size": [4.0, 4.0, 4.0]}, "grid": {"spacing": 0.5},
    "time": {"dt": 0.2, "t_final": 61.0, "log_every": 1.0}, "coverage": {"c_star": 2.0},
    "battery": {"t_star": 40.0, "v0": 12.6, "v_cutoff": 10.0, "lifespans": [37.0, 20.0], "schedule": "virtual"},
    "automaton": {"eps1": 20.0, "eps2": 0.5, "eps3": 0.3, "kappa": 0.7256849401462122, "scan_yaw_rate": 1.0},
    "defaults": {"sensing_range": 2.0, "body_radius": 0.25, "mu": 20.0, "u_max": 1.0, "yaw_rate_max": 1.0,
                 "k_u": 0.05, "k_v": 0.05, "k_w": 0.05, "k_s": 0.05},
    "agents": [{}, {}],
}


def test_the_virtual_schedule_can_strand_and_says_so(arch):
    """With ``schedule = "virtual"`` and mixed lifespans, agent 1's cutoff (57 s) and agent 0's (60 s) are
    3 s apart instead of T*/N = 20 s: agent 0 becomes power-critical only at 57 s, 3.9 m from O, and is
    stranded. The run records it (strandings, landed_at_O = False); the same scenario with
    ``"theorem3"`` lands every battery at O."""
    s = check_safety({**VIRTUAL_STRANDING, "battery": {**VIRTUAL_STRANDING["battery"], "schedule": "theorem3"}},
                     notes=False)
    assert s["strandings"] == [] and len(s["landings"]) == 2
    s = check_safety(VIRTUAL_STRANDING, notes=False)
    assert [r["agent"] for r in s["strandings"]] == [0]
    assert s["strandings"][0]["time"] == pytest.approx(60.0)
    dep = [d for d in s["deployments"] if d["agent"] == 0 and d["sortie"] == 1][0]
    assert dep["landed_at_O"] is False and dep["lifespan"] == 20.0
    cutoffs = sorted(d["nominal_cutoff"] for d in s["deployments"] if d["nominal_cutoff"] <= 61.0)
    assert min(np.diff(cutoffs)) < 40.0 / 2  # closer than Theorem 3's T*/N
