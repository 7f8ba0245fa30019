"""Theorem 4 (eq. 40, 45) and the Theorem 2 kappa limit (eq. 32)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from taichi_cov.protocol.battery import LipoCurve
from taichi_cov.model.bounds import (
    bound_eq40, bound_for, check_team_size, f_parameter, kappa_is_safe, kappa_limit, max_agents, satisfies_eq45,
)


def largest_real_root(f: float) -> float:
    F = f**3
    r = np.roots([1.0, 0.0, -F, F])
    return float(r[np.abs(r.imag) <= 1e-6 * np.abs(r)].real.max())


def test_the_papers_example_gives_31_agents():
    assert f_parameter(1.0, 1000.0, 100.0) == pytest.approx(10.0)
    assert max_agents(1.0, 1000.0, 100.0) == 31
    assert 31 < bound_eq40(10.0) < 32


def test_eq40_is_the_largest_real_root_and_its_floor_is_max_agents_on_a_dense_sweep():
    for f in np.geomspace(2.0, 1000.0, 2000)[1:]:
        root = bound_eq40(f)
        assert root == pytest.approx(largest_real_root(f), rel=1e-8), f
        n = max_agents(f, 1.0, 1.0)
        if abs(root - round(root)) > 1e-6:
            assert n == math.floor(root), f
        assert satisfies_eq45(n, f) and not satisfies_eq45(n + 1, f), f
        assert n**3 / (n - 1) <= f**3 < (n + 1) ** 3 / n, f


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=2.0, max_value=1000.0, allow_nan=False))
def test_max_agents_is_the_largest_team_meeting_eq45(f):
    n = max_agents(f, 1.0, 1.0)
    assert n >= 2
    assert n**3 <= f**3 * (n - 1)
    assert (n + 1) ** 3 > f**3 * n
    root = bound_eq40(f)
    assert root == pytest.approx(largest_real_root(f), rel=1e-8)
    assume(abs(root - round(root)) > 1e-6)
    assert n == math.floor(root)


def test_at_f_equal_2_two_agents_fit_exactly():
    assert bound_eq40(2.0) == pytest.approx(2.0)
    assert max_agents(2.0, 1.0, 1.0) == 2


@pytest.mark.parametrize("f", [0.1, 1.0, 1.8, 27 ** (1 / 3) / 4 ** (1 / 3), 1.95, 1.999])
def test_small_f_reports_no_team_of_two_with_a_message(f):
    r = bound_for(f, 1.0, 1.0)
    assert r.n_max == 0 and not r.feasible and max_agents(f, 1.0, 1.0) == 0
    assert "no team of N >= 2" in r.message and "< 8" in r.message
    assert r.n_real_root < 2
    assert r.n_real_root == pytest.approx(largest_real_root(f), rel=1e-6, abs=1e-6)


def test_eq40_is_negative_when_the_cubic_has_no_positive_root():
    assert bound_eq40(1.0) < 0  # f^3 = 1 < 27/4


def test_check_team_size_accepts_up_to_the_bound_only():
    assert check_team_size(31, 1.0, 1000.0, 100.0).feasible
    bad = check_team_size(32, 1.0, 1000.0, 100.0)
    assert not bad.feasible and bad.n_max == 31 and "32" in bad.message
    assert check_team_size(1, 0.01, 1.0, 100.0).feasible  # N = 1: Theorem 2 alone
    assert not check_team_size(2, 0.01, 1.0, 100.0).feasible
    with pytest.raises(ValueError, match="n = 0"):
        check_team_size(0, 1.0, 1000.0, 100.0)


def test_invalid_parameters_name_the_field():
    with pytest.raises(ValueError, match="u_max"):
        max_agents(0.0, 1000.0, 100.0)
    with pytest.raises(ValueError, match="radius"):
        max_agents(1.0, 1000.0, -1.0)


def test_kappa_limit_is_u_max_over_the_cutoff_slope():
    curve = LipoCurve()
    rate = curve.rate_at_cutoff(743.0)
    lim = kappa_limit(0.1, rate)
    assert lim == pytest.approx(0.1 / rate)
    assert kappa_limit(0.1, -rate) == lim
    assert kappa_is_safe(0.13, 0.1, rate)  # the paper's Table 1 value
    assert not kappa_is_safe(lim, 0.1, rate)  # eq. 32 is strict
    assert kappa_limit(1.0, 0.0) == math.inf


def test_with_kappa_below_the_limit_the_core_shrinks_no_faster_than_u_max():
    curve, T, u_max = LipoCurve(), 600.0, 0.1
    kappa = 0.99 * kappa_limit(u_max, curve.rate_at_cutoff(T))
    t = np.linspace(0.5 * T, T, 5001)  # Theorem 2's window near the cutoff
    r_cr = kappa * (curve.voltage(t, T) - curve.v_cutoff)  # eq. 30 below its cap
    assert np.max(-np.diff(r_cr) / np.diff(t)) <= u_max


@pytest.mark.parametrize("u_max,t_star,radius", [(1.0, 1e-8, 1.0), (1.0, 1e-300, 1e300), (1e300, 1e300, 1e-300),
                                                 (1.0, 1e5, 1.0), (1.0, 1e300, 1.0), (1.0, 0.01, 1.0)])
def test_extreme_f_gives_an_answer_not_an_arithmetic_error(u_max, t_star, radius):
    """Found by the CLI fuzz: f = 1e-8 divided by zero in eq. 40's cancelling branch; huge f overflowed."""
    r = bound_for(u_max, t_star, radius)
    f = r.f
    assert 0 < f < math.inf
    if f < 2:
        assert not r.feasible and r.n_max == 0 and r.n_real_root < 0
    else:
        assert r.feasible and r.n_max >= 2


@pytest.mark.parametrize("f", [1e-9, 1e-5, 0.01, 0.5, 1.0, 1.5, 1.88])
def test_the_single_real_root_below_27_4_is_a_root(f):
    n, F = bound_eq40(f), f ** 3
    assert n < 0 and abs(n ** 3 - F * n + F) <= 1e-12 * max(1.0, F, abs(n) ** 3)


def test_eq45_is_exact_for_huge_f_and_teams():
    """Found by the CLI fuzz: f^3 overflowed float for u_max = 1e300."""
    assert satisfies_eq45(10 ** 6, 1e300) and not satisfies_eq45(3, 1.88)
    assert check_team_size(3, 1e300, 1e300, 1e-300).feasible
