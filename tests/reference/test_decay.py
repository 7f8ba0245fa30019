"""Lazy information decay in the footprint kernel against a plain NumPy integration of dQ/dt = S − δQ.

Both sides use the same exactly comparable scheme per step: Q ← Q e^{−δ dt} + S dt, with S at the
step's poses and the integrals read at Q(t) (README "Deviations and choices").
"""
import numpy as np
import pytest

from geometry.grid import Grid
from taichi_cov import kernels as K
from taichi_cov.model import reference as ref

C_STAR = 10.0


def _grid():
    shape = (30, 30, 20)
    origin = np.array([-1.5, -1.5, 0.0])
    cent = Grid(origin, [0.1] * 3, np.ones(shape, bool)).centres()
    mask = (np.linalg.norm(cent, axis=-1) < 1.45) & (cent[..., 2] >= 0)
    return Grid(origin, [0.1] * 3, mask)


def _agents(rng, n):
    p = np.zeros(n, dtype=K.AGENT_DTYPE)
    p["position"] = rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.2], (n, 3))
    p["yaw"] = rng.uniform(-np.pi, np.pi, n)
    p["pitch"] = rng.uniform(-0.3, 0.3, n)
    p["sensing_range"] = rng.uniform(0.6, 1.0, n)
    p["half_angle"] = rng.uniform(np.pi / 4, 0.49 * np.pi, n)
    p["mu"] = rng.uniform(20, 200, n)
    p["body_radius"] = 0.1
    p["shell_inner"] = -1.0
    p["shell_outer"] = 10.0
    return p


def _poses(p):
    return ([ref.Pose(p["position"][i], p["yaw"][i], p["pitch"][i]) for i in range(len(p))],
            [ref.Sensor(p["sensing_range"][i], p["half_angle"][i], p["mu"][i]) for i in range(len(p))])


def _run_both(rng, dtype, rate, rate_map, steps=6, n=3, dt=0.4):
    grid = _grid()
    field = K.acquire_field(grid, C_STAR, n, max_range=1.0, dtype=dtype, chunk=64, decay_rate=rate,
                            decay_map=rate_map)
    try:
        Q = np.where(grid.mask, rng.uniform(0, 1.2 * C_STAR, grid.shape), 0.0)
        field.load(Q, now=0.0)
        Q = field.to_numpy()
        cent = grid.centres()
        delta = rate_map if rate_map is not None else rate
        pts = cent[grid.mask]
        worst_q, worst_e = 0.0, 0.0
        t = 0.0
        for step in range(steps):
            p = _agents(rng, n)
            active = rng.uniform(size=n) < 0.8  # some agents sit a step out: their voxels only decay
            out = field.footprint_step(p, active, np.zeros((n, n), bool), dt, t=t)
            poses, sensors = _poses(p)
            for i in np.flatnonzero(active):  # the integrals at Q(t), decayed lazily
                want = ref.footprint_integrals(pts, Q[grid.mask], np.ones(len(pts), bool), poses[i], sensors[i],
                                               C_STAR, 1.0)
                worst_e = max(worst_e, abs(out[i]["e_hat"] - want["e_hat"]) / max(1.0, abs(want["e_hat"])))
            Q = ref.coverage_update_decay(Q, grid.mask, cent, [poses[i] for i in np.flatnonzero(active)],
                                          [sensors[i] for i in np.flatnonzero(active)], dt, delta)
            t = (step + 1) * dt
            got = field.to_numpy()
            worst_q = max(worst_q, float(np.max(np.abs(got - Q) / np.maximum(1.0, Q))))
        return field, worst_q, worst_e, t
    finally:
        K.release_field(field)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("dtype,tol", [("f64", 1e-11), ("f32", 2e-5)])
def test_lazy_decay_matches_numpy_integration_on_random_cases(arch, seed, dtype, tol):
    rng = np.random.default_rng(100 + seed)
    # one δ for every seed: δ is part of the field's compiled layout, and Taichi 1.7 allows only a few
    # dozen sparse fields per process (README deviation 19); poses, activity and Q stay random
    _, worst_q, worst_e, _ = _run_both(rng, dtype, 0.3, None)
    assert worst_q < tol
    assert worst_e < (1e-9 if dtype == "f64" else 3e-3)


