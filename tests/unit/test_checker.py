"""taichi_cov.check_controller: names every fault of a broken plug-in; every installed plug-in passes."""
from __future__ import annotations

import re
from importlib.metadata import entry_points

import numpy as np
import pytest

import taichi_cov
from taichi_cov.control import LocalViews
from taichi_cov.control.checker import PluginCheckError, check_controller, local_views, tracker_views
from taichi_cov.cli import main
from taichi_cov.errors import PluginError, SettingsError
from taichi_cov.control.registry import GROUP
from taichi_cov.scenario import AgentSpec


class Good:
    role = "local"

    def __init__(self, spec, settings=None):
        self.gain = float((settings or {}).get("gain", 0.1))
        if self.gain <= 0:
            raise SettingsError(f"gain = {self.gain}: must be > 0")

    def command(self, view):
        return self.gain * view.a[[1, 2, 3, 5]]

    def command_batch(self, views):
        return np.array([self.command(v) for v in views])


class NoRole(Good):
    role = None


class WrongRole(Good):
    role = "pilot"


class NoSpec(Good):
    def __init__(self):  # the core calls cls(spec)
        pass


class BuggyInit(Good):
    def __init__(self, spec, settings=None):
        {}["typo"]


class NoSettings:
    role = "tracker"

    def __init__(self, spec):
        pass

    def command(self, view):
        return np.zeros(4)


class NaNs(Good):
    def command(self, view):
        return np.array([np.nan, 0.0, 0.0, 0.0])


class ThreeNumbers(Good):
    def command(self, view):
        return np.zeros(3)


class Raises(Good):
    def command(self, view):
        raise ZeroDivisionError("oops")


class Mutates(Good):
    def command(self, view):
        view.a[0] = 99.0
        return super().command(view)


class BatchDisagrees(Good):
    def command_batch(self, views):
        return super().command_batch(views) * (1 + 1e-6) + 1e-3


class BatchShape(Good):
    def command_batch(self, views):
        return np.zeros((len(views), 3))


class SeveralFaults(Good):
    role = "local"

    def command(self, view):
        return [1.0, 2.0] if view.agent == 0 else [np.inf, 0, 0, 0]

    def command_batch(self, views):
        raise RuntimeError("not written yet")


class TeamArrays(Good):
    """A correct batched law that reads the batch's team arrays, as a real step gives them."""

    def command(self, view):
        centroid = view.positions.mean(axis=0)
        return np.r_[0.01 * (centroid - view.position) * view.voltages[view.agent] + 1e-3 * view.time, 0.0]

    def command_batch(self, views):
        b = LocalViews.of(views)
        d = b.positions.mean(axis=0) - b.positions[b.agent]
        return np.c_[0.01 * d * b.voltages[b.agent][:, None] + 1e-3 * b.time, np.zeros(len(b))]


def test_a_batched_law_reading_the_team_arrays_passes():
    check_controller(TeamArrays)  # a batch mixing random teams made this fail (rows 1-11 disagreed)


def test_local_batches_hold_one_team_at_one_time():
    from taichi_cov.control.checker import teams

    views = local_views(AgentSpec(body_radius=0.3, sensing_range=2.0), 12, seed=1)
    groups = teams(views)
    assert sum(map(len, groups)) == 12 and any(len(g) > 1 for g in groups)
    for g in groups:
        assert len({views[k].agent for k in g}) == len(g)
        assert all(views[k].positions is views[g[0]].positions and views[k].time == views[g[0]].time for k in g)


def test_a_good_plug_in_passes_with_and_without_settings():
    assert check_controller(Good) is None
    assert check_controller(Good, settings={"gain": 0.5}) is None
    assert taichi_cov.check_controller is check_controller


@pytest.mark.parametrize("cls,settings,role,fault", [
    (NoRole, None, None, "role: the class attribute `role` is None"),
    (WrongRole, None, None, "role: the class attribute `role` is 'pilot'"),
    (Good, None, "tracker", "declares role 'local', but must fill role 'tracker'"),
    (NoSpec, None, None, "constructor: controller 'NoSpec': its constructor NoSpec() cannot be called as (spec)"),
    (BuggyInit, None, None, "constructor: raised KeyError: 'typo'"),
    (Good, {"gain": -1.0}, None, "settings rejected: rejected by plug-in 'Good': gain = -1.0: must be > 0"),
    (NoSettings, {"x": 1}, None, "settings rejected: controller 'NoSettings' takes no settings"),
    (NaNs, None, None, "expected 4 finite numbers"),
    (ThreeNumbers, None, None, "returned array([0., 0., 0.]): expected 4 finite numbers"),
    (Raises, None, None, "command (views 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11): raised ZeroDivisionError: oops"),
    (Mutates, None, None, "command (views 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11): changed its view (a); views are "
                          "read-only"),
    (BatchDisagrees, None, None, "command_batch of 1: disagrees with command beyond 1e-09 relative on view 0 "),
    (BatchShape, None, None, "command_batch of 1: controller 'BatchShape' returned"),
])
def test_each_fault_is_named(cls, settings, role, fault):
    with pytest.raises(PluginCheckError) as info:
        check_controller(cls, settings=settings, role=role)
    assert fault in str(info.value), str(info.value)


