"""The plan cache (issue 32 item 3, deviation 124): the parts of a plan that do not read Q — eq. 51's points
around a waypoint and the cubes a shell selects — are computed once per input and are the same arrays; a run
with the cache is bitwise the run without it."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "system"))
from small_scenarios import small_hybrid  # noqa: E402

from taichi_cov.protocol.planning import PlanCache, arrival_geometry  # noqa: E402


def _protocol_parts():
    from taichi_cov.step.simulation import Simulation

    sim = Simulation(small_hybrid())
    return sim


def test_a_repeated_waypoint_reads_its_arrival_points_from_the_cache_bitwise_and_read_only():
    with _protocol_parts() as sim:
        proto = sim.protocol
        cache = PlanCache()
        p = np.array([1.0, -0.5, 2.0])
        want = arrival_geometry(sim.grid, proto.domain, p, 2.5, 0.0, 6.0)
        first = cache.arrival(sim.grid, proto.domain, p, 2.5, 0.0, 6.0)
        again = cache.arrival(sim.grid, proto.domain, p.copy(), 2.5, 0.0, 6.0)
        assert again is first and (cache.lookups, cache.hits) == (2, 1) and cache.hit_rate() == 0.5
        for a, b in zip(first, want):
            assert a.tobytes() == b.tobytes() and not a.flags.writeable
        other = cache.arrival(sim.grid, proto.domain, p, 2.5, 1.0, 6.0)  # another shell: another entry
        assert cache.hits == 1 and len(other[0]) < len(first[0])


def test_the_cache_starts_again_empty_at_its_limit():
    cache = PlanCache(limit=2)
    boxes = type("Boxes", (), {"select": lambda self, i, o: np.array([int(i), int(o)])})()
    for inner in (0.0, 1.0, 2.0):
        cache.select(boxes, 1.0, inner, 5.0)
    assert len(cache._select) == 1 and cache.hits == 0
    assert cache.select(boxes, 1.0, 2.0, 5.0).tolist() == [2, 5] and cache.hits == 1


def test_a_run_with_the_plan_cache_is_bitwise_the_run_without_it_and_its_plans_hit(monkeypatch):
    from taichi_cov.step.simulation import Simulation

    def run():
        with Simulation(small_hybrid()) as sim:
            sim.step(600)
            return (sim.protocol.plan_cache, sim.team.plans, np.asarray(sim.series.pos).tobytes(),
                    np.asarray(sim.series.E).tobytes(), sim.coverage.tobytes())

    cache, plans, *cached = run()
    assert plans > 2 and cache.hits > 0
    monkeypatch.setattr(PlanCache, "_get", lambda self, table, key, make: make())  # every lookup computes
    _, plans_off, *uncached = run()
    assert plans_off == plans and cached == uncached


def test_the_teams_of_a_batch_of_one_layout_share_one_plan_cache():
    from taichi_cov.step.teams import batch_field, release_batch, share_plan_cache
    from taichi_cov.step.simulation import Simulation

    base = small_hybrid()
    slabs = batch_field(base, 3)
    sims = [Simulation(base.with_overrides(seed=s), field=slab) for s, slab in zip((1, 2, 3), slabs)]
    try:
        assert len({id(s.protocol.plan_cache) for s in sims}) == 3
        share_plan_cache(sims)
        assert len({id(s.protocol.plan_cache) for s in sims}) == 1
    finally:
        for s in sims:
            s.close()
        release_batch(slabs)