@pytest.mark.parametrize("seed", range(2))
def test_lazy_decay_with_a_per_voxel_rate_map_matches_numpy(arch, seed, f64):
    rng = np.random.default_rng(200 + seed)
    grid = _grid()
    rate_map = np.where(grid.centres()[..., 0] > 0, 0.4, 0.05) * grid.mask
    _, worst_q, worst_e, _ = _run_both(rng, f64, 0.0, rate_map)
    assert worst_q < 1e-11
    assert worst_e < 1e-9


def test_without_decay_the_field_has_no_update_times(arch, f64):
    grid = _grid()
    field = K.acquire_field(grid, C_STAR, 2, max_range=1.0, dtype=f64, chunk=64)
    try:
        assert not field.decay and not hasattr(field, "tq")  # compiled out: the kernel of no decay
        with pytest.raises(ValueError, match="no decay"):
            field.last_updated()
    finally:
        K.release_field(field)


def test_update_times_are_the_last_sensing_and_raw_state_round_trips(arch):
    rng = np.random.default_rng(7)
    grid = _grid()
    field = K.acquire_field(grid, C_STAR, 1, max_range=1.0, dtype="f32", chunk=64, decay_rate=0.2)
    try:
        p = _agents(rng, 1)
        field.footprint_step(p, np.ones(1, bool), np.zeros((1, 1), bool), 0.5, t=0.0)
        sensed = field.to_numpy() > 0
        field.footprint_step(p, np.zeros(1, bool), np.zeros((1, 1), bool), 0.5)  # nobody senses
        assert field.now == 1.0
        upd = field.last_updated()
        assert np.all(upd[sensed] == 0.5) and np.all(upd[grid.mask & ~sensed] == 0.0)
        q1 = field.to_numpy()
        raw = field.raw_state()
        field.load(np.zeros(grid.shape))
        field.load_raw_state(raw)
        assert np.array_equal(field.to_numpy(), q1) and field.now == 1.0
        e, cov, n = field.totals()
        assert n == grid.n_domain
        assert np.isclose(e, ref.h(C_STAR - q1[grid.mask]).sum(), rtol=1e-9)
        assert np.allclose(field.values_at(np.argwhere(grid.mask)[:50]), q1[grid.mask][:50])
    finally:
        K.release_field(field)


def test_bad_decay_inputs_are_refused(arch):
    grid = _grid()
    with pytest.raises(ValueError, match="decay_rate"):
        K.CoverageField(grid, C_STAR, 1, 1.0, decay_rate=-0.1)
    with pytest.raises(ValueError, match="decay_map of shape"):
        K.CoverageField(grid, C_STAR, 1, 1.0, decay_map=np.zeros((2, 2, 2)))


def test_full_pass_ages_match_the_exact_figures(arch):
    from taichi_cov.protocol.persistent import ages

    rng = np.random.default_rng(11)
    grid = _grid()
    field = K.acquire_field(grid, C_STAR, 2, max_range=1.0, dtype="f32", chunk=64, decay_rate=0.1)
    try:
        t = 0.0
        for step in range(8):
            field.footprint_step(_agents(rng, 2), np.ones(2, bool), np.zeros((2, 2), bool), 0.5, t=t)
            t = field.now
        r = field.full_pass()
        mean, p95, mx = ages(field.last_updated(), grid.mask, field.now)
        assert r["age_mean"] == pytest.approx(mean, rel=1e-12) and r["age_max"] == mx
        assert p95 <= r["age_p95"] <= p95 + field.now / K.AGE_BINS + 1e-12
        q = field.to_numpy()[grid.mask]
        assert r["q_sum"] == pytest.approx(q.sum(), rel=1e-9) and r["n"] == grid.n_domain
    finally:
        K.release_field(field)
