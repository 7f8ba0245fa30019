"""The Taichi footprint kernel against the NumPy reference of the same equations."""
import numpy as np
import pytest

from geometry.grid import Grid
from taichi_cov import kernels as K
from taichi_cov.model import reference as ref

C_STAR = 10.0


def _setup(rng, dtype, n_agents=3, h=0.1, scale=None, normalised=False):
    shape = (36, 34, 26)
    origin = np.array([-1.8, -1.7, 0.0])
    g0 = Grid(origin, [h] * 3, np.ones(shape, bool))
    cent = g0.centres()
    mask = (np.linalg.norm(cent, axis=-1) < 1.7) & (cent[..., 2] >= 0)
    grid = Grid(origin, [h] * 3, mask)
    field = K.acquire_field(grid, C_STAR, n_agents, max_range=1.0, dtype=dtype, chunk=64, shell_scale=scale,
                            c1_normalised=normalised)
    Q0 = np.where(mask, rng.uniform(0, 1.2 * C_STAR, shape), 0.0)
    field.load(Q0)
    Q0 = field.to_numpy()  # as stored (rounded to f32 where applicable)
    return grid, field, Q0, random_agents(rng, n_agents)


def random_agents(rng, n_agents, level=False):
    """Random AGENT_DTYPE records of agents inside the test hemisphere (pitch 0 with ``level``)."""
    p = np.zeros(n_agents, dtype=K.AGENT_DTYPE)
    p["position"] = rng.uniform([-0.9, -0.9, 0.2], [0.9, 0.9, 1.4], (n_agents, 3))
    p["yaw"] = rng.uniform(-np.pi, np.pi, n_agents)
    p["pitch"] = 0.0 if level else rng.uniform(-0.3, 0.3, n_agents)
    p["sensing_range"] = rng.uniform(0.6, 1.0, n_agents)
    p["half_angle"] = rng.uniform(np.pi / 4, 0.49 * np.pi, n_agents)
    p["mu"] = rng.uniform(20, 200, n_agents)
    p["body_radius"] = rng.uniform(0.05, 0.15, n_agents)
    p["shell_inner"] = rng.uniform(-1, 0.4, n_agents)
    p["shell_outer"] = rng.uniform(0.9, 2.0, n_agents)
    return p


def _pose(p, i):
    return ref.Pose(p["position"][i], p["yaw"][i], p["pitch"][i])


def _sensor(p, i, normalised=False):
    return ref.Sensor(p["sensing_range"][i], p["half_angle"][i], p["mu"][i], normalised)


def _no_neighbours(n):
    return np.zeros((n, n), dtype=bool)


def _all_neighbours(n):
    return ~np.eye(n, dtype=bool)


def _reference(grid, Q0, p, i, scale=None, normalised=False):
    pts = grid.centres()[grid.mask]
    w = ref.augmentation_weight(pts, i, p["position"], p["sensing_range"], p["body_radius"],
                                (p["shell_inner"][i], p["shell_outer"][i]), scale)
    return ref.footprint_integrals(pts, Q0[grid.mask], w, _pose(p, i), _sensor(p, i, normalised), C_STAR, 1.0)


def _kernel_integrals(out, p, i):
    R1 = ref.rotation(0.0, p["pitch"][i], p["yaw"][i])
    o = out[i]
    body = R1.T @ o["a_position"]
    cp = np.cos(p["pitch"][i])
    return {"e_hat": o["e_hat"], "e_hat_aug": o["e_hat_aug"], "a0": o["a0"],
            "a1": body[0], "a2": body[1], "a3": body[2],
            "a4": o["a_pitch"], "a5": o["a_yaw"] / cp, "footprint_voxels": o["n_footprint"]}


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("dtype,tol", [("f64", 1e-9), ("f32", 2e-3)])
def test_kernel_integrals_match_reference_on_random_cases(arch, seed, dtype, tol):
    rng = np.random.default_rng(seed)
    scale = None if seed % 2 == 0 else np.array([1.3, 0.8, 1.0])
    normalised = seed % 3 == 2
    grid, field, Q0, p = _setup(rng, dtype, scale=scale, normalised=normalised)
    out = field.footprint_step(p, np.ones(3, bool), _all_neighbours(3), dt=0.5)
    K.release_field(field)
    for i in range(3):
        want = _reference(grid, Q0, p, i, scale, normalised)
        got = _kernel_integrals(out, p, i)
        assert want["footprint_voxels"] > 100
        assert got["footprint_voxels"] == pytest.approx(want["footprint_voxels"], abs=2 if dtype == "f32" else 0)
        scale_ref = max(abs(want["e_hat"]), 1.0)
        for key in ("e_hat", "e_hat_aug", "a0", "a1", "a2", "a3", "a4", "a5"):
            assert abs(got[key] - want[key]) <= tol * max(abs(want[key]), 1e-3 * scale_ref), key


