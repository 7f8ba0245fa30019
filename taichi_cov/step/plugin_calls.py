"""Orchestration: calling the controller plug-ins — grouping into batches, timing, checking, the time limit.

A :class:`PluginCaller` is owned by the :class:`~taichi_cov.step.simulation.Simulation`; it holds the call
bookkeeping of the plug-in instances (the time spent per role, the batch groups, what is running for
the watchdog) and never the simulation: the time and step a call is made at come as arguments, for
the messages.
"""
from __future__ import annotations

import contextlib
import logging
import operator
import signal
import threading
import time as _time
from typing import Iterator

import numpy as np

from dataclasses import dataclass
from typing import Sequence

from ..control import (LocalViews, TrackerViews, checked_command, checked_commands, concatenate_local_views,
                       concatenate_tracker_views)
from ..errors import PluginFailure, PluginTimeout, interrupt_is_users, sigints
from ..model.kinematics import level_flight


class CallTimeUp(BaseException):
    """Raised by the SIGALRM handler inside a plug-in call that overran ``call_time_limit`` (not an
    Exception: a plug-in's ``except Exception`` cannot swallow it); reported as a PluginTimeout."""


class PluginCaller:
    """Timed, checked, time-limited calls of the plug-ins' ``command`` / ``command_batch``."""

    def __init__(self, call_time_limit: float | None) -> None:
        self.call_time_limit = call_time_limit
        self.controller_time = {"local": [0.0, 0], "tracker": [0.0, 0]}  # seconds, calls
        self._group_cache: dict[str, tuple] = {}  # role -> (plug-in ids, group per agent, group keys)
        self.call_started: float | None = None  # time.monotonic() when the running plug-in call began (watchdog)
        self.call_what: tuple | None = None  # (name, role, agents, t, step) of the running call, for the watchdog's message
        self.abandoned = False  # the watchdog is writing the partial results: the main thread must not go on
        self._alarm_on = False  # inside time_limit() with the SIGALRM handler installed
        self._alarm_warned = False  # the limit is off here (not the main thread) and that was logged
        self._in_call = False  # a plug-in call under the time limit is running

    @contextlib.contextmanager
    def time_limit(self) -> Iterator[None]:
        """While inside: every plug-in call is limited to ``[controllers] call_time_limit`` seconds (a
        SIGALRM timer, so only in the main thread; elsewhere the limit is off, with a warning once)."""
        limit = self.call_time_limit
        if limit is None or self._alarm_on:
            yield
            return
        if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
            if not self._alarm_warned:
                self._alarm_warned = True
                logging.getLogger("taichi_cov").warning(
                    "controllers.call_time_limit = %g s is off: it needs the main thread (SIGALRM)", limit)
            yield
            return

        def on_alarm(signum, frame) -> None:
            if self._in_call:
                raise CallTimeUp

        previous = signal.signal(signal.SIGALRM, on_alarm)
        self._alarm_on = True
        try:
            yield
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)
            self._alarm_on = False

    def grouped(self, role: str, idx: np.ndarray, views, names: list, plugins: list, t: float,
                step: int) -> np.ndarray:
        """Commands for the agents ``idx``: one ``command_batch`` call per group of agents whose plug-ins
        are the same class with the same settings, else one ``command`` call per agent (in agent order);
        ``t``, ``step``: the time and the step being computed, for messages."""
        gid, reps = self.batch_groups(role, names, plugins)
        g = gid[idx]
        if g[0] >= 0 and (g == g[0]).all():  # the usual case: one batch for every agent
            return self.call_batch(role, names[idx[0]], plugins[idx[0]], views, idx, t, step)
        out = np.zeros((len(idx), 4))
        for k in np.flatnonzero(g < 0):
            i = int(idx[k])
            out[k] = self.call(role, names[i], plugins[i], views[int(k)], (i,), t, step)
        for group in np.unique(g[g >= 0]):
            ks = np.flatnonzero(g == group)
            sub = views if len(ks) == len(idx) else take(views, ks)
            out[ks] = self.call_batch(role, names[idx[ks[0]]], plugins[idx[ks[0]]], sub, idx[ks], t, step)
        return out

    def batch_groups(self, role: str, names: list, plugins: list) -> "tuple[np.ndarray, list]":
        """Per agent, the index of its ``command_batch`` group (−1: no batch entry point); recomputed only
        when the plug-in instances change (their settings are compared by repr, which is slow)."""
        cached = self._group_cache.get(role)  # holds the instances: their ids cannot be reused meanwhile
        if cached is not None and len(cached[0]) == len(plugins) and all(map(operator.is_, cached[0], plugins)):
            return cached[1], cached[2]
        keys: dict[tuple, int] = {}
        gid = np.full(len(plugins), -1, dtype=np.int64)
        for i, plug in enumerate(plugins):
            if hasattr(plug, "command_batch"):
                gid[i] = keys.setdefault((names[i], type(plug), settings_key(plug)), len(keys))
        self._group_cache[role] = (tuple(plugins), gid, list(keys))
        return gid, list(keys)

    def call(self, role: str, name: str, controller, view, agents: tuple[int, ...] | None, t: float,
             step: int) -> np.ndarray:
        """One timed, checked call of a plug-in's ``command`` (``agents``: the agent it is for, for messages)."""
        if agents is None:
            agents = (int(getattr(view, "agent", -1)),)
        t0 = _time.perf_counter()
        c = self._guarded(role, name, agents, controller.command, view, t, step)
        acc = self.controller_time[role]
        acc[0] += _time.perf_counter() - t0
        acc[1] += 1
        return checked_command(name, c, whose(role, agents), when(t, step))

    def call_batch(self, role: str, name: str, controller, views, agents: tuple[int, ...] | None, t: float,
                   step: int) -> np.ndarray:
        """One timed, checked call of a plug-in's ``command_batch`` for several agents: (M, 4)."""
        if agents is None:
            agents = tuple(int(a) for a in getattr(views, "agent", ()))
        t0 = _time.perf_counter()
        c = self._guarded(role, name, agents, controller.command_batch, views, t, step)
        acc = self.controller_time[role]
        acc[0] += _time.perf_counter() - t0
        acc[1] += len(views)
        return checked_commands(name, c, len(views), whose(role, agents), when(t, step), agents)

    def _guarded(self, role: str, name: str, agents: tuple[int, ...], fn, arg, t: float, step: int):
        """``fn(arg)`` under the call time limit; whatever it raises but the user's Ctrl-C (SystemExit and a
        KeyboardInterrupt of its own too: deviation 95) becomes a :class:`PluginFailure` naming the plug-in, its role and agents, the original chained."""
        limit = self.call_time_limit if self._alarm_on else None
        since = sigints()
        try:
            if limit is not None:
                self._in_call = True
                signal.setitimer(signal.ITIMER_REAL, limit)
            self.call_what = (name, role, agents, t, step)  # formatted only if the watchdog needs it
            self.call_started = _time.monotonic()  # the watchdog's clock (any thread, SIGALRM or not)
            try:
                return fn(arg)
            finally:
                self.call_started = None
                while self.abandoned:  # the watchdog is writing the partial results and ends the process
                    _time.sleep(1.0)
                if limit is not None:
                    signal.setitimer(signal.ITIMER_REAL, 0)
                    self._in_call = False
        except KeyboardInterrupt as exc:
            if interrupt_is_users(since):  # the user's Ctrl-C; one the plug-in raised is its failure (deviation 95)
                raise
            raise PluginFailure(f"controller {name!r} ({whose(role, agents)}) raised {type(exc).__name__}: "
                                f"{exc} {when(t, step)}; --debug shows its traceback", name, role, agents) from exc
        except CallTimeUp:
            raise PluginTimeout(f"controller {name!r} ({whose(role, agents)}) did not return within "
                                f"controllers.call_time_limit = {limit:g} s at t = {t:g} s (step "
                                f"{step}); stopped", name, role, agents) from None
        except BaseException as exc:  # noqa: BLE001 - the plug-in's own bug, SystemExit included: name it
            raise PluginFailure(f"controller {name!r} ({whose(role, agents)}) raised {type(exc).__name__}: "
                                f"{exc} at t = {t:g} s (step {step}); --debug shows its traceback",
                                name, role, agents) from exc


