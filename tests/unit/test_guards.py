"""Appendix 6.1: the twelve guards, the priority of subdomain transfer, the watchdog."""
from __future__ import annotations

import math
from dataclasses import replace

import pytest

from taichi_cov.protocol.automaton import (
    EDGES, GuardInput, Guards, Mode, Watchdog, next_mode, scan_counters_after, wrap_angle,
    g_global_to_local, g_global_to_scan_move, g_global_to_transfer, g_local_to_global, g_local_to_transfer,
    g_scan_move_to_global, g_scan_move_to_local, g_scan_move_to_scan_yaw, g_scan_move_to_transfer,
    g_scan_yaw_to_scan_move, g_scan_yaw_to_transfer, g_transfer_to_local,
)

G = Guards(eps1=1.0, eps2=0.2, eps3=0.3)
# A neutral base: coverage rate sufficient, inside, far from any target, mid-scan.
BASE = GuardInput(e_hat=-5.0, in_subdomain=True, dist_to_target=5.0, yaw_error=1.0, wp_index=3, yaw_swept=1.0)

# (edge, guard, source, target, a state that satisfies the guard, a state that does not)
CASES = [
    ("G(z0,z1)", g_local_to_global, Mode.LOCAL, Mode.GLOBAL,
     replace(BASE, e_hat=-0.5), replace(BASE, e_hat=-1.0)),
    ("G(z1,z0)", g_global_to_local, Mode.GLOBAL, Mode.LOCAL,
     replace(BASE, dist_to_target=0.1, yaw_error=0.1), replace(BASE, dist_to_target=0.1, yaw_error=0.4)),
    ("G(z1,z2)", g_global_to_transfer, Mode.GLOBAL, Mode.TRANSFER,
     replace(BASE, in_subdomain=False), BASE),
    ("G(z0,z2)", g_local_to_transfer, Mode.LOCAL, Mode.TRANSFER,
     replace(BASE, in_subdomain=False), BASE),
    ("G(z2,z0)", g_transfer_to_local, Mode.TRANSFER, Mode.LOCAL,
     BASE, replace(BASE, in_subdomain=False)),
    ("G(z1,z3)", g_global_to_scan_move, Mode.GLOBAL, Mode.SCAN_MOVE,
     replace(BASE, dist_to_target=0.1, yaw_error=-0.1, e_hat=0.5),
     replace(BASE, dist_to_target=0.25, yaw_error=-0.1, e_hat=0.5)),
    ("G(z3,z1)", g_scan_move_to_global, Mode.SCAN_MOVE, Mode.GLOBAL,
     replace(BASE, wp_index=14, e_hat=0.5), replace(BASE, wp_index=13, e_hat=0.5)),
    ("G(z3,z2)", g_scan_move_to_transfer, Mode.SCAN_MOVE, Mode.TRANSFER,
     replace(BASE, in_subdomain=False), BASE),
    ("G(z3,z0)", g_scan_move_to_local, Mode.SCAN_MOVE, Mode.LOCAL,
     replace(BASE, wp_index=14), replace(BASE, wp_index=13)),
    ("G(z3,z4)", g_scan_move_to_scan_yaw, Mode.SCAN_MOVE, Mode.SCAN_YAW,
     replace(BASE, dist_to_target=0.19), replace(BASE, dist_to_target=0.2)),
    ("G(z4,z3)", g_scan_yaw_to_scan_move, Mode.SCAN_YAW, Mode.SCAN_MOVE,
     replace(BASE, yaw_swept=2 * math.pi), replace(BASE, yaw_swept=2 * math.pi - 1e-3)),
    ("G(z4,z2)", g_scan_yaw_to_transfer, Mode.SCAN_YAW, Mode.TRANSFER,
     replace(BASE, in_subdomain=False), BASE),
]