@pytest.mark.parametrize("dtype,tol", [("f64", 1e-12), ("f32", 1e-5)])
def test_coverage_update_and_incremental_error_match_reference(arch, rng, dtype, tol):
    grid, field, Q0, p = _setup(rng, dtype)
    dt = 0.7
    out = field.footprint_step(p, np.ones(3, bool), _no_neighbours(3), dt=dt)
    poses = [_pose(p, i) for i in range(3)]
    sensors = [_sensor(p, i) for i in range(3)]
    Q1 = ref.coverage_update(Q0, grid.mask, grid.centres(), poses, sensors, dt)
    got = field.to_numpy()
    assert np.max(np.abs(got - Q1)) <= tol * C_STAR
    dE_ref = ref.coverage_error(Q1, grid.mask, C_STAR, 1.0) - ref.coverage_error(Q0, grid.mask, C_STAR, 1.0)
    assert out["delta_E"].sum() == pytest.approx(dE_ref, rel=1e-9 if dtype == "f64" else 1e-4)
    dcov = int(((Q1 >= C_STAR) & grid.mask).sum() - ((Q0 >= C_STAR) & grid.mask).sum())
    assert abs(out["delta_covered"].sum() - dcov) <= (0 if dtype == "f64" else 2)
    e_full, cov_full, n = field.totals()
    assert e_full == pytest.approx(ref.coverage_error(got, grid.mask, C_STAR, 1.0), rel=1e-9)
    assert n == grid.n_domain


@pytest.mark.parametrize("dtype", ["f64", "f32"])
def test_sensed_count_change_matches_reference(arch, rng, dtype):
    """Δsensed counts the domain voxels that go from Q = 0 to Q > 0, exactly, whatever the precision."""
    grid, field, Q0, p = _setup(rng, dtype)
    Q0 = np.where(rng.uniform(size=Q0.shape) < 0.6, 0.0, Q0)  # most voxels unsensed
    field.load(Q0)
    Q0 = field.to_numpy()
    out = field.footprint_step(p, np.ones(3, bool), _no_neighbours(3), dt=0.3)
    got = field.to_numpy()
    poses = [_pose(p, i) for i in range(3)]
    sensors = [_sensor(p, i) for i in range(3)]
    Q1 = ref.coverage_update(Q0, grid.mask, grid.centres(), poses, sensors, 0.3)
    want = ref.sensed_count(Q1, grid.mask) - ref.sensed_count(Q0, grid.mask)
    assert want > 300
    assert out["delta_sensed"].sum() == want == ref.sensed_count(got, grid.mask) - ref.sensed_count(Q0, grid.mask)
    # a second step over the same voxels senses nothing new; dt = 0 changes nothing
    again = field.footprint_step(p, np.ones(3, bool), _no_neighbours(3), dt=0.3)
    K.release_field(field)
    assert again["delta_sensed"].sum() == 0
    assert np.all(again["n_footprint"] > 0)


def test_every_domain_voxel_is_stored_and_counted(arch):
    """Regression: a struct-for over 8³ sparse leaf blocks skipped cells in Taichi 1.7 on CPU."""
    shape = (40, 40, 30)
    grid = Grid(np.zeros(3), [0.1] * 3, np.ones(shape, bool))
    field = K.CoverageField(grid, C_STAR, 1, max_range=1.0)
    e, cov, n = field.totals()
    assert n == grid.n_domain == 48000
    assert e == pytest.approx(48000 * C_STAR ** 3)


def test_inactive_agents_and_voxels_outside_the_domain_are_untouched(arch, rng, f64):
    grid, field, Q0, p = _setup(rng, f64)
    active = np.array([True, False, True])
    field.footprint_step(p, active, _no_neighbours(3), dt=1.0)
    Q1 = field.to_numpy()
    assert np.all(Q1[~grid.mask] == 0)
    poses = [_pose(p, i) for i in (0, 2)]
    sensors = [_sensor(p, i) for i in (0, 2)]
    want = ref.coverage_update(Q0, grid.mask, grid.centres(), poses, sensors, 1.0)
    assert np.allclose(Q1, want, atol=1e-12)


