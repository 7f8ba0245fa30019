"""§3.1.3: the power-critical agent, the core radius (eq. 30) and the equal-volume shells."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from taichi_cov.protocol.partition import CRITICAL, GROUNDED, _shell_radii, partition, power_critical

V_CO = 10.0


def hemi_volume(r_out: float, r_in: float) -> float:
    return 0.5 * 4.0 / 3.0 * math.pi * (r_out**3 - r_in**3)  # eq. 33


def assert_tiles(p, agents, R_D):
    """The agents' intervals [inner, outer] cover [0, R_D] with no gap and no overlap."""
    iv = sorted(p.radii(a) for a in agents)
    assert iv[0][0] == 0.0 and iv[-1][1] == pytest.approx(R_D)
    for (a_in, a_out), (b_in, b_out) in zip(iv, iv[1:]):
        assert a_out == b_in  # shared boundary, nothing in between
    for lo, hi in iv:
        assert lo <= hi


def test_power_critical_is_the_argmin_over_airborne_agents():
    v = np.array([11.2, 10.4, 12.0, 10.1])
    assert power_critical(v, V_CO, [True, True, True, True]) == 3
    assert power_critical(v, V_CO, [True, True, True, False]) == 1  # the landed agent is skipped
    assert power_critical([11.0, 11.0], V_CO, [True, True]) == 0  # ties: lowest id
    with pytest.raises(ValueError, match="airborne"):
        power_critical(v, V_CO, [False] * 4)


def test_shells_have_equal_volume_eq34():
    R_D, R_cr, n = 10.0, 1.7, 6
    b = (R_D, *_shell_radii(R_D, R_cr, n), R_cr)
    vols = [hemi_volume(a, c) for a, c in zip(b, b[1:])]
    assert len(vols) == n - 1
    np.testing.assert_allclose(vols, hemi_volume(R_D, R_cr) / (n - 1), rtol=1e-12)
    assert b[1] == pytest.approx((R_D**3 - (R_D**3 - R_cr**3) / (n - 1)) ** (1 / 3))  # eq. 35
    assert np.all(np.diff(b) < 0)


def test_innermost_shell_radius_matches_theorem4_when_the_core_vanishes():
    R_D, n = 10.0, 7
    assert _shell_radii(R_D, 0.0, n)[-1] == pytest.approx(R_D / (n - 1) ** (1 / 3))


def test_shells_get_thinner_outward_footnote1():
    b = (10.0, *_shell_radii(10.0, 0.5, 8), 0.5)
    widths = -np.diff(b)
    assert np.all(np.diff(widths) > 0)  # from R_D inward each shell is wider


def test_r_cr_is_capped_at_one_nth_of_the_volume():
    v = np.array([12.6, 12.6, 12.0, 11.5])
    p = partition(v, [True] * 4, V_CO, kappa=100.0, R_D=10.0)
    assert p.i_cr == 3
    assert p.r_cr == pytest.approx((10.0**3 / 4) ** (1 / 3))
    assert hemi_volume(p.r_cr, 0.0) == pytest.approx(hemi_volume(10.0, 0.0) / 4)


@pytest.mark.parametrize("margin", [0.0, 0.1, 0.5, 1.3])
def test_r_cr_is_linear_in_voltage_margin_below_the_cap(margin):
    kappa = 2.0
    p = partition([12.0, V_CO + margin, 12.5], [True] * 3, V_CO, kappa=kappa, R_D=10.0)
    assert p.i_cr == 1
    assert p.r_cr == pytest.approx(kappa * margin)  # eq. 30
    assert p.radii(1) == (0.0, p.r_cr)


def test_r_cr_is_clipped_at_zero_past_the_cutoff():
    p = partition([12.0, 9.8], [True, True], V_CO, kappa=2.0, R_D=10.0)
    assert p.r_cr == 0.0 and p.radii(1) == (0.0, 0.0)


def test_shells_are_assigned_by_decreasing_voltage_from_outside_in():
    v = [11.0, 12.5, 10.2, 11.8]
    p = partition(v, [True] * 4, V_CO, kappa=0.5, R_D=10.0)
    assert p.i_cr == 2
    assert p.order == (1, 3, 0)  # V_i1 > V_i2 > V_i3
    assert p.shell == (3, 1, CRITICAL, 2)
    assert p.outer_agent == 1 and p.outer[1] == 10.0
    assert p.outer[3] == p.inner[1] and p.outer[0] == p.inner[3] and p.inner[0] == p.r_cr


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(9.5, 12.6), min_size=1, max_size=9), st.integers(0, 2**16),
       st.floats(0.01, 100.0), st.sampled_from(["hold", "release"]))
def test_subdomains_tile_the_radius_without_gaps_or_overlaps(volts, seed, kappa, grounded):
    rng = np.random.default_rng(seed)
    air = rng.random(len(volts)) < 0.7
    air[rng.integers(len(volts))] = True
    R_D = 25.0
    p = partition(volts, air, V_CO, kappa, R_D, grounded=grounded)
    owners = range(len(volts)) if grounded == "hold" else np.flatnonzero(air)
    if p.n >= 2:
        assert_tiles(p, owners, R_D)
        vols = [hemi_volume(p.outer[a], p.inner[a]) for a in owners if p.shell[a] >= 1]
        np.testing.assert_allclose(vols, hemi_volume(R_D, p.r_cr) / (p.n - 1), rtol=1e-9)
    assert p.i_cr is not None and air[p.i_cr]
    assert p.i_cr == power_critical(volts, V_CO, air)


