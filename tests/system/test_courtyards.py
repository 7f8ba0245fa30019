"""Courtyards and rings bring everyone home (issue 34, item 4; README deviations 98–99).

A ring-shaped building has two ways home round its court, and every flight round the court's inner
corners aims at the same route points: two agents meeting there head-on used to hold each other still
under the barrier until one stranded. The right of way (`protocol.right_of_way.give_way`) makes one
yield; a domain with a passage two agents cannot pass in gets a warning at load; battery_modes.png
draws a stranded agent as stranded.
"""
from __future__ import annotations

import json
import types

import numpy as np
import pytest

from taichi_cov.domain import build_domain, build_grid, geodesic_for
from taichi_cov.scenario.loading import load_scenario, scenario_from_dict
from geometry.geodesic import narrow_passages
from taichi_cov.protocol.right_of_way import give_way


def ring(court: float = 12.0, wing: float = 6.0, height: float = 3.0) -> list[list[float]]:
    """Four wings ``wing`` wide round a square court ``court`` wide, centred on the world origin."""
    a, b = court / 2, court / 2 + wing
    return [[-b, -b, 0.0, b, -a, height], [-b, a, 0.0, b, b, height],
            [-b, -a, 0.0, -a, a, height], [a, -a, 0.0, b, a, height]]


def ring_scenario(tmp_path, name: str, boxes, station) -> str:
    """A scenario on ``building``'s team and settings with its domain swapped for ``boxes``."""
    p = tmp_path / f"{name}.toml"
    p.write_text(f'base = "building"\nname = "{name}"\n[domain]\nkind = "boxes"\n'
                 f"boxes = {json.dumps(boxes)}\nstation = {json.dumps(station)}\n")
    return str(p)


def field_of(path):
    sc = load_scenario(path)
    dom = build_domain(sc)
    return sc, geodesic_for(sc, dom, build_grid(sc, dom))


def _state(pos, speed, airborne=None):
    pos = np.asarray(pos, dtype=np.float64)
    n = len(pos)
    return types.SimpleNamespace(position=pos, last_speed=np.asarray(speed, dtype=np.float64),
                                 airborne=np.ones(n, bool) if airborne is None else np.asarray(airborne))


# the court of the issue, station [0, -9, 0] in the south wing: the court's south-west corner is at
# (-6, 3) from O; agent 0 in the west wing above it, agent 1 in the south wing beside it
HEAD_ON = [[-6.18, 3.33, 1.73], [-5.77, 2.83, 1.69]]


@pytest.fixture(scope="module")
def court(tmp_path_factory):
    return field_of(ring_scenario(tmp_path_factory.mktemp("court"), "court", ring(), [0.0, -9.0, 0.0]))


def _give_way(geo, st, track, aims, transfer=None):
    transfer = np.zeros(len(track), bool) if transfer is None else transfer
    return give_way(geo, st, np.asarray(track), aims, transfer, np.full(len(st.position), 0.3),
                    np.full(len(st.position), 2.5), 0.25)


# each aims through the other round the corner
THROUGH = np.array([[-5.77, 2.80, 1.70], [-6.25, 3.40, 1.74]])


