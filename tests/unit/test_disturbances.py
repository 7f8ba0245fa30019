"""The disturbance sources of issue 17 as pure functions: statistics of the draws, bounds, independence."""
import math

import numpy as np
import pytest

from taichi_cov.protocol import disturbances as D
from taichi_cov.protocol.deployment import retime_after_losses
from taichi_cov.errors import ScenarioError
from taichi_cov.scenario import load_scenario, scenario_data, scenario_from_dict, to_toml


def test_battery_spread_is_a_truncated_normal_around_the_schedule_lifespan():
    spec = D.BatteryDisturbance(spread=40.0, width=80.0)
    x = np.array([D.sortie_lifespan(spec, 7, agent, k, 700.0, 990.0) for agent in range(4) for k in range(1000)])
    assert x.min() >= 620.0 and x.max() <= 780.0
    # a normal truncated at ±2σ: mean 700, std σ·sqrt(1 − 2·2φ(2)/(2Φ(2) − 1)) = 0.880 σ
    assert abs(x.mean() - 700.0) < 3 * 35.2 / math.sqrt(len(x)) + 0.5
    assert x.std() == pytest.approx(0.880 * 40.0, rel=0.05)


def test_battery_spread_never_exceeds_t_star():
    spec = D.BatteryDisturbance(spread=50.0)
    x = [D.sortie_lifespan(spec, 1, 0, k, 238.0, 238.0) for k in range(500)]
    assert max(x) <= 238.0 and min(x) >= 138.0


def test_battery_resampling_draws_only_the_measured_lifespans_uniformly():
    samples = (743.0, 758.0, 759.0, 755.0, 786.0, 563.0)
    spec = D.BatteryDisturbance(samples=samples)
    x = [D.sortie_lifespan(spec, 3, a, k, 700.0, 990.0) for a in range(3) for k in range(600)]
    values, counts = np.unique(x, return_counts=True)
    assert set(values) == set(samples)
    assert np.all(np.abs(counts / len(x) - 1 / 6) < 0.03)


def test_battery_lifespan_is_a_function_of_seed_agent_and_sortie_only():
    spec = D.BatteryDisturbance(spread=30.0)
    a = D.sortie_lifespan(spec, 5, 1, 2, 700.0, 990.0)
    assert a == D.sortie_lifespan(spec, 5, 1, 2, 700.0, 990.0)
    assert a != D.sortie_lifespan(spec, 6, 1, 2, 700.0, 990.0)
    assert a != D.sortie_lifespan(spec, 5, 2, 2, 700.0, 990.0)
    assert D.sortie_lifespan(D.BatteryDisturbance(), 5, 1, 2, 700.0, 990.0) == 700.0  # off: the nominal


def _gust_series(spec, n_steps, dt=0.1, u_max=1.0, n=50, seed=0):
    rng = D.source_rng(seed, "gust")
    g = np.zeros((n, 3))
    out = np.empty((n_steps, n, 3))
    for k in range(n_steps):
        g = D.gust_step(spec, g, np.full(n, u_max), dt, rng)
        out[k] = g
    return out


def test_gust_is_ornstein_uhlenbeck_with_the_given_std_and_correlation_time():
    spec = D.GustDisturbance(sigma=0.1, tau=2.0, cap=0.9)  # the cap (9 σ) never binds
    g = _gust_series(spec, 3000, dt=0.1)[500:]  # stationary part
    assert g.std() == pytest.approx(0.1, rel=0.05)
    lag = 20  # = τ / dt: autocorrelation e^-1
    x = g[:, :, 0]
    rho = np.mean(x[:-lag] * x[lag:]) / np.mean(x * x)
    assert rho == pytest.approx(math.exp(-1.0), abs=0.05)