def test_the_edge_table_is_exactly_the_papers_twelve_edges():
    edges = {(src, dst) for src, out in EDGES.items() for dst, _ in out}
    z = Mode
    paper = {(z.LOCAL, z.GLOBAL), (z.GLOBAL, z.LOCAL), (z.GLOBAL, z.TRANSFER), (z.LOCAL, z.TRANSFER),
             (z.TRANSFER, z.LOCAL), (z.GLOBAL, z.SCAN_MOVE), (z.SCAN_MOVE, z.GLOBAL), (z.SCAN_MOVE, z.TRANSFER),
             (z.SCAN_MOVE, z.LOCAL), (z.SCAN_MOVE, z.SCAN_YAW), (z.SCAN_YAW, z.SCAN_MOVE), (z.SCAN_YAW, z.TRANSFER)}
    assert edges == paper
    assert {c[1] for c in CASES} == {fn for out in EDGES.values() for _, fn in out}


@pytest.mark.parametrize("name,guard,src,dst,yes,no", CASES, ids=[c[0] for c in CASES])
def test_a_state_satisfying_the_guard_takes_the_edge(name, guard, src, dst, yes, no):
    assert guard(yes, G)
    assert next_mode(src, yes, G) == dst


@pytest.mark.parametrize("name,guard,src,dst,yes,no", CASES, ids=[c[0] for c in CASES])
def test_a_state_violating_the_guard_stays(name, guard, src, dst, yes, no):
    assert not guard(no, G)
    assert next_mode(src, no, G) == src


@pytest.mark.parametrize("src", [Mode.LOCAL, Mode.GLOBAL, Mode.SCAN_MOVE, Mode.SCAN_YAW])
def test_transfer_wins_over_every_other_edge(src):
    # Outside the subdomain, and every other condition of src's edges met: the same state moved
    # inside takes another edge, so only the priority makes it transfer.
    x = GuardInput(e_hat=0.0, in_subdomain=False, dist_to_target=0.0, yaw_error=0.0, wp_index=14,
                   yaw_swept=10.0)
    assert next_mode(src, x, G) == Mode.TRANSFER
    assert EDGES[src][0][0] == Mode.TRANSFER  # evaluated first
    inside = replace(x, in_subdomain=True)
    assert next_mode(src, inside, G) not in (src, Mode.TRANSFER)


def test_a_finished_scan_leaves_before_capturing_another_sub_waypoint():
    x = replace(BASE, wp_index=14, dist_to_target=0.0, e_hat=0.5)
    assert g_scan_move_to_scan_yaw(x, G)
    assert next_mode(Mode.SCAN_MOVE, x, G) == Mode.GLOBAL


@pytest.mark.parametrize("src", [Mode.LOCAL, Mode.GLOBAL, Mode.SCAN_MOVE, Mode.SCAN_YAW])
def test_the_outer_agent_never_enters_transfer(src):
    x = replace(BASE, in_subdomain=False, is_outer_agent=True, dist_to_target=0.0, yaw_error=0.0,
                e_hat=0.0, wp_index=14, yaw_swept=7.0)
    assert next_mode(src, x, G) == src
    for g in (g_local_to_transfer, g_global_to_transfer, g_scan_move_to_transfer, g_scan_yaw_to_transfer):
        assert not g(x, G)


def test_outer_agent_in_transfer_returns_to_local_once_in_the_domain():
    x = replace(BASE, is_outer_agent=True)
    assert next_mode(Mode.TRANSFER, x, G) == Mode.LOCAL


def test_ground_mode_has_no_guarded_exit():
    x = replace(BASE, in_subdomain=False, e_hat=0.0)
    assert next_mode(Mode.GROUND, x, G) == Mode.GROUND
    assert next_mode(Mode.GROUND, BASE, G) == Mode.GROUND


def test_yaw_step_dpsi_ends_the_sweep_one_step_early():
    g = Guards(eps1=1.0, dpsi=0.01)
    assert g_scan_yaw_to_scan_move(replace(BASE, yaw_swept=2 * math.pi - 0.01), g)
    assert not g_scan_yaw_to_scan_move(replace(BASE, yaw_swept=2 * math.pi - 0.02), g)


def test_a_full_scan_visits_thirteen_sub_waypoints_then_leaves():
    mode, wp, swept, visits = Mode.GLOBAL, 1, 0.0, 0
    at_wp = dict(e_hat=0.5, in_subdomain=True, dist_to_target=0.0, yaw_error=0.0)
    for _ in range(200):
        x = GuardInput(wp_index=wp, yaw_swept=swept, **at_wp)
        new = next_mode(mode, x, G)
        wp, swept = scan_counters_after(mode, new, wp, swept)
        visits += (mode, new) == (Mode.SCAN_MOVE, Mode.SCAN_YAW)
        mode = new
        if mode == Mode.SCAN_YAW:
            swept += 2 * math.pi  # one revolution per step
        if mode == Mode.GLOBAL and visits:
            break
    assert visits == 13 and mode == Mode.GLOBAL and wp == 14


