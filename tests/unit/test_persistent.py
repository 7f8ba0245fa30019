"""Persistent-coverage metrics, the sizing bound and the decay settings of a scenario (issue 16)."""
import math

import numpy as np
import pytest

from taichi_cov.model import reference as ref
from taichi_cov.model.bounds import persistent_bound
from taichi_cov.errors import ScenarioError
from taichi_cov.protocol.persistent import ages, steady_state, trailing_mean
from taichi_cov.scenario import DecayBox, decay_rates, load_scenario, scenario_data, scenario_from_dict


def test_trailing_mean_averages_the_samples_inside_the_window():
    t = np.arange(6.0)
    y = np.array([0.0, 1, 2, 3, 4, 5])
    assert np.allclose(trailing_mean(t, y, 2.0), [0, 0.5, 1.5, 2.5, 3.5, 4.5])
    assert np.allclose(trailing_mean(t, y, 100.0), np.cumsum(y) / np.arange(1, 7))


def test_steady_state_found_after_a_rise_and_its_level():
    t = np.arange(0, 1000.0, 2.0)
    y = np.minimum(1.0, t / 300.0) * 0.6 + 0.01 * np.sin(t)
    s = steady_state(t, y, 100.0)
    assert s is not None and 300 <= s["t"] <= 500
    assert s["level"] == pytest.approx(0.6, abs=0.01)


def test_no_steady_state_while_still_rising():
    t = np.arange(0, 1000.0, 2.0)
    assert steady_state(t, t / 1000.0, 100.0) is None  # +0.1 per window: never below the tolerance
    assert steady_state(t[:10], t[:10], 100.0) is None  # too short


def test_ages_are_time_since_the_last_update():
    upd = np.array([[[0.0, 2.0, 10.0, 5.0]]])
    mask = np.array([[[True, True, True, False]]])
    mean, p95, mx = ages(upd, mask, 10.0)
    assert mean == pytest.approx((10 + 8 + 0) / 3) and mx == 10.0
    assert p95 == pytest.approx(np.percentile([10, 8, 0], 95))


def test_persistent_bound_is_the_ceiling_of_decay_over_sensing():
    b = persistent_bound(0.01, 2.0, 16776.0, 184.4, 0.8)
    assert b.n_airborne_min == pytest.approx(0.01 * 2 * 16776 / 184.4)
    assert b.n_min == math.ceil(b.n_airborne_min / 0.8) == 3
    assert persistent_bound(1.0, 1.0, 10.0, 5.0).n_min == 2  # exactly 2 airborne, duty 1
    for bad in (dict(decay_rate=0.0), dict(level=-1.0), dict(duty_cycle=1.5), dict(sensing_integral=math.nan)):
        args = dict(decay_rate=0.01, level=2.0, volume=100.0, sensing_integral=10.0, duty_cycle=1.0) | bad
        with pytest.raises(ValueError, match=next(iter(bad))):
            persistent_bound(**args)


def test_sensing_integral_converges_and_is_below_the_sector_bound():
    s = ref.Sensor(8.0, math.radians(60), 100.0)
    coarse, fine = ref.sensing_integral(s, 40), ref.sensing_integral(s, 80)
    assert coarse == pytest.approx(fine, rel=5e-3)
    sector = 2 * math.pi / 3 * 8.0 ** 3 * (1 - math.cos(math.radians(60)))
    assert 0.3 * sector < fine < math.radians(60) * sector  # S < c2 ≤ α everywhere in the sector


def _data(**cov):
    d = scenario_data(load_scenario("persistent-hemisphere"))
    d["coverage"] = {"c_star": 2.0, **cov}
    return d


@pytest.mark.parametrize("cov,field", [
    ({"decay_rate": -0.1}, "coverage.decay_rate"),
    ({"window": 0.0}, "coverage.window"),
    ({"decay_map": "/nonexistent/rates.npz"}, "coverage.decay_map"),
    ({"decay_map": [{"lo": [0, 0, 0], "hi": [1, -1, 1], "rate": 0.1}]}, "coverage.decay_map[0].hi"),
    ({"decay_map": [{"lo": [0, 0, 0], "hi": [1, 1, 1], "rate": -0.1}]}, "coverage.decay_map[0].rate"),
    ({"decay_map": [{"lo": [0, 0, 0], "hi": [1, 1, 1]}]}, "coverage.decay_map[0].rate"),
    ({"decay_map": 3}, "coverage.decay_map"),
])
def test_bad_decay_settings_name_the_field(cov, field):
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(_data(**cov))
    assert field in str(exc.value)


def test_decay_boxes_set_their_rate_on_the_grid_and_round_trip_through_toml(tmp_path):
    from taichi_cov.domain import build_domain, build_grid

    sc = scenario_from_dict(_data(decay_rate=0.01, decay_map=[{"lo": [0, -30, -1], "hi": [30, 30, 30], "rate": 0.05}]))
    assert sc.decay_map == (DecayBox((0.0, -30.0, -1.0), (30.0, 30.0, 30.0), 0.05),)
    grid = build_grid(sc, build_domain(sc))
    rate = decay_rates(sc, grid)
    x = grid.centres()[..., 0]
    assert np.all(rate[grid.mask & (x > 0)] == 0.05) and np.all(rate[grid.mask & (x < 0)] == 0.01)
    assert np.all(rate[~grid.mask] == 0)
    again = scenario_from_dict(scenario_data(sc))
    assert again.decay_map == sc.decay_map and again.decay_rate == sc.decay_rate


def test_decay_map_npz_of_the_wrong_shape_is_refused(tmp_path):
    from taichi_cov.domain import build_domain, build_grid

    np.savez(tmp_path / "rates.npz", rate=np.zeros((3, 3, 3)))
    sc = scenario_from_dict(_data(decay_map=str(tmp_path / "rates.npz")))
    with pytest.raises(ScenarioError, match="shape"):
        decay_rates(sc, build_grid(sc, build_domain(sc)))


def test_a_paper_scenario_writes_no_decay_keys():
    assert "decay_rate" not in scenario_data(load_scenario("experiment"))["coverage"]