@dataclass(frozen=True)
class TeamRows:
    """One team's rows for a role's plug-ins at one step: what its :class:`PluginCaller` would call alone."""

    caller: PluginCaller
    idx: np.ndarray  # (M,) the team's agents of these rows
    views: "LocalViews | TrackerViews"  # their views (one team's: ``team`` all 0)
    names: list  # (N,) each agent's plug-in name for the role
    plugins: list  # (N,) each agent's plug-in instance for the role
    t: float  # the time and step being computed, for messages
    step: int


def commands_for_teams(role: str, teams: "Sequence[TeamRows]", joint: "TrackerViews | None" = None
                       ) -> "list[np.ndarray]":
    """Every team's commands for its rows of ``role`` (``"local"`` or ``"tracker"``), (M_b, 4) each, bitwise
    what each team's own :meth:`PluginCaller.grouped` gives (deviation 123).

    Teams whose rows all use one ``command_batch`` group of a plug-in class that sets ``pure_batch = True`` (each
    row a function of its own view: no state on the instance, so nothing is shared across teams), of one name,
    class and settings, with one call time limit (trackers: the same level-flight flag; local laws: the same
    time, team size and agents' specs), are called **once** for all their rows, the views of team b marked
    ``team == b``, on the instance of the first team's first row. Every other team is called as alone:
    ``command_batch`` per group on its own instances, and a plug-in without one through the per-agent adapter
    (``command`` on each agent's own instance). A joint call that fails is made again team by team, so the
    failure is reported naming the team's agents. ``joint``: the views of all of ``teams``' rows as one batch,
    exactly what ``concatenate_tracker_views`` makes of theirs (``teams.py``'s one pass, deviation 141), used
    when one joint call takes every team."""
    out: list = [None] * len(teams)
    groups: dict = {}
    for b, tr in enumerate(teams):
        key = _joint_key(role, tr)
        if key is None:
            out[b] = _alone(role, tr)
        else:
            groups.setdefault(key, []).append(b)
    for members in groups.values():
        whole = joint if len(members) == len(teams) else None
        done = len(members) > 1 and _joint_call(role, [teams[b] for b in members], whole)
        for k, b in enumerate(members):
            out[b] = done[k] if done else _alone(role, teams[b])
    return out


