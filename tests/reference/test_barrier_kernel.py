"""The compiled Lyapunov-barrier batch (controllers/_barrier_kernel.py) against its NumPy reference
(``controllers.lyapunov_barrier.commands_numpy``): the same numbers, the same errors, the same fallbacks."""
import sys
from dataclasses import replace

import numpy as np
import pytest

from controllers.lyapunov_barrier import LyapunovBarrierTracker, commands_numpy
from taichi_cov.control import TrackerView, TrackerViews

C4 = 1e-12


@pytest.fixture(scope="module")
def kernel(arch):
    if arch not in ("cpu", "cuda"):
        pytest.skip(f"arch {arch}: no 64-bit log, cos or sin; the tracker runs its NumPy code there")
    from controllers import _barrier_kernel

    return _barrier_kernel


@pytest.fixture(scope="module")
def bitwise(kernel):
    """True where the backend's log, sqrt, cos, sin and pow(x, 3) are NumPy's to the bit on this machine, and
    NumPy's einsum sums 3 columns as (x₀² + x₂²) + x₁² (x86-64 without AVX-512 here): then the kernel must be
    bitwise; elsewhere it is held to 1e-12 of each row's largest entry."""
    import taichi as ti

    @ti.kernel
    def probe(x: ti.types.ndarray(dtype=ti.f64, ndim=2)):
        ti.loop_config(serialize=True)
        for i in range(x.shape[0]):
            v = x[i, 0]
            x[i, 1], x[i, 2], x[i, 3], x[i, 4] = ti.log(v), ti.sqrt(v), ti.cos(v), ti.sin(v)
            x[i, 5] = kernel._cube(v - 2.0, ti.bit_cast(x[i, 6], ti.i64))

    rng = np.random.default_rng(11)
    v = np.concatenate([rng.uniform(1e-12, 12.0, 4000), 10.0 ** rng.uniform(-12, 3, 4000)])
    x = np.zeros((len(v), 7))
    x[:, 0] = v
    probe(x)
    same = np.array_equal(x[:, 1:6], np.stack([np.log(v), np.sqrt(v), np.cos(v), np.sin(v), (v - 2.0) ** 3], 1))
    e = rng.uniform(-1, 1, (1000, 3))
    pairing = np.array_equal(np.einsum("ij,ij->i", e, e), (e[:, 0] * e[:, 0] + e[:, 2] * e[:, 2]) + e[:, 1] * e[:, 1])
    return bool(same and pairing)


def _team(rng, m, max_nbrs, level):
    """m tracking agents with 0..max_nbrs neighbours each: coincident points, agents at their target,
    targets on a neighbour, slow radii from none to larger than the whole box, steering or not."""
    out = []
    for _ in range(m):
        k = int(rng.integers(0, max_nbrs + 1))
        p = rng.uniform(-3, 3, 3)
        others = p + rng.uniform(-2.5, 2.5, (k, 3))
        if k and rng.random() < 0.2:
            others[0] = p  # coincident with the agent: d = 0, c4 at the floor
        target = p.copy() if rng.random() < 0.15 else rng.uniform(-3, 3, 3)
        if k and rng.random() < 0.1:
            target = others[-1].copy()  # c4* at the floor
        out.append(TrackerView(
            position=p, yaw=float(rng.uniform(-7, 7)), target=target,
            target_yaw=None if rng.random() < 0.3 else float(rng.uniform(-7, 7)), others=others,
            r_self=float(rng.uniform(0.1, 0.4)), r_others=rng.uniform(0.1, 0.4, k),
            sensing_range=float(rng.uniform(1.5, 3.5)), u_max=float(rng.uniform(0.5, 2.0)),
            yaw_rate_max=float(rng.uniform(0.3, 1.5)), yaw_gain=float(rng.uniform(0.5, 3.0)),
            r_z_fraction=float(rng.uniform(0.05, 0.95)), slow_radius=float(rng.choice([0.0, 0.1, 0.5, 50.0])),
            roll=0.0 if level else float(rng.uniform(-0.3, 0.3)),
            pitch=0.0 if level else float(rng.uniform(-0.3, 0.3))))
    return out


