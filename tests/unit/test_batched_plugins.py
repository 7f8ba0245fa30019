"""Batched plug-ins (issue 32 item 4, deviation 123): a batch of teams calls a ``pure_batch`` plug-in once for all
their rows, each row marked with its team, and every team still gets bitwise the commands of its own call; other
plug-ins keep their per-team calls on their own instances, and a per-agent ``command`` works through the adapter."""
from __future__ import annotations

import numpy as np
import pytest

from taichi_cov import check_controller
from taichi_cov.control import LocalViews, TrackerViews, concatenate_local_views
from taichi_cov.control.checker import PluginCheckError, local_views, tracker_views, twin_team
from taichi_cov.control.registry import load
from taichi_cov.model.learned import load_policy
from taichi_cov.step.plugin_calls import PluginCaller, TeamRows, commands_for_teams
from taichi_cov.scenario import AgentSpec

SPEC = AgentSpec(position=(0.0, 0.0, 1.0), yaw=0.0, body_radius=0.2, sensing_range=2.0, half_angle=1.0, mu=5.0,
                 u_max=1.0, yaw_rate_max=1.0)
N = 4


def _local_team(rng, shift: float) -> LocalViews:
    positions = rng.normal(size=(N, 3)) + shift
    idx = np.arange(N)
    return LocalViews(agent=idx, time=3.0, position=positions[idx], yaw=rng.uniform(-3, 3, N),
                      a=rng.normal(0, 2.0, (N, 6)), e_hat=-np.abs(rng.normal(0, 5, N)),
                      e_hat_aug=-np.abs(rng.normal(0, 5, N)), positions=positions, voltages=rng.uniform(10, 12, N),
                      specs=(SPEC,) * N)


def _tracker_team(seed: int) -> TrackerViews:
    level = [v for v in tracker_views(SPEC, 8, seed) if v.roll == 0.0 and v.pitch == 0.0][:N]
    return TrackerViews.of(level)


def _teams(role: str, plugins_of, n_teams: int = 3):
    """``n_teams`` teams, each with its own caller and instances (``plugins_of(b)``), as a batch gives them."""
    rng = np.random.default_rng(11)
    out = []
    for b in range(n_teams):
        views = _local_team(rng, 2.0 * b) if role == "local" else _tracker_team(b)
        plugins = plugins_of(b)
        out.append(TeamRows(PluginCaller(None), np.arange(len(views)), views, ["law"] * N, plugins, 3.0, 16))
    return out


class _Counting:
    """Wraps a class's ``command_batch``, counting the calls and the rows each got."""

    def __init__(self, cls, monkeypatch):
        self.calls: list[int] = []
        real = cls.command_batch

        def counted(inner, views):
            self.calls.append(len(views))
            return real(inner, views)

        monkeypatch.setattr(cls, "command_batch", counted)


@pytest.mark.parametrize("role,name", [("local", "policy"), ("tracker", "lyapunov_barrier")])
def test_two_teams_rows_in_one_batch_call_give_each_team_its_commands_bitwise_as_alone(role, name, monkeypatch):
    cls = load(name)
    teams = _teams(role, lambda b: [cls(SPEC) for _ in range(N)])
    alone = [tr.caller.grouped(role, tr.idx, tr.views, tr.names, tr.plugins, tr.t, tr.step) for tr in teams]
    count = _Counting(cls, monkeypatch)
    together = commands_for_teams(role, teams)
    assert count.calls == [3 * N]  # one call for the three teams' rows
    for b, (got, want) in enumerate(zip(together, alone)):
        assert got.tobytes() == want.tobytes(), b
    assert len({c.tobytes() for c in together}) == 3  # the teams' commands differ: the rows really are theirs
    for tr in teams:
        assert tr.caller.controller_time[role][1] == 2 * N  # each team counts its own rows (alone, then joint)


def test_each_row_of_a_joint_call_carries_its_team_and_sees_its_own_teams_agents(monkeypatch):
    seen = {}

    class Pure:
        role = "local"
        pure_batch = True

        def __init__(self, spec):
            pass

        def command(self, view):
            return np.array([view.positions[view.agent][0], view.voltages[view.agent], 0.0, 0.0])

        def command_batch(self, views):
            seen["team"] = views.team.tolist()
            return np.stack([self.command(v) for v in views])

    teams = _teams("local", lambda b: [Pure(SPEC) for _ in range(N)])
    out = commands_for_teams("local", teams)
    assert seen["team"] == [0] * N + [1] * N + [2] * N
    for tr, c in zip(teams, out):  # views[k] picks row k's team's positions and voltages
        np.testing.assert_array_equal(c[:, 0], tr.views.positions[:, 0])
        np.testing.assert_array_equal(c[:, 1], tr.views.voltages)