def test_head_on_pair_at_the_court_corner_makes_the_lower_right_of_way_step_aside(court):
    sc, geo = court
    st = _state(HEAD_ON, [0.0, 0.0])
    out = _give_way(geo, st, [0, 1], THROUGH)
    np.testing.assert_array_equal(out[0], THROUGH[0])  # agent 0 (lower id) keeps its way
    assert not np.allclose(out[1], THROUGH[1])  # agent 1 steps aside
    assert geo.visible(st.position[1], out[1])[0]  # inside the domain
    # off agent 0's line of flight by at least the barrier's zone less a voxel
    a, b = st.position[0], THROUGH[0]
    t = np.clip((out[1] - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    assert np.linalg.norm(out[1] - (a + t * (b - a))) > 0.5


def test_a_critical_agent_on_its_way_home_has_the_right_of_way_over_a_lower_id(court):
    sc, geo = court
    st = _state(HEAD_ON[::-1], [0.0, 0.0])
    aims = THROUGH[::-1].copy()
    out = _give_way(geo, st, [0, 1], aims, np.array([False, True]))
    np.testing.assert_array_equal(out[1], aims[1])
    assert not np.allclose(out[0], aims[0])


def test_the_yield_does_not_wait_for_a_stop(court):
    """The held agent's last_speed (before the safety guard) reads U_max every other step in a held pair:
    a yield only to a stopped agent stepped aside and back every 0.6 s for 110 s in the courtyard."""
    sc, geo = court
    for speeds in ([1.0, 1.0], [1.0, 0.0], [0.0, 1.0]):
        out = _give_way(geo, _state(HEAD_ON, speeds), [0, 1], THROUGH)
        np.testing.assert_array_equal(out[0], THROUGH[0])
        assert not np.allclose(out[1], THROUGH[1])


def test_a_flight_behind_one_going_its_way_keeps_its_route_and_nothing_is_copied(court):
    sc, geo = court
    st = _state(HEAD_ON, [1.0, 1.0])
    aims = np.array([[-6.9, 4.2, 1.73], THROUGH[1]])  # agent 0 flies on away from agent 1; 1 follows it
    assert _give_way(geo, st, [0, 1], aims) is aims


def test_a_flight_before_one_hovering_in_its_yaw_sweep_keeps_its_route(court):
    """The built-in building's deployments: an agent leaving O with one hovering in its yaw sweep (not
    tracking) in its way: no yield (the barrier takes it round; a yield there changed the run)."""
    sc, geo = court
    st = _state([[0.0, 0.0, 0.0], [0.40, 1.04, 0.48]], [0.0, 0.0])
    aims = np.array([[0.8, 2.1, 1.0]])  # agent 0's aim, through agent 1
    assert _give_way(geo, st, [0], aims) is aims


def test_flights_farther_apart_than_the_barriers_reach_keep_their_routes(court):
    sc, geo = court
    far = [[-6.18, 5.33, 1.73], [-5.77, 0.83, 1.69]]  # 4.5 m apart, each aiming at the other
    aims = np.array([far[1], far[0]])
    assert _give_way(geo, _state(far, [0.0, 0.0]), [0, 1], aims) is aims


@pytest.mark.parametrize("court_w, wing_w, station", [(12.0, 6.0, [0.0, -9.0, 0.0]), (8.0, 4.0, [-7.0, -7.0, 0.0]),
                                                      (16.0, 5.0, [10.5, 0.0, 0.0])])
def test_rings_with_doors_wider_than_the_barrier_zone_load_without_a_warning(tmp_path, court_w, wing_w, station):
    sc, geo = field_of(ring_scenario(tmp_path, "ring", ring(court_w, wing_w), station))
    assert narrow_passages(geo, 1.075) == 0


def test_building_with_the_default_barrier_zone_is_warned_about_at_load(caplog):
    from taichi_cov.step.simulation import narrow_passage_warnings

    sc = scenario_from_dict({"base": "building", "global": {"r_z_fraction": 0.5}})
    dom = build_domain(sc)
    geo = geodesic_for(sc, dom, build_grid(sc, dom))
    with caplog.at_level("WARNING", logger="taichi_cov"):
        msgs = narrow_passage_warnings(sc, geo)
    assert len(msgs) == 1 and "R_z = 1.55 m" in msgs[0] and "global.r_z_fraction = 0.5" in msgs[0]
    assert "1386 of 9894 domain voxels" in caplog.text
    assert narrow_passage_warnings(load_scenario("building"), geo) == []  # its own 0.25: no warning


def test_battery_modes_draws_a_stranded_agent_as_stranded(tmp_path):
    from taichi_cov.pictures.plots import MODE_NAMES, mode_band

    data = types.SimpleNamespace(n=2, t=np.arange(5.0), mode=np.full((5, 2), MODE_NAMES.index("GROUND")),
                                 summary={"strandings": [{"agent": 1, "time": 3.0}]})
    band = mode_band(data)
    assert list(band[:, 1]) == [5, 5, 5, len(MODE_NAMES), len(MODE_NAMES)]
    assert list(band[:, 0]) == [5] * 5


@pytest.mark.slow
@pytest.mark.parametrize("court_w, wing_w, station", [(12.0, 6.0, [0.0, -9.0, 0.0]), (8.0, 4.0, [-7.0, -7.0, 0.0]),
                                                      (16.0, 5.0, [10.5, 0.0, 0.0])])
def test_courtyard_runs_bring_everyone_home(tmp_path, court_w, wing_w, station):
    """The issue's courtyard (one agent stranded at 510 s, 7.2 m from O, before deviation 98), a smaller
    ring with the station in a corner, and a larger one with the station in a wing (one agent stranded
    at 390 s, 8.75 m from O, before): 600 s, no stranding, no collision."""
    from taichi_cov.step.simulation import Simulation

    sc = load_scenario(ring_scenario(tmp_path, "ring", ring(court_w, wing_w), station))
    res = Simulation(sc).run(t_final=600.0)
    assert res.summary["strandings"] == [] and res.summary["collisions"] == 0