def _assert_same(got, want, bitwise):
    if bitwise:
        assert np.array_equal(got, want)
    else:
        scale = np.max(np.abs(want), axis=1, keepdims=True)
        assert np.all(np.abs(got - want) <= 1e-12 * scale)


@pytest.mark.parametrize("level", [True, False])
@pytest.mark.parametrize("kind", ["cubic", "quintic"])
def test_compiled_tracker_batch_is_the_numpy_reference_on_random_teams(kernel, bitwise, kind, level):
    rng = np.random.default_rng(21 + 2 * (kind == "quintic") + level)
    rows = []
    for trial in range(60):
        vs = TrackerViews.of(_team(rng, int(rng.integers(1, 30)), int(rng.integers(0, 7)), level))
        want = commands_numpy(vs, kind, C4)
        got = kernel.tracker_commands(vs, kind, C4)
        assert got is not None, "the kernel asked for the reference on finite inputs"
        _assert_same(got, want, bitwise)
        rows.append((want, vs))
    want = np.concatenate([w for w, _ in rows])
    speed = np.linalg.norm(want[:, :3], axis=1)
    u_max = np.concatenate([vs.u_max for _, vs in rows])
    steer = np.concatenate([vs.steer for _, vs in rows])
    # the cases reach every branch: saturated (eq. 55), softened, stopped at the target, no yaw steering,
    # yaw rate at its limit, and pairs inside, across and beyond the bump (R_z, R_i)
    assert np.any(np.isclose(speed, u_max, rtol=1e-12)) and np.any((speed > 0) & (speed < 0.9 * u_max))
    assert np.any(speed == 0.0) and np.all(want[~steer, 3] == 0.0)
    rate = np.concatenate([vs.yaw_rate_max for _, vs in rows])
    assert np.any(np.abs(want[:, 3]) == rate) and np.any((np.abs(want[:, 3]) > 0) & (np.abs(want[:, 3]) < rate))
    d = np.concatenate([np.linalg.norm(vs.position[vs.owner] - vs.others, axis=1) for _, vs in rows])
    R_i = np.concatenate([vs.sensing_range[vs.owner] for _, vs in rows])
    assert np.any(d == 0.0) and np.any(d < 0.5 * R_i) and np.any((d > 0.8 * R_i) & (d < R_i)) and np.any(d > R_i)


def test_command_batch_runs_the_kernel_and_one_command_is_its_row(kernel, bitwise):
    vs = TrackerViews.of(_team(np.random.default_rng(4), 12, 4, False))
    tr = LyapunovBarrierTracker(compiled=True)
    got = tr.command_batch(vs)
    _assert_same(got, commands_numpy(vs, "cubic", C4), bitwise)
    _assert_same(tr.command(vs[3])[None], commands_numpy(TrackerViews.of([vs[3]]), "cubic", C4), bitwise)
    assert np.array_equal(LyapunovBarrierTracker(compiled=False).command_batch(vs), commands_numpy(vs, "cubic", C4))


def test_bad_radii_raise_the_reference_error_before_any_result(kernel):
    """r_i + r_j < R_z < R_i is checked on every pair (σ's _check_bump): the kernel flags it, the reference raises."""
    views = _team(np.random.default_rng(5), 6, 3, True)
    views[2] = replace(views[2], others=views[2].position + np.ones((2, 3)), r_others=np.full(2, 0.5), r_self=0.5,
                       sensing_range=0.9)  # r_sum = 1 > R_i
    vs = TrackerViews.of(views)
    assert kernel.tracker_commands(vs, "cubic", C4) is None
    with pytest.raises(ValueError) as want:
        commands_numpy(vs, "cubic", C4)
    with pytest.raises(ValueError) as got:
        LyapunovBarrierTracker(compiled=True).command_batch(vs)
    assert str(got.value) == str(want.value) and "bump needs r_i + r_j < R_z < R_i" in str(got.value)
    with pytest.raises(ValueError, match=r"r_z_fraction must lie in \(0, 1\), got 1.0"):
        LyapunovBarrierTracker(compiled=True).command_batch([replace(views[0], r_z_fraction=1.0)])


