"""Deviation 122: eq. 51's search over headings computes the heading-independent geometry once and skips the
acos of directions outside the cone by more than a margin: the same bits as the plain formula."""
from __future__ import annotations

import numpy as np
import pytest

from geometry import portable as pm
from taichi_cov.model.reference import Sensor, sensing_over_headings
from taichi_cov.model.waypoints import arrival_yaw


def plain_sensing_over_headings(points, position, yaws, sensor):
    """The formula as it was written before deviation 122 (every direction's acos)."""
    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    d = P - np.asarray(position, dtype=np.float64).reshape(3)
    r2 = np.einsum("ij,ij->i", d, d)
    r = np.sqrt(r2)
    R2 = sensor.sensing_range ** 2
    c1 = np.where(sensor.mu * r2 < 1.0, r2 * (sensor.mu * R2 - 1.0), R2 - r2)
    if sensor.c1_normalised:
        c1 = c1 / R2
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(r[:, None] > 0, d / np.where(r > 0, r, 1.0)[:, None], 0.0)
    spsi, cpsi = pm.sincos(np.atleast_1d(np.asarray(yaws, dtype=np.float64)))
    c = np.clip(cpsi[:, None] * u[None, :, 0] + spsi[:, None] * u[None, :, 1], -1.0, 1.0)
    c2 = sensor.half_angle - pm.acos(c)
    inside = (c1 > 0)[None, :] & (c2 > 0) & (r > 0)[None, :]
    C1 = np.where(inside, c1[None, :], 0.0)
    C2 = np.where(inside, c2, 0.0)
    return np.where(inside, C1 * C2 / np.where(inside, C1 + C2, 1.0), 0.0)


@pytest.mark.parametrize("half_angle", [1e-7, 0.05, 0.6, 1.2, np.pi / 2, 3.0])
@pytest.mark.parametrize("normalised", [False, True])
def test_the_heading_search_gives_the_plain_formulas_bits(half_angle, normalised):
    rng = np.random.default_rng(51)
    sensor = Sensor(sensing_range=3.0, half_angle=half_angle, mu=20.0, c1_normalised=normalised)
    pos = np.array([0.4, -0.2, 1.0])
    pts = pos + rng.uniform(-3.5, 3.5, (4000, 3))
    yaws = np.concatenate([-np.pi + 2.0 * np.pi * np.arange(72) / 72, rng.uniform(-4, 4, 8)])
    # directions right at the cone's edge for heading 0: cos(angle) = cos α within a few ulps
    edge = np.stack([np.cos(half_angle) * np.ones(200), np.sin(half_angle) * np.ones(200), np.zeros(200)], axis=1)
    edge = edge * rng.uniform(0.2, 2.9, (200, 1)) * (1.0 + rng.uniform(-1e-15, 1e-15, (200, 1)))
    pts = np.concatenate([pts, pos + edge, pos[None, :]])  # and the apex itself
    yaws = np.concatenate([yaws, [0.0]])
    got = sensing_over_headings(pts, pos, yaws, sensor)
    want = plain_sensing_over_headings(pts, pos, yaws, sensor)
    assert got.shape == want.shape
    assert np.array_equal(got.view(np.int64), want.view(np.int64))  # bitwise, signs of zeros too
    assert (want > 0).any()


def test_arrival_yaw_is_unchanged_on_a_random_map():
    rng = np.random.default_rng(7)
    pts = rng.uniform(-4, 4, (3000, 3))
    q = rng.uniform(0, 1, 3000)
    sensor = Sensor(sensing_range=3.0, half_angle=0.6, mu=20.0)
    got = [arrival_yaw(pts, q, 1.0, np.array([0.3, 0.1, 0.2]) * k, sensor) for k in range(1, 4)]
    # recorded from the plain formula (before deviation 122) on this map
    assert got == [-0.996577896560471, -1.2104729106705192, -1.3405928525886075]


def _random_problems(rng, n, sensors):
    from taichi_cov.model.waypoints import ArrivalProblem

    out = []
    for k in range(n):
        m = int(rng.choice([0, 5, 200, 3000, 30000]))
        pts = rng.uniform(-4, 4, (m, 3))
        q = rng.uniform(0, 1.2, m)
        if k % 7 == 3:
            q[:] = 2.0  # nothing below C*: the default
        p_star = rng.uniform(-1, 1, 3)
        out.append(ArrivalProblem(pts, q, 1.0, p_star, sensors[k % len(sensors)], int(rng.choice([72, 72, 36])),
                                  float(rng.uniform(-3, 3))))
    return out


def test_many_heading_searches_together_give_each_ones_bits_alone():
    """Deviation 140: arrival_yaws (grid searches in one evaluation, the refinements in lockstep) is bitwise
    arrival_yaw (scipy's bounded search) of each problem, whatever the other problems in the batch."""
    from taichi_cov.model.waypoints import arrival_yaws

    rng = np.random.default_rng(140)
    sensors = [Sensor(3.0, 0.6, 20.0), Sensor(2.0, 1.1, 5.0, True), Sensor(3.0, 0.6, 4.0)]
    problems = _random_problems(rng, 23, sensors)
    want = [arrival_yaw(p.points, p.qhat, p.c_star, p.p_star, p.sensor, n_yaw=p.n_yaw, default=p.default)
            for p in problems]
    got = arrival_yaws(problems)
    assert np.array_equal(np.array(got).view(np.int64), np.array(want).view(np.int64))
    assert len({w for w, p in zip(want, problems) if w != p.default}) > 10  # most searches found a heading
    # in another company (a subset, reversed): each answer the same
    sub = problems[::-2]
    assert arrival_yaws(sub) == want[::-2]
    assert arrival_yaws([]) == []


def test_more_than_a_chunk_of_points_is_searched_like_alone(monkeypatch):
    """A problem with more points than ARRIVAL_CHUNK (its chunks summed in order) beside small ones."""
    from taichi_cov.model import waypoints as W

    monkeypatch.setattr(W, "ARRIVAL_CHUNK", 1000)
    rng = np.random.default_rng(5)
    sensor = Sensor(3.0, 0.6, 20.0)
    problems = [W.ArrivalProblem(rng.uniform(-4, 4, (m, 3)), rng.uniform(0, 1, m), 1.0, rng.uniform(-1, 1, 3), sensor)
                for m in (4500, 300, 999, 1001)]
    want = [W.arrival_yaw(p.points, p.qhat, 1.0, p.p_star, sensor) for p in problems]
    assert W.arrival_yaws(problems) == want