def test_footprint_box_contains_every_sensed_voxel(rng):
    grid = Grid(np.array([-2.0, -2.0, -2.0]), [0.1] * 3, np.ones((40, 40, 40), bool))
    cent = grid.centres()
    for _ in range(20):
        p = np.zeros(1, dtype=K.AGENT_DTYPE)
        p["position"] = rng.uniform(-0.5, 0.5, 3)
        p["yaw"] = rng.uniform(-np.pi, np.pi)
        p["pitch"] = rng.uniform(-1.2, 1.2)
        p["sensing_range"], p["half_angle"], p["mu"] = 1.2, rng.uniform(np.pi / 4, 1.5), 50.0
        S = ref.sensing(cent.reshape(-1, 3), _pose(p, 0), _sensor(p, 0)).reshape(grid.shape)
        lo, dims = K.footprint_boxes(grid, p, np.array([True]))
        idx = np.argwhere(S > 0)
        assert len(idx) > 0
        assert np.all(idx >= lo[0]) and np.all(idx < lo[0] + dims[0])
        full = (2 * 1.2 / 0.1 + 1) ** 3
        assert dims[0].prod() < full  # tighter than the sphere's cube


def _many_layouts(count: int) -> None:
    """Build, step, check and free ``count`` fields of distinct layouts (grid shape and mask) in this process."""
    p = np.zeros(1, dtype=K.AGENT_DTYPE)
    p["position"], p["yaw"], p["pitch"] = [0.0, 0.0, 1.0], 0.3, 0.2
    p["sensing_range"], p["half_angle"], p["mu"], p["shell_inner"], p["shell_outer"] = 1.5, 1.0, 50.0, -1.0, 10.0
    for k in range(count):
        shape = (8 + k % 7, 8 + (k // 7) % 6, 6 + (k // 42) % 5)
        mask = np.ones(shape, bool)
        mask[: 1 + k % 3, : 1 + k % 2, :] = False
        grid = Grid(np.array([-2.0, -2.0, 0.0]), [0.5] * 3, mask)
        f = K.CoverageField(grid, C_STAR, 1, max_range=1.5)
        out = f.footprint_step(p, np.ones(1, bool), np.zeros((1, 1), bool), dt=0.5)
        assert out["n_footprint"][0] == out["delta_sensed"][0] > 0  # every footprint voxel read and written once
        if k % 8 == 0:  # (reading Q back compiles two more kernels per layout)
            q = f.to_numpy()
            assert np.count_nonzero(q) == out["n_footprint"][0] and np.all(q[~mask] == 0)
            assert f.totals()[2] == grid.n_domain
        f.close()


def test_more_layouts_than_pointer_fields_survived_build_step_and_free_in_one_process(arch):
    """48 layouts, ~1300 SNodes: past the 40 layouts pointer-SNode fields were allowed (Taichi 1.7 corrupted
    its heap at ~50: README deviation 19). About 1 s per layout, most of it compiling the step kernel."""
    _many_layouts(48)


@pytest.mark.slow
def test_two_hundred_layouts_in_one_process_build_step_and_free(arch):
    """200 layouts: about 3 minutes on the 2-core VM (each layout compiles its own step kernel)."""
    _many_layouts(200)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("dtype,tol", [("f64", 1e-12), ("f32", 1e-5)])
def test_solo_and_listed_chunks_in_one_step_match_reference(arch, seed, dtype, tol):
    """Issue 35: a chunk no other footprint box meets updates Q in stage 1, the others through stage 2's lists;
    a step with both kinds (two overlapping agents, one apart) gives the reference's Q, ΔE, Δcovered, Δsensed."""
    rng = np.random.default_rng(100 + seed)
    grid, field, Q0, p = _setup(rng, dtype, n_agents=4)
    Q0 = np.where(rng.uniform(size=Q0.shape) < 0.3, 0.0, Q0)  # some voxels unsensed
    field.load(Q0)
    Q0 = field.to_numpy()
    p["position"][0] = [-0.6, -0.6, 0.3]
    p["yaw"][0] = np.pi + np.pi / 4  # looking into its own corner
    p["position"][1] = [0.5, 0.5, 0.5]
    p["position"][2] = [0.6, 0.4, 0.6]  # overlaps agent 1
    p["yaw"][1:3] = np.pi / 4
    p["position"][3] = [-0.6, 0.6, 0.3]
    p["yaw"][3] = 3 * np.pi / 4
    p["pitch"][:] = rng.uniform(-0.2, 0.2, 4)
    p["sensing_range"][:] = rng.uniform(0.5, 0.7, 4)
    active = np.array([True, True, True, rng.uniform() < 0.5])
    dt = 0.7
    out = field.footprint_step(p, active, _all_neighbours(4), dt=dt)
    solo = field.chunks.to_numpy()[: field.counts.to_numpy()[0], 4]
    assert 0 < solo.sum() < len(solo)
    idx = np.flatnonzero(active)
    Q1 = ref.coverage_update(Q0, grid.mask, grid.centres(), [_pose(p, i) for i in idx], [_sensor(p, i) for i in idx], dt)
    got = field.to_numpy()
    K.release_field(field)
    assert np.max(np.abs(got - Q1)) <= tol * C_STAR
    dE_ref = ref.coverage_error(Q1, grid.mask, C_STAR, 1.0) - ref.coverage_error(Q0, grid.mask, C_STAR, 1.0)
    assert out["delta_E"].sum() == pytest.approx(dE_ref, rel=1e-9 if dtype == "f64" else 1e-4)
    dcov = int(((Q1 >= C_STAR) & grid.mask).sum() - ((Q0 >= C_STAR) & grid.mask).sum())
    assert abs(out["delta_covered"].sum() - dcov) <= (0 if dtype == "f64" else 2)
    assert out["delta_sensed"].sum() == ref.sensed_count(Q1, grid.mask) - ref.sensed_count(Q0, grid.mask)
    assert np.all(out["n_footprint"][~active] == 0)
    for i in idx:
        assert out["n_footprint"][i] == _reference(grid, Q0, p, i)["footprint_voxels"]


def test_the_kernels_per_agent_trigonometry_is_the_hosts_bit_for_bit(arch):
    """Issue 35 (deviation 129): on the CPU and CUDA the step's prologue computes each agent's cos/sin of yaw,
    pitch and roll, cos α and the sector's reach along ±e_d with portable_ti; they are geometry.portable's bits
    (the host's _agent_trig, which SPIR-V backends still use), at random and at edge angles (±π, ±π/2, tiny,
    x̂_B on an axis, α near 0 and π/2)."""
    from taichi_cov.kernels import footprint as fp

    rng = np.random.default_rng(35)
    grid, field, _, p = _setup(rng, "f32", n_agents=8)
    T = field._trig
    try:
        for rnd in range(12):
            p["yaw"] = rng.uniform(-np.pi, np.pi, 8)
            p["pitch"] = rng.uniform(-1.5, 1.5, 8)
            p["half_angle"] = rng.uniform(0.01, 0.5 * np.pi, 8)
            if rnd == 0:
                p["yaw"] = [0.0, np.pi, -np.pi, np.pi / 2, -np.pi / 2, 1e-12, -3 * np.pi / 4, 2.0]
                p["pitch"] = [0.0, np.pi / 2, -np.pi / 2, 0.0, 1e-300, -1e-9, 0.3, 0.0]
                p["half_angle"] = [1e-6, 0.5 * np.pi, np.pi / 4, np.pi / 3, 1.0, 0.2, 0.49 * np.pi, 1e-3]
            field.stage_inputs["roll"] = rng.uniform(-0.6, 0.6, 8) if rnd else 0.0
            field.footprint_step(p, np.ones(8, bool), _no_neighbours(8), dt=0.0)
            io = field._host.io[:8]
            got = io[:, T.cos_yaw:T.cos_yaw + fp._TRIG.width]
            want = fp._agent_trig(p, io[:, field._sin.roll])
            assert np.array_equal(got.view(np.uint64), want.view(np.uint64)), (rnd, np.argwhere(got != want))
    finally:
        K.release_field(field)


@pytest.mark.parametrize("dtype,tol", [("f64", 1e-12), ("f32", 1e-5)])
def test_neighbour_balls_and_shells_cut_the_augmented_sums_as_the_reference(arch, dtype, tol):
    """Issue 35 (deviation 128): the augmented weight (shell, then each neighbour ball over a group of eight voxels
    of a row) zeroes exactly the reference's voxels: three agents whose balls cut each other's footprints, shells
    that cut them too; ê_i on Q̂_i and a_i0..a_i5 against the reference, ê_i on Q̂_i clearly below ê_i."""
    rng = np.random.default_rng(7)
    grid, field, Q0, p = _setup(rng, dtype)
    p["position"] = [[-0.3, 0.0, 0.6], [0.3, 0.1, 0.7], [0.0, -0.4, 0.5]]
    p["body_radius"] = [0.1, 0.15, 0.05]
    p["sensing_range"] = [0.3, 0.25, 0.35]  # balls of R_a + r_a + r_b ≈ 0.5 m: each cuts the others' footprints
    p["shell_inner"] = [-1.0, 0.5, 0.3]
    p["shell_outer"] = [1e30, 0.9, 1.1]
    out = field.footprint_step(p, np.ones(3, bool), _all_neighbours(3), dt=0.5)
    K.release_field(field)
    for i in range(3):
        want = _reference(grid, Q0, p, i)
        got = _kernel_integrals(out, p, i)
        assert got["footprint_voxels"] == want["footprint_voxels"] or dtype == "f32"
        assert abs(got["e_hat_aug"]) < 0.9 * abs(got["e_hat"])  # the balls and shells matter
        for key in ("e_hat", "e_hat_aug", "a0", "a1", "a2", "a3", "a4", "a5"):
            assert abs(got[key] - want[key]) <= tol * max(abs(want[key]), 1e-3 * abs(want["e_hat"])), key
