"""The learned local law: policy files (validated, never unpickled), its features, its batch, and a run."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_cov.errors import ScenarioError
from taichi_cov.model.learned import (FEATURES, N_FEATURES, MLPPolicy, PolicyFileError, integral_features, load_policy,
                                save_policy)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "system"))
from small_scenarios import small_hybrid  # noqa: E402


def _layers(rng, sizes=(N_FEATURES, 16, 16, 4)):
    return ([rng.normal(size=(a, b)) for a, b in zip(sizes[:-1], sizes[1:])],
            [rng.normal(size=b) for b in sizes[1:]])


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


def test_the_shipped_default_loads_and_has_eight_inputs_and_four_outputs():
    from controllers.policy import DEFAULT_PATH

    net = load_policy(DEFAULT_PATH)
    assert net.weights[0].shape[0] == N_FEATURES == len(FEATURES) and net.weights[-1].shape[1] == 4


def test_the_mlp_is_tanh_layers_and_a_linear_output_clipped_to_the_action_box(tmp_path, rng):
    ws, bs = _layers(rng)
    net = load_policy(save_policy(tmp_path / "p.npz", ws, bs, trainer=np.array("test")))
    x = rng.normal(size=(5, N_FEATURES))

    def layer(h, w):  # each output summed in input order, ((h_0 w_0 + h_1 w_1) + h_2 w_2) + … (deviation 123)
        out = h[:, 0:1] * w[0]
        for k in range(1, len(w)):
            out = out + h[:, k:k + 1] * w[k]
        return out

    want = np.clip(layer(np.tanh(layer(np.tanh(layer(x, ws[0]) + bs[0]), ws[1]) + bs[1]), ws[2]) + bs[2], -1, 1)
    np.testing.assert_array_equal(net(x), want)
    np.testing.assert_allclose(net(x), np.clip(np.tanh(np.tanh(x @ ws[0] + bs[0]) @ ws[1] + bs[1]) @ ws[2] + bs[2],
                                               -1, 1), rtol=1e-13, atol=1e-15)  # the same product as BLAS's @
    assert "sha256=" in repr(net) and "p.npz" in repr(net)


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.pop("w1"), "'w1' missing"),
    (lambda d: d.__setitem__("w0", np.zeros((7, 16))), r"'w0' has shape \(7, 16\), expected \(8, n\)"),
    (lambda d: d.__setitem__("b1", np.zeros(3)), r"'b1' has shape \(3,\), expected \(16,\)"),
    (lambda d: d.update(w2=np.zeros((16, 3)), b2=np.zeros(3)), "'w2' has 3 columns, expected 4"),
    (lambda d: d["w1"].__setitem__((2, 3), np.nan), "'w1' holds non-finite values"),
    (lambda d: d["b2"].__setitem__(0, np.inf), "'b2' holds non-finite values"),
    (lambda d: d.__setitem__("w0", np.zeros((8, 16), dtype=np.int64)), "'w0' has dtype int64"),
    (lambda d: d.__setitem__("extra", np.zeros(2)), "unknown field"),
])
def test_a_bad_policy_file_is_refused_naming_the_file_and_the_field(tmp_path, rng, mutate, field):
    ws, bs = _layers(rng)
    d = {f"w{k}": w for k, w in enumerate(ws)} | {f"b{k}": b for k, b in enumerate(bs)}
    mutate(d)
    path = _write(tmp_path / "bad.npz", **d)
    with pytest.raises(PolicyFileError, match=field) as exc:
        load_policy(path)
    assert str(path) in str(exc.value)


def test_a_policy_file_is_never_unpickled(tmp_path):
    path = tmp_path / "pickled.npz"
    np.savez(path, w0=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(PolicyFileError, match="never unpickled"):
        load_policy(path)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(PolicyFileError, match="not a readable .npz"):
        load_policy(tmp_path / "junk.npz")
    with pytest.raises(PolicyFileError, match="not found"):
        load_policy(tmp_path / "absent.npz")


def test_a_scenario_with_a_bad_policy_path_is_refused_at_load_naming_settings_policy(tmp_path):
    with pytest.raises(ScenarioError, match=r"settings\.policy.*absent\.npz: policy file not found"):
        small_hybrid(settings={"policy": {"path": str(tmp_path / "absent.npz")}})
    with pytest.raises(ScenarioError, match="unknown key"):
        small_hybrid(settings={"policy": {"path": "x.npz", "gain": 2}})


def test_the_features_do_not_depend_on_the_deficits_scale_but_through_its_magnitude():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 6)) * 1e3
    a[:, 0] = np.abs(a[:, 0])
    e, ea = -np.abs(rng.normal(size=4)) * 1e4, -np.abs(rng.normal(size=4)) * 1e4
    f = integral_features(a, e, ea, 6.0, np.pi / 3, 100.0)
    g = integral_features(3 * a, 3 * e, 3 * ea, 6.0, np.pi / 3, 100.0)
    np.testing.assert_allclose(f[:, 3:], g[:, 3:], rtol=1e-6)  # relative to |ê_aug| (+ 1e-9 μV, hence not 1e-12)
    np.testing.assert_array_less(f[:, :3], g[:, :3])  # magnitudes grow with the deficit
    np.testing.assert_array_equal(np.abs(integral_features(a * 1e9, e, ea * 1e-9, 6.0, 1.0, 1.0)[:, 3:]) <= 10, True)


def test_the_policy_law_flies_in_a_simulation_and_its_batch_equals_its_single_calls():
    from controllers.policy import PolicyLaw
    from taichi_cov.step.simulation import Simulation

    sc = small_hybrid(controllers={"local": "policy", "tracker": "lyapunov_barrier"})
    with Simulation(sc) as sim:
        sim.step(150)
        law = sim.local_laws[0]
        assert isinstance(law, PolicyLaw) and isinstance(law.net, MLPPolicy)
        assert sim.controller_time["local"][1] > 0 and sim.error_reduction > 0
        from taichi_cov.control import LocalViews

        rng = np.random.default_rng(1)
        views = LocalViews(agent=np.arange(3), time=0.0, position=rng.normal(size=(3, 3)), yaw=rng.normal(size=3),
                           a=rng.normal(size=(3, 6)) * 100, e_hat=-np.abs(rng.normal(size=3)) * 1e3,
                           e_hat_aug=-np.abs(rng.normal(size=3)) * 1e3, positions=rng.normal(size=(3, 3)),
                           voltages=np.full(3, 12.0), specs=sc.agents)
        batch = law.command_batch(views)
        np.testing.assert_allclose(batch, np.stack([law.command(v) for v in views]), rtol=1e-12)
        assert np.all(np.abs(batch[:, :3]) <= sc.agents[0].u_max)


def test_flying_the_policy_law_imports_neither_torch_nor_the_learning_libraries():
    import subprocess

    code = ("import sys; sys.path.insert(0, 'tests/system'); from small_scenarios import small_hybrid\n"
            "from taichi_cov.step.simulation import Simulation\n"
            "sc = small_hybrid(controllers={'local': 'policy', 'tracker': 'lyapunov_barrier'})\n"
            "sim = Simulation(sc); sim.step(5)\n"
            "bad = [m for m in ('torch', 'gymnasium', 'pettingzoo', 'stable_baselines3', 'supersuit') if m in sys.modules]\n"
            "print(bad); sys.exit(1 if bad else 0)\n")
    root = Path(__file__).resolve().parents[2]
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_mlp_gives_the_same_bits_wherever_its_input_lies_in_memory(tmp_path, rng):
    """Deviation 123: a resumed run's arrays lie elsewhere; a product whose order follows the operands' alignment
    (NumPy's einsum: its SIMD sum of products) moved a resumed policy run's commands in the last bit."""
    ws, bs = _layers(rng)
    net = load_policy(save_policy(tmp_path / "p.npz", ws, bs, trainer=np.array("test")))
    x = rng.normal(size=(7, N_FEATURES))
    want = net(x)
    for offset in range(1, 4):  # the same values 8, 16, 24 bytes off the allocation's alignment
        buf = np.empty(x.size + offset, dtype=np.float64)
        moved = buf[offset:].reshape(x.shape)
        moved[...] = x
        assert np.array_equal(net(moved), want), offset
        for k in range(len(x)):  # and each row alone, anywhere
            assert np.array_equal(net(moved[k:k + 1]), want[k:k + 1]), (offset, k)


def test_the_row_stable_product_does_not_follow_the_operands_layout(rng):
    """Deviation 123: the product's bits do not depend on C or Fortran order, strides or alignment of either
    operand (NumPy's einsum sums a Fortran-ordered right operand in another order)."""
    from taichi_cov.model.learned import row_stable_matmul

    for m, k, n in [(1, 8, 64), (3, 64, 64), (5, 64, 4)]:
        x, w = rng.normal(size=(m, k)), rng.normal(size=(k, n))
        want = row_stable_matmul(x, w)
        wide = np.zeros((m, 2 * k))
        wide[:, ::2] = x
        for xv in (np.asfortranarray(x), wide[:, ::2]):
            for wv in (np.asfortranarray(w), np.ascontiguousarray(w)):
                assert np.array_equal(row_stable_matmul(xv, wv), want), (m, k, n)