def test_guard_input_rejects_unwrapped_yaw_and_bad_counters():
    with pytest.raises(ValueError, match="yaw_error"):
        GuardInput(e_hat=0.0, in_subdomain=True, yaw_error=4.0)
    with pytest.raises(ValueError, match="wp_index"):
        GuardInput(e_hat=0.0, in_subdomain=True, wp_index=0)
    with pytest.raises(ValueError, match="eps2"):
        Guards(eps2=0.0)
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert -math.pi < wrap_angle(-3.5) <= math.pi


def test_watchdog_fires_after_hold_time_and_not_before():
    w = Watchdog(hold_time=5.0, min_speed=0.01)
    slow = [0.001, 0.002]
    assert not w.update(0.0, slow)
    assert not w.update(4.9, slow)
    assert w.update(5.0, slow)
    # re-armed: fires again only after another hold_time
    assert not w.update(9.9, slow)
    assert w.update(10.0, slow)


def test_watchdog_resets_when_any_global_agent_moves():
    w = Watchdog(hold_time=5.0, min_speed=0.01)
    assert not w.update(0.0, [0.0, 0.0])
    assert not w.update(3.0, [0.0, 0.5])
    assert not w.update(7.0, [0.0, 0.0])
    assert not w.update(11.9, [0.0, 0.0])
    assert w.update(12.0, [0.0, 0.0])


def test_watchdog_needs_multiple_global_agents_and_monotone_time():
    w = Watchdog(hold_time=1.0, min_speed=0.01)
    assert not w.update(0.0, [0.0])
    assert not w.update(5.0, [0.0])
    assert not w.update(6.0, [])
    with pytest.raises(ValueError, match="previous t"):
        w.update(1.0, [0.0, 0.0])
    assert Watchdog(hold_time=1.0, min_speed=0.01, min_agents=1).update(0.0, [0.0]) is False


def test_guards_on_team_arrays_take_the_same_edges_as_agent_by_agent():
    """next_modes evaluates the twelve guards on (N,) arrays in one pass: the same edge per agent as
    next_mode on that agent's scalars, for random teams in every mode."""
    import numpy as np

    from taichi_cov.protocol.automaton import next_modes

    rng = np.random.default_rng(3)
    for case in range(50):
        n = int(rng.integers(1, 60))
        x = GuardInput(e_hat=rng.uniform(-3, 3, n), in_subdomain=rng.random(n) < 0.7,
                       dist_to_target=rng.choice([0.05, 0.15, 0.25, 3.0, math.inf], n),
                       yaw_error=rng.uniform(-math.pi + 1e-9, math.pi, n) * rng.choice([1.0, 0.05], n),
                       wp_index=rng.integers(1, 16, n), yaw_swept=rng.uniform(0, 7, n),
                       is_outer_agent=rng.random(n) < 0.2)
        mode = rng.integers(0, len(Mode), n)
        got = next_modes(mode, x, G)
        for i in range(n):
            xi = GuardInput(e_hat=float(x.e_hat[i]), in_subdomain=bool(x.in_subdomain[i]),
                            dist_to_target=float(x.dist_to_target[i]), yaw_error=float(x.yaw_error[i]),
                            wp_index=int(x.wp_index[i]), yaw_swept=float(x.yaw_swept[i]),
                            is_outer_agent=bool(x.is_outer_agent[i]))
            assert got[i] == next_mode(Mode(int(mode[i])), xi, G), (case, i)


def test_a_bad_value_in_a_team_guard_input_is_refused_naming_the_field():
    import numpy as np

    with pytest.raises(ValueError, match="GuardInput.e_hat"):
        GuardInput(e_hat=np.array([0.0, np.nan]), in_subdomain=np.array([True, True]))
    with pytest.raises(ValueError, match="GuardInput.wp_index"):
        GuardInput(e_hat=np.zeros(2), in_subdomain=np.ones(2, bool), wp_index=np.array([1, 0]))