@pytest.mark.parametrize("field, value", [("position", np.nan), ("yaw", np.inf), ("others", np.nan),
                                          ("r_others", np.nan), ("sensing_range", np.inf), ("target", 1e200)])
def test_non_finite_numbers_get_the_reference_answer(kernel, field, value):
    """NaN, inf, or an overflow inside (1e200²): the fast-math kernel defers to NumPy, whose rows or error stand."""
    views = _team(np.random.default_rng(6), 5, 3, False)
    v = next(v for v in views if len(v.others))
    k = views.index(v)
    arr = np.array(getattr(v, field), dtype=float, copy=True)
    arr.flat[0] = value
    views[k] = replace(v, **{field: arr if arr.ndim else float(arr)})
    vs = TrackerViews.of(views)
    assert kernel.tracker_commands(vs, "quintic", C4) is None
    tracker = LyapunovBarrierTracker(kind="quintic", compiled=True)
    if field in ("r_others", "sensing_range"):  # the bump's radii: the reference's own error
        with pytest.raises(ValueError) as want:
            commands_numpy(vs, "quintic", C4)
        with pytest.raises(ValueError) as got:
            tracker.command_batch(vs)
        assert str(got.value) == str(want.value)
    else:
        assert np.array_equal(tracker.command_batch(vs), commands_numpy(vs, "quintic", C4), equal_nan=True)


def test_compiled_needs_a_running_cpu_or_cuda_backend(monkeypatch):
    views = _team(np.random.default_rng(7), 3, 2, True)
    monkeypatch.delitem(sys.modules, "taichi", raising=False)  # as in a process that never imported Taichi
    with pytest.raises(RuntimeError, match="compiled = True: Taichi is not initialised"):
        LyapunovBarrierTracker(compiled=True).command_batch(views)
    assert np.array_equal(LyapunovBarrierTracker().command_batch(views), commands_numpy(TrackerViews.of(views),
                                                                                          "cubic", C4))
    with pytest.raises(ValueError, match="compiled = 1"):
        LyapunovBarrierTracker(compiled=1)


def test_off_the_main_thread_the_batch_is_numpy(kernel):
    """Taichi 1.7 compiles on the main thread only; the plug-in checker calls command_batch from threads."""
    import threading

    views = _team(np.random.default_rng(9), 4, 2, False)
    got = {}

    def call():
        got["auto"] = LyapunovBarrierTracker().command_batch(views)
        try:
            LyapunovBarrierTracker(compiled=True).command_batch(views)
        except RuntimeError as exc:
            got["required"] = str(exc)

    worker = threading.Thread(target=call)
    worker.start()
    worker.join()
    assert np.array_equal(got["auto"], commands_numpy(TrackerViews.of(views), "cubic", C4))
    assert "main thread only" in got["required"]


def test_spirv_backends_keep_the_numpy_batch(arch):
    if arch in ("cpu", "cuda"):
        pytest.skip("a backend without 64-bit log, cos and sin (TAICHI_COV_TEST_ARCH=vulkan)")
    views = _team(np.random.default_rng(8), 4, 2, False)
    assert np.array_equal(LyapunovBarrierTracker().command_batch(views), commands_numpy(TrackerViews.of(views),
                                                                                          "cubic", C4))
    with pytest.raises(RuntimeError, match=f"the {arch} backend has no 64-bit log"):
        LyapunovBarrierTracker(compiled=True).command_batch(views)