def test_gust_magnitude_never_exceeds_its_cap():
    spec = D.GustDisturbance(sigma=0.5, tau=1.0, cap=0.2, vertical=0.5)
    g = _gust_series(spec, 500, u_max=2.0)
    norm = np.linalg.norm(g, axis=-1)
    assert norm.max() <= 0.2 * 2.0 * (1 + 1e-12)
    assert norm.max() > 0.39  # and it binds with σ > cap


def test_actuation_noise_has_the_given_std_and_respects_its_cap():
    limits = np.tile([0.1, 0.1, 0.1, 0.5], (1000, 1))
    rng = D.source_rng(0, "noise")
    wide = D.actuation_noise(D.NoiseDisturbance(sigma=0.02, cap=0.2), limits, rng)  # cap at 10 σ
    assert wide.std(axis=0) == pytest.approx(0.02 * limits[0], rel=0.07)
    tight = D.actuation_noise(D.NoiseDisturbance(sigma=0.2, cap=0.1), limits, rng)
    assert np.all(np.abs(tight) <= 0.1 * limits + 1e-15)
    assert np.isclose(np.abs(tight).max(axis=0), 0.1 * limits[0]).all()


def test_dropouts_start_at_the_given_rate_and_last_the_given_time():
    spec = D.DropoutDisturbance(rate=0.05, mean_duration=2.0, max_duration=1e6)
    rng = D.source_rng(1, "dropout")
    n, dt = 200, 0.1
    until = np.full(n, -np.inf)
    onsets, lengths, on_steps = 0, [], 0
    for k in range(2000):
        t = k * dt
        on_steps += int(np.count_nonzero(t >= until))
        until, start = D.dropout_step(spec, until, np.ones(n, bool), t, dt, rng)
        onsets += int(start.sum())
        lengths += list(until[start] - t)
    assert onsets / (on_steps * dt) == pytest.approx(0.05, rel=0.08)
    assert np.mean(lengths) == pytest.approx(2.0, rel=0.08)


def test_dropouts_are_cut_at_max_duration_and_only_hit_airborne_agents():
    spec = D.DropoutDisturbance(rate=5.0, mean_duration=50.0, max_duration=3.0)
    rng = D.source_rng(2, "dropout")
    air = np.array([True, False] * 50)
    until, start = D.dropout_step(spec, np.full(100, -np.inf), air, 10.0, 0.1, rng)
    assert not start[~air].any() and start[air].mean() > 0.2
    assert np.all(until[start] <= 13.0) and np.all(until[start] > 10.0)


def test_random_losses_happen_at_the_given_rate_while_airborne():
    spec = D.LossDisturbance(rate=0.01)
    rng = D.source_rng(0, "loss")
    air = np.array([True] * 500 + [False] * 500)
    hits = sum(D.random_losses(spec, air, 0.5, rng) for _ in range(200))
    assert not hits[500:].any()
    assert hits[:500].sum() / (500 * 200 * 0.5) == pytest.approx(0.01, rel=0.1)


def test_scheduled_losses_fall_in_their_step():
    spec = D.LossDisturbance(agents=(2, 0), times=(1.25, 3.0))
    assert D.scheduled_losses(spec, 1.2, 0.1) == [2]
    assert D.scheduled_losses(spec, 1.3, 0.1) == []
    assert D.scheduled_losses(spec, 3.0, 0.1) == [0]


def test_sources_are_independent_streams():
    """Keyed seed sequences: each source's stream is the same whichever others exist, and uncorrelated."""
    a = D.step_generators(11)
    b = D.step_generators(11)
    b["noise"].standard_normal(1000)  # drawing from one source leaves the others alone
    assert np.array_equal(a["gust"].standard_normal(100), b["gust"].standard_normal(100))
    x = {k: g.standard_normal(20000) for k, g in D.step_generators(3).items()}
    names = list(x)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            assert abs(np.corrcoef(x[names[i]], x[names[j]])[0, 1]) < 0.03
    assert not np.array_equal(D.source_rng(3, "battery", 0, 0).random(5), D.source_rng(3, "battery", 0, 1).random(5))