def test_hold_policy_grounded_agents_keep_the_outer_shells_and_n_is_the_team():
    v = [11.0, 10.5, 12.0, 10.0]  # agent 3 just landed at ~V^co
    air = [True, True, True, False]
    p = partition(v, air, V_CO, kappa=0.5, R_D=10.0)
    assert p.n == 4 and p.n_air == 3
    assert p.i_cr == 1  # not the landed agent although its voltage is lowest
    assert p.order == (3, 2, 0)  # the grounded agent ranks above every airborne one
    assert p.outer_agent is None  # shell 1 is held on the pad: no airborne agent may roam all of D
    assert p.in_subdomain(2, p.outer[2]) and not p.in_subdomain(2, p.outer[2] + 1e-9)
    assert not p.in_subdomain(3, 0.0)  # not airborne
    assert_tiles(p, range(4), 10.0)


def test_hold_policy_a_takeoff_moves_no_airborne_agent():
    before = partition([11.0, 10.5, 12.0, 10.0], [True, True, True, False], V_CO, 0.5, 10.0)
    after = partition([11.0, 10.5, 12.0, 12.6], [True] * 4, V_CO, 0.5, 10.0)
    for a in (0, 1, 2):
        assert after.radii(a) == before.radii(a)
    assert after.outer_agent == 3


def test_release_policy_counts_only_airborne_agents():
    v = [11.0, 10.5, 12.0, 10.0]
    p = partition(v, [True, True, True, False], V_CO, kappa=100.0, R_D=10.0, grounded="release")
    assert p.n == 3 and p.i_cr == 1
    assert p.r_cr == pytest.approx((1000.0 / 3) ** (1 / 3))
    assert p.shell[3] == GROUNDED and p.radii(3) == (0.0, 0.0)
    assert p.outer_agent == 2 and p.in_subdomain(2, 10.0)
    assert_tiles(p, [0, 1, 2], 10.0)


@pytest.mark.parametrize("grounded,cap", [("hold", (1000.0 / 3) ** (1 / 3)), ("release", 10.0)])
def test_a_lone_airborne_agent_is_critical_and_retracts_with_its_battery(grounded, cap):
    for margin, expect in [(2.6, min(cap, 5.0 * 2.6)), (1.0, min(cap, 5.0)), (0.2, 1.0), (0.0, 0.0)]:
        p = partition([V_CO + margin, 12.6, 12.6], [True, False, False], V_CO, kappa=5.0, R_D=10.0,
                      grounded=grounded)
        assert p.i_cr == 0 and p.shell[0] == CRITICAL
        assert p.r_cr == pytest.approx(expect)
        assert p.outer_agent is None  # it may still be sent home by subdomain transfer
        assert p.in_subdomain(0, p.r_cr) and not p.in_subdomain(0, p.r_cr + 1e-6)


def test_nobody_airborne_gives_no_critical_agent():
    p = partition([12.6, 12.6], [False, False], V_CO, 0.5, 10.0)
    assert p.i_cr is None and p.n_air == 0 and p.shell == (GROUNDED, GROUNDED)


def test_a_custom_shell_radii_function_is_used_and_checked():
    calls = []

    def full(R_D, R_cr, n):  # returns all N boundaries, like a geometry module might
        calls.append(n)
        return (R_D, *_shell_radii(R_D, R_cr, n), R_cr)

    p = partition([11.0, 12.0, 11.5], [True] * 3, V_CO, 0.5, 10.0, shell_radii_fn=full)
    q = partition([11.0, 12.0, 11.5], [True] * 3, V_CO, 0.5, 10.0)
    assert calls == [3] and p.boundaries == q.boundaries
    with pytest.raises(ValueError, match="shell_radii_fn returned"):
        partition([11.0, 12.0, 11.5], [True] * 3, V_CO, 0.5, 10.0, shell_radii_fn=lambda a, b, n: (1.0, 2.0, 3.0, 4.0))


def test_partition_validates_inputs():
    with pytest.raises(ValueError, match="kappa"):
        partition([11.0], [True], V_CO, 0.0, 10.0)
    with pytest.raises(ValueError, match="R_D"):
        partition([11.0], [True], V_CO, 1.0, 0.0)
    with pytest.raises(ValueError, match="airborne has shape"):
        partition([11.0, 12.0], [True], V_CO, 1.0, 10.0)
    with pytest.raises(ValueError, match="grounded"):
        partition([11.0], [True], V_CO, 1.0, 10.0, grounded="maybe")


@pytest.mark.parametrize("grounded", ["hold", "release"])
def test_shell_bounds_equal_the_partition_bitwise_on_random_teams(grounded):
    from taichi_cov.protocol.partition import shell_bounds

    rng = np.random.default_rng(7)
    for case in range(300):
        n = int(rng.integers(1, 40))
        v = np.round(rng.uniform(10.0, 12.6, n), int(rng.integers(1, 4)))  # rounding makes voltage ties
        air = rng.random(n) < rng.uniform(0.1, 1.0)
        kappa, R_D = float(rng.uniform(0.5, 20.0)), float(rng.uniform(1.0, 50.0))
        p = partition(v, air, 10.0, kappa, R_D, grounded=grounded)
        b = shell_bounds(v, air, 10.0, kappa, R_D, grounded=grounded)
        assert (b.i_cr, b.outer_agent, b.n_air) == (p.i_cr, p.outer_agent, p.n_air), case
        assert np.array_equal(b.inner, np.array(p.inner)) and np.array_equal(b.outer, np.array(p.outer)), case
