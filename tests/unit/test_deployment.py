"""Remark 3 / Theorem 3: the deployment schedule."""
from __future__ import annotations

import numpy as np
import pytest

from taichi_cov.protocol.battery import PAPER_LIFESPANS, PAPER_T_STAR
from taichi_cov.protocol.deployment import Sortie, active_sortie, airborne_mask, deployment_schedule

# The paper's trial: batteries 1..6 used in order by agents 1, 2, 3, 1, 2, 3 (our ids 0, 1, 2).
PAPER_BY_AGENT = [[PAPER_LIFESPANS[0], PAPER_LIFESPANS[3]],
                  [PAPER_LIFESPANS[1], PAPER_LIFESPANS[4]],
                  [PAPER_LIFESPANS[2], PAPER_LIFESPANS[5]]]


def test_nominal_launches_match_the_papers_table_2():
    s = deployment_schedule(PAPER_BY_AGENT, PAPER_T_STAR, t_end=1980.0)
    assert [x.nominal for x in s] == [0.0, 330.0, 660.0, 990.0, 1320.0, 1650.0]
    assert [x.agent for x in s] == [0, 1, 2, 0, 1, 2]
    assert [x.lifespan for x in s] == list(PAPER_LIFESPANS)


def test_takeoff_is_nominal_plus_waiting_period():
    for x in deployment_schedule(PAPER_BY_AGENT, PAPER_T_STAR, t_end=5000.0):
        assert x.takeoff == x.nominal + (PAPER_T_STAR - x.lifespan)
        assert x.waiting == PAPER_T_STAR - x.lifespan
        assert x.cutoff == x.takeoff + x.lifespan


def test_theorem3_cutoffs_are_spaced_exactly_t_star_over_n_across_wraparounds():
    s = deployment_schedule(PAPER_BY_AGENT, PAPER_T_STAR, t_end=10 * PAPER_T_STAR)
    assert len(s) >= 25
    cut = np.array([x.cutoff for x in s])
    np.testing.assert_array_equal(np.diff(cut), PAPER_T_STAR / 3)
    assert cut[0] == PAPER_T_STAR  # t_N^co = T* in the proof


@pytest.mark.parametrize("n", [2, 3, 5, 7])
def test_theorem3_holds_for_uneven_lifespans_and_battery_counts(n):
    rng = np.random.default_rng(n)
    t_star = 1000.0
    by_agent = [list(rng.uniform(100.0, t_star, size=rng.integers(1, 4))) for _ in range(n)]
    s = deployment_schedule(by_agent, t_star, t_end=8 * t_star)
    np.testing.assert_allclose(np.diff([x.cutoff for x in s]), t_star / n, rtol=0, atol=1e-9)
    for x in s:  # the k-th sortie flies the k-th battery, cycling
        assert x.lifespan == by_agent[x.agent][x.sortie % len(by_agent[x.agent])]
        assert x.battery_index == x.sortie % len(by_agent[x.agent])


def test_an_agent_lands_at_its_next_virtual_point_and_agents_deploy_in_id_order():
    s = deployment_schedule(PAPER_BY_AGENT, PAPER_T_STAR, t_end=4000.0)
    by_agent: dict[int, list[Sortie]] = {}
    for x in s:
        by_agent.setdefault(x.agent, []).append(x)
    for flights in by_agent.values():
        for a, b in zip(flights, flights[1:]):
            assert a.cutoff == b.nominal <= b.takeoff
    assert [x.agent for x in s[:3]] == [0, 1, 2]


def test_sorties_are_those_whose_virtual_point_is_before_t_end():
    assert [x.nominal for x in deployment_schedule([[743.0]], 990.0, t_end=990.0)] == [0.0]
    s = deployment_schedule([[743.0]], 990.0, t_end=990.5)
    assert [x.takeoff for x in s] == [247.0, 1237.0]  # the second takes off after t_end
    assert deployment_schedule([[743.0]], 990.0, t_end=0.0) == []


def test_airborne_mask_and_active_sortie():
    s = deployment_schedule(PAPER_BY_AGENT, PAPER_T_STAR, t_end=3000.0)
    assert airborne_mask(s, 3, 100.0).tolist() == [False, False, False]
    assert airborne_mask(s, 3, 600.0).tolist() == [True, True, False]
    assert airborne_mask(s, 3, 1000.0).tolist() == [False, True, True]  # agent 0 landed at 990
    assert active_sortie(s, 0, 1000.0) is None
    assert active_sortie(s, 0, 1300.0).sortie == 1


def test_t_star_must_bound_every_lifespan():
    with pytest.raises(ValueError, match=r"lifespans_by_agent\[1\]\[0\] = 1000.0: .*T\* must bound every lifespan"):
        deployment_schedule([[500.0], [1000.0]], 990.0, 5000.0)
    with pytest.raises(ValueError, match=r"lifespans_by_agent\[0\]"):
        deployment_schedule([[]], 990.0, 5000.0)
    with pytest.raises(ValueError, match="t_end"):
        deployment_schedule([[500.0]], 990.0, -1.0)