def test_disturbances_are_off_by_default_and_left_out_of_scenario_files():
    sc = load_scenario("experiment")
    assert not sc.disturbances.on
    assert "disturbances" not in to_toml(sc)


def test_the_disturbances_section_round_trips_through_toml():
    sc = load_scenario("experiment-hardware")
    assert sc.disturbances.on
    assert scenario_from_dict(scenario_data(sc)).disturbances == sc.disturbances


@pytest.mark.parametrize("table,field", [
    ({"gust": {"cap": 1.0}}, "disturbances.gust.cap"),
    ({"gust": {"cap": 0.5}, "noise": {"cap": 0.3}}, "disturbances.noise.cap"),
    ({"gust": {"tau": 0.0}}, "disturbances.gust.tau"),
    ({"noise": {"sigma": -0.1}}, "disturbances.noise.sigma"),
    ({"battery": {"samples": [1000.0]}}, "disturbances.battery.samples[0]"),
    ({"battery": {"spread": -1.0}}, "disturbances.battery.spread"),
    ({"dropout": {"mean_duration": 0.0}}, "disturbances.dropout.mean_duration"),
    ({"loss": {"agents": [3], "times": [10.0]}}, "disturbances.loss.agents[0]"),
    ({"loss": {"agents": [0.5], "times": [10.0]}}, "disturbances.loss.agents[0]"),
    ({"loss": {"agents": [0, 0], "times": [1.0, 2.0]}}, "disturbances.loss.agents"),
    ({"loss": {"agents": [0], "times": []}}, "disturbances.loss.times"),
    ({"loss": {"max_losses": 9}}, "disturbances.loss.max_losses"),
    ({"wind": {}}, "disturbances.wind"),
    ({"gust": {"speed": 1.0}}, "disturbances.gust.speed"),
])
def test_bad_disturbances_are_rejected_naming_the_field(table, field):
    data = scenario_data(load_scenario("experiment"))
    data["disturbances"] = table
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(data)
    assert field in str(exc.value)


def test_a_loss_re_times_the_remaining_sorties_t_star_over_m_apart():
    t_star = 990.0
    nominal = np.array([[0.0, 990.0, 1980.0], [330.0, 1320.0, np.inf], [660.0, 1650.0, np.inf]])
    waiting = np.array([[247.0, 232.0, 0.0], [232.0, 204.0, 0.0], [231.0, 427.0, 0.0]])
    # agent 1 lost at 500 s, in flight on its first sortie: agents 0 and 2 have next sorties 1 and 0
    take = retime_after_losses(nominal, waiting, [{"agent": 1, "next_sortie": [1, 1, 0]}], t_star)
    assert np.all(np.isinf(take[1, 1:]))
    assert take[1, 0] == 330.0 + 232.0  # flown already: kept
    assert take[0, 0] == 247.0  # flown already
    v = take - waiting  # the remaining virtual points 660 (agent 2), 990 (agent 0), 1650, 1980 become 495 apart
    assert v[2, 0] == 660.0 and v[0, 1] == 660.0 + 495.0 and v[2, 1] == 660.0 + 990.0 and v[0, 2] == 660.0 + 1485.0


def test_kappa_is_re_checked_with_the_disturbed_speed_and_the_shortest_drawn_lifespan():
    data = scenario_data(load_scenario("experiment"))
    data["automaton"]["kappa"] = 3.0  # below U_max/|dV/dt| for every nominal battery (>= 4.08 m/V) ...
    scenario_from_dict(data)
    data["disturbances"] = {"gust": {"sigma": 0.1, "cap": 0.3}}  # ... not for U_eff = 0.07 m/s
    with pytest.raises(ScenarioError, match="automaton.kappa.*U_eff"):
        scenario_from_dict(data)
    data["disturbances"] = {"battery": {"spread": 100.0}}  # nor for a 363 s battery
    with pytest.raises(ScenarioError, match="automaton.kappa.*363 s"):
        scenario_from_dict(data)
