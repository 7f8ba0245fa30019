"""Integrals are volume integrals: halving the grid spacing barely changes them on a smooth field."""
import numpy as np
import pytest

from geometry.grid import Grid
from taichi_cov import kernels as K
from taichi_cov.model import reference as ref

C_STAR = 10.0


def _integrals(h: float, pose_xyz, yaw) -> np.ndarray:
    n = int(round(3.2 / h))
    grid = Grid(np.array([-1.6, -1.6, -0.4]), [h] * 3, np.ones((n, n, int(round(2.8 / h))), bool))
    c = grid.centres()
    Q = C_STAR * (0.3 + 0.25 * np.sin(1.3 * c[..., 0]) * np.cos(0.9 * c[..., 1]) + 0.1 * c[..., 2])  # smooth
    field = K.CoverageField(grid, C_STAR, 1, max_range=1.2, dtype="f64")
    field.load(Q)
    p = np.zeros(1, dtype=K.AGENT_DTYPE)
    p["position"], p["yaw"] = pose_xyz, yaw
    p["sensing_range"], p["half_angle"], p["mu"] = 1.2, np.pi / 3, 30.0
    p["shell_inner"], p["shell_outer"] = -1.0, 1e30
    out = field.footprint_step(p, np.array([True]), np.zeros((1, 1), bool), dt=1e-9)[0]
    field.close()
    body = ref.rotation(0.0, 0.0, yaw).T @ out["a_position"]
    return h ** 3 * np.array([out["e_hat"], out["a0"], *body, out["a_yaw"]])


@pytest.mark.parametrize("pose,yaw", [((0.1, -0.2, 1.0), 0.4), ((-0.5, 0.3, 0.9), 2.5)])
def test_halving_the_grid_spacing_changes_the_integrals_by_a_few_percent(arch, pose, yaw, f64):
    """R/h = 24 → 48. ê_i and a_i0 converge fast; the gradient integrals carry the jump of ∇S at the
    sector's rim, so they converge to first order (README: keep R/h ≳ 20 for percent accuracy)."""
    coarse = _integrals(0.05, pose, yaw)
    fine = _integrals(0.025, pose, yaw)
    assert np.all(np.abs(coarse[:2] - fine[:2]) <= 5e-3 * np.abs(fine[:2]))  # ê_i, a_i0
    assert np.linalg.norm(coarse[2:5] - fine[2:5]) <= 0.04 * np.linalg.norm(fine[2:5])  # a_i1..a_i3
    assert abs(coarse[5] - fine[5]) <= 0.04 * abs(fine[5])  # ∂/∂Ψ integral (a_i5)