def test_every_problem_is_listed_in_one_message():
    with pytest.raises(PluginCheckError) as info:
        check_controller(SeveralFaults)
    msg = str(info.value)
    assert "returned [1.0, 2.0]" in msg and "returned [inf, 0, 0, 0]" in msg
    assert "command_batch of 1: raised RuntimeError: not written yet" in msg
    assert any(p.startswith("command_batch of ") and not p.startswith("command_batch of 1:")
               and p.endswith("raised RuntimeError: not written yet") for p in info.value.problems), msg
    assert msg.startswith(f"controller 'SeveralFaults' failed {len(info.value.problems)} check(s):")
    assert len(info.value.problems) >= 3 and len(set(info.value.problems)) == len(info.value.problems)


@pytest.mark.parametrize("make", [local_views, tracker_views])
def test_generated_views_are_valid_and_reproducible(make):
    spec = AgentSpec(body_radius=0.3, sensing_range=2.0)
    a, b = make(spec, 6, seed=3), make(spec, 6, seed=3)
    assert len(a) == 6 and all(np.array_equal(x.position, y.position) for x, y in zip(a, b))
    for v in a:
        if make is tracker_views:
            d = np.linalg.norm(v.others - v.position, axis=1)
            assert np.all(d > v.r_self + v.r_others) and 0 < v.r_z_fraction < 1
        else:
            assert np.array_equal(v.positions[v.agent], v.position) and v.a.shape == (6,)
    if make is tracker_views:
        assert {len(v.others) for v in a} >= {0, 1, 2, 3} and any(v.target_yaw is None for v in a)


#: installed test plug-ins that are broken on purpose, and how the checker must name their fault
BROKEN_ON_PURPOSE = {"test_broken": "failed to import", "test_badshape": "expected 4 finite numbers"}


@pytest.mark.parametrize("name", sorted(ep.name for ep in entry_points(group=GROUP)))
def test_every_installed_plug_in_passes_the_checker(name):
    if name in BROKEN_ON_PURPOSE:
        with pytest.raises(PluginError, match=BROKEN_ON_PURPOSE[name]):
            check_controller(name)
    else:
        check_controller(name)


def test_builtin_settings_are_checked_too():
    check_controller("mpc", settings={"horizon": 5, "solver": "ipopt"})
    check_controller("lyapunov_barrier", settings={"kind": "quintic"})
    with pytest.raises(PluginCheckError, match="settings rejected: .*unknown key.*horizon"):
        check_controller("lyapunov_barrier", settings={"horizon": 5})


def test_cli_check_controller(capsys):
    assert main(["check-controller", "lyapunov_barrier"]) == 0
    assert "lyapunov_barrier" in capsys.readouterr().out
    assert main(["check-controller", "gradient", "--role", "tracker"]) == 1
    assert "declares role 'local', but must fill role 'tracker'" in capsys.readouterr().err
    assert main(["check-controller", "no_such_law"]) == 2
    assert "not installed" in capsys.readouterr().err


class RowCache(Good):
    """A stateful law: caches each step's rows by their place in the batch (instead of by agent), so a
    batch of the same views in another order or grouping, on the same instance, gets stale rows."""

    def __init__(self, spec, settings=None):
        super().__init__(spec, settings)
        self._time, self._rows = None, {}

    def command_batch(self, views):
        views = LocalViews.of(views)
        if views.time != self._time:
            self._time, self._rows = views.time, {}
        return np.array([self._rows.setdefault(k, self.command(v)) for k, v in enumerate(views)])


def test_a_law_whose_batched_rows_depend_on_the_grouping_fails():
    # its batches agree with command as a step first builds them: only the regrouped batches expose it
    with pytest.raises(PluginCheckError) as caught:
        check_controller(RowCache, n_views=12)
    assert len(caught.value.problems) == 1, caught.value.problems
    assert re.match(r"command_batch: a row depends on how the views are batched: view \d+ gave \[.*\] in a batch "
                    r"of views \[[\d, ]+\], \[.*\] before \(views [\d, ]+\); .* keep no state between rows or calls$",
                    caught.value.problems[0])


def test_a_stateless_batched_law_passes_every_regrouping():
    from taichi_cov.control.checker import regroupings, teams

    views = local_views(AgentSpec(position=(0.0, 0.0, 1.0)), 12)
    assert any(len(g) > 2 for g in teams(views)) and regroupings(views)
    check_controller(Good, n_views=12)
