"""The commands stage over many teams (issue 32 items 3–4): the tracker views of all teams built in one pass
(deviation 141) are bitwise each team's own, and their joint batch is what concatenating them gives."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gymnasium", reason="taichi_cov.rl needs the [rl] extra (gymnasium)")

from small_scenarios import small_hybrid  # noqa: E402

from taichi_cov import rl  # noqa: E402
from taichi_cov.control import concatenate_tracker_views  # noqa: E402
from taichi_cov.step import teams as T  # noqa: E402

_FIELDS = ("position", "yaw", "target", "target_yaw", "steer", "others", "r_others", "owner", "offsets", "r_self",
           "sensing_range", "u_max", "yaw_rate_max", "yaw_gain", "r_z_fraction", "slow_radius", "roll", "pitch",
           "team")


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_the_tracker_views_of_all_teams_in_one_pass_are_each_teams_own_bitwise(monkeypatch):
    real = T._tracker_views_all
    seen = {"steps": 0, "teams": 0}

    def checked(entries):
        views, joint = real(entries)
        if joint is not None:
            seen["steps"] += 1
            seen["teams"] += len(entries)
            for (team, plan), v in zip(entries, views):
                alone = T._tracker_views(team, plan)
                for name in _FIELDS:
                    assert _same(getattr(v, name), getattr(alone, name)), name
                    assert not np.asarray(getattr(v, name)).flags.writeable, name
            cat = concatenate_tracker_views(views, teams=True)
            for name in _FIELDS:
                assert _same(getattr(joint, name), getattr(cat, name)), name
        return views, joint

    monkeypatch.setattr(T, "_tracker_views_all", checked)
    from taichi_cov.step import plugin_calls as PC

    real_joint = PC._joint_call
    used = []

    def joint_call(role, members, joint=None):
        got = real_joint(role, members, joint)
        used.append(joint is not None and got is not False)  # the one-pass batch was the call's, and it worked
        return got

    monkeypatch.setattr(PC, "_joint_call", joint_call)
    sc = small_hybrid()
    venv = rl.vector_env(sc, 3, seed=2)
    venv.reset(seed=2)
    rng = np.random.default_rng(3)
    for _ in range(150):
        venv.step(rng.uniform(-1, 1, (3, sc.n_agents, 4)))
    venv.close()
    assert sum(used) == seen["steps"]  # every step with a joint batch called the plug-in on it
    assert seen["steps"] > 10 and seen["teams"] > 2 * seen["steps"]  # several teams tracked at once, often