def test_a_plugin_with_only_command_works_through_the_per_agent_adapter_on_each_teams_own_instances():
    class Counter:  # state on the instance: each agent of each team counts its own calls
        role = "local"

        def __init__(self, spec):
            self.n = 0

        def command(self, view):
            self.n += 1
            return np.array([float(view.agent), float(self.n), view.a[1], 0.0])

    teams = _teams("local", lambda b: [Counter(SPEC) for _ in range(N)])
    for step in (1, 2):
        out = commands_for_teams("local", teams)
        for tr, c in zip(teams, out):
            np.testing.assert_array_equal(c[:, 0], np.arange(N))
            np.testing.assert_array_equal(c[:, 1], step)  # never another team's calls
            np.testing.assert_array_equal(c[:, 2], tr.views.a[:, 1])
    assert all(p.n == 2 for tr in teams for p in tr.plugins)


def test_a_batch_plugin_without_pure_batch_is_called_team_by_team_on_its_own_instance():
    class Remembers:  # command_batch with state: never shared across teams
        role = "local"

        def __init__(self, spec):
            self.rows = 0

        def command(self, view):
            return np.zeros(4)

        def command_batch(self, views):
            assert set(views.team.tolist()) == {0}
            self.rows += len(views)
            return np.full((len(views), 4), float(self.rows))

    teams = _teams("local", lambda b: [Remembers(SPEC) for _ in range(N)])
    out = commands_for_teams("local", teams)
    assert all((c == N).all() for c in out)
    assert [tr.plugins[0].rows for tr in teams] == [N, N, N]


def test_a_failing_joint_call_is_made_again_team_by_team_and_the_failure_names_the_teams_agents():
    from taichi_cov.errors import PluginFailure

    class Fails:
        role = "local"
        pure_batch = True

        def __init__(self, spec):
            pass

        def command(self, view):
            return np.zeros(4)

        def command_batch(self, views):
            if len(views) > N:
                raise RuntimeError("joint")
            if views.a[0, 0] > 100:
                raise RuntimeError("this team's own")
            return np.zeros((len(views), 4))

    teams = _teams("local", lambda b: [Fails(SPEC) for _ in range(N)])
    assert all((c == 0).all() for c in commands_for_teams("local", teams))
    bad = teams[1]
    a = np.array(bad.views.a)
    a[0, 0] = 1e3
    teams[1] = TeamRows(bad.caller, bad.idx, LocalViews(**{**bad.views.__dict__, "a": a}), bad.names, bad.plugins,
                        bad.t, bad.step)
    with pytest.raises(PluginFailure, match=r"agents 0, 1, 2, 3\) raised RuntimeError: this team's own"):
        commands_for_teams("local", teams)


def test_the_learned_laws_rows_are_bitwise_the_same_alone_or_among_the_rows_of_other_teams():
    from controllers.policy import DEFAULT_PATH

    net = load_policy(DEFAULT_PATH)
    rng = np.random.default_rng(3)
    x = rng.normal(size=(7, 8))
    alone = np.stack([net(x[k:k + 1])[0] for k in range(len(x))])
    for m in (1, 6, 63, 511, 2048):  # other teams' rows before and after
        y = net(np.concatenate([rng.normal(size=(m, 8)), x, rng.normal(size=(m, 8))]))[m:m + len(x)]
        assert y.tobytes() == alone.tobytes(), m


def test_the_checker_fails_a_pure_batch_law_whose_rows_depend_on_the_other_team():
    class TeamMean:  # rows of one team agree with command; across teams it averages every team's voltages
        role = "local"
        pure_batch = True

        def __init__(self, spec):
            pass

        def command(self, view):
            return np.array([0.0, 0.0, 0.0, float(np.mean(view.voltages))])

        def command_batch(self, views):
            views = LocalViews.of(views)
            return np.tile([0.0, 0.0, 0.0, float(np.mean(views.voltages))], (len(views), 1))

    with pytest.raises(PluginCheckError, match=r"two teams of .*pure_batch.*bitwise from its own view"):
        check_controller(TeamMean)
    TeamMean.pure_batch = False  # without the promise it is called team by team: nothing to check
    check_controller(TeamMean)


def test_a_twin_team_keeps_the_layout_and_joins_as_team_one():
    views = local_views(SPEC, 4, seed=2)
    group = [v for v in views if v.positions is views[0].positions]
    twin = twin_team(group)
    joint = concatenate_local_views([LocalViews.of(group), LocalViews.of(twin)])
    assert joint.positions.shape == (2, len(group[0].positions), 3) and joint.team.tolist() == [0] * len(group) + [1] * len(group)
    assert np.array_equal(joint[len(group)].positions, twin[0].positions)
