"""The partition of B teams in one call (deviation 135) is bitwise each team's ``shell_bounds`` alone."""
import numpy as np
import pytest

from taichi_cov.protocol.partition import shell_bounds, shell_bounds_batch


@pytest.mark.parametrize("n", [1, 2, 3, 5, 10, 40])
def test_shell_bounds_of_a_batch_are_bitwise_each_teams_alone_with_ties_and_grounded_agents(n):
    rng = np.random.default_rng(n)
    for trial in range(60):
        v = rng.uniform(19.0, 25.0, (7, n))
        if trial % 3 == 0:
            v = np.round(v)  # ties in voltage: broken by id
        air = rng.random((7, n)) < rng.random()
        got = shell_bounds_batch(v, air, 20.0, 1.5, 6.0)
        for b in range(7):
            want = shell_bounds(v[b], air[b], 20.0, 1.5, 6.0, grounded="release")
            assert want.inner.tobytes() == got.inner[b].tobytes() and want.outer.tobytes() == got.outer[b].tobytes()
            assert (-1 if want.i_cr is None else want.i_cr) == got.i_cr[b]
            assert (-1 if want.outer_agent is None else want.outer_agent) == got.outer_agent[b]
            assert want.n_air == got.n_air[b]