def _limited(caller: PluginCaller):
    """``caller.time_limit()``, or a no-op context where the scenario sets no call time limit."""
    return contextlib.nullcontext() if caller.call_time_limit is None else caller.time_limit()


def _alone(role: str, tr: TeamRows) -> np.ndarray:
    """The team's commands as its own step computes them (``PluginCaller.grouped``)."""
    with _limited(tr.caller):
        return tr.caller.grouped(role, tr.idx, tr.views, tr.names, tr.plugins, tr.t, tr.step)


def _joint_key(role: str, tr: TeamRows) -> "tuple | None":
    """What teams must share to be called together (None: this one is called alone)."""
    gid, keys = tr.caller.batch_groups(role, tr.names, tr.plugins)
    g = gid[tr.idx]
    if not len(g) or g[0] < 0 or not (g == g[0]).all() or not getattr(keys[g[0]][1], "pure_batch", False):
        return None
    v = tr.views
    if role == "tracker":  # the batch's level-flight flag picks the tracker's formulas
        return role, keys[g[0]], level_flight(v.roll, v.pitch), tr.caller.call_time_limit, tr.t, tr.step
    return role, keys[g[0]], tr.caller.call_time_limit, tr.t, tr.step, np.shape(v.positions), _SpecsKey(v.specs)


class _SpecsKey:
    """A team's agents' specs as a dict key: equal when the specs are (identity first; compared at most once
    per other team of the step, never hashed field by field)."""

    __slots__ = ("specs",)

    def __init__(self, specs: tuple) -> None:
        self.specs = specs

    def __hash__(self) -> int:
        return len(self.specs)

    def __eq__(self, other) -> bool:
        return isinstance(other, _SpecsKey) and (self.specs is other.specs or self.specs == other.specs)


def _joint_call(role: str, members: "list[TeamRows]", joint=None) -> "list[np.ndarray] | bool":
    """One checked ``command_batch`` call for every member team's rows (on ``joint``, their views concatenated,
    where given); False (nothing counted) if it fails."""
    tr0 = members[0]
    if joint is not None:
        views = joint
    elif role == "tracker":
        views = concatenate_tracker_views([m.views for m in members], teams=True)
    else:
        views = concatenate_local_views([m.views for m in members])
    i0 = int(tr0.idx[0])
    name, plug = tr0.names[i0], tr0.plugins[i0]
    t0 = _time.perf_counter()
    try:
        with _limited(tr0.caller):
            c = tr0.caller._guarded(role, name, (), plug.command_batch, views, tr0.t, tr0.step)
        c = checked_commands(name, c, len(views), whose(role, ()), when(tr0.t, tr0.step), ())
    except Exception:  # noqa: BLE001 - each team's own call reports it, naming its agents
        return False
    dt = (_time.perf_counter() - t0) / len(views)
    parts, k = [], 0
    for m in members:
        parts.append(c[k:k + len(m.idx)])
        k += len(m.idx)
        acc = m.caller.controller_time[role]
        acc[0] += dt * len(m.idx)
        acc[1] += len(m.idx)
    return parts


def when(t: float, step: int) -> str:
    """'at t = 3.2 s (step 17)': the step being computed, for messages."""
    return f"at t = {t:g} s (step {step})"


def whose(role: str, agents) -> str:
    """'local law of agent 2', 'tracker of agents 0, 3' (for messages)."""
    what = "local law" if role == "local" else role
    known = [int(a) for a in agents if a >= 0]
    if not known:
        return what
    return f"{what} of agent{'s' if len(known) > 1 else ''} {', '.join(map(str, known))}"


def take(views, ks: np.ndarray):
    """The sub-batch of ``views`` (LocalViews or TrackerViews) for the rows ``ks``."""
    if isinstance(views, TrackerViews):
        sub = [views[int(k)] for k in ks]
        return TrackerViews.of(sub)
    return LocalViews(agent=views.agent[ks], time=views.time, position=read_only(views.position[ks]),
                      yaw=read_only(views.yaw[ks]), a=read_only(views.a[ks]), e_hat=read_only(views.e_hat[ks]),
                      e_hat_aug=read_only(views.e_hat_aug[ks]), positions=views.positions, voltages=views.voltages,
                      specs=views.specs, team=read_only(views.team[ks]))


def settings_key(plugin) -> str:
    """Plug-ins of one class whose attributes print the same are one batch group."""
    try:
        return repr(sorted(vars(plugin).items()))
    except TypeError:  # no __dict__ (slots): one group per instance
        return str(id(plugin))


def read_only(a) -> np.ndarray:
    """A read-only copy for a plug-in's view."""
    a = np.array(a)
    a.setflags(write=False)
    return a
