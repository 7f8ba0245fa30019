"""A checker for controller plug-ins, in the spirit of Gymnasium's ``check_env``.

``check_controller("my_law")`` (an installed entry-point name) or ``check_controller(MyLaw)`` builds
the plug-in exactly as a simulation does (:func:`taichi_cov.control.registry.construct`), calls it on several
random but valid views of its role (:class:`~taichi_cov.control.LocalView` or
:class:`~taichi_cov.control.TrackerView`: random poses, neighbours, targets), singly and through
``command_batch`` when it has one, and raises one :class:`PluginCheckError` listing every problem:
a missing or wrong ``role``, a constructor that cannot be called as the contract says, settings it
rejects, a command that raises (``SystemExit`` and any BaseException included), overruns the call
time limit (each call runs in a daemon thread, joined with ``call_time_limit``), is not 4 finite
numbers, mutates its view, a ``command_batch`` that disagrees with ``command`` (by more than 1e-9
relative to the row's largest entry) or whose rows change when the same views are batched in another
order or grouping (deviation 96), and, for a class that sets ``pure_batch = True``, a ``command_batch`` whose
rows for two teams in one call are not bitwise each team's rows alone (deviation 123).
``taichi-cov check-controller NAME`` runs the same from the command line.
"""
from __future__ import annotations

import copy
import math
from dataclasses import fields
from typing import Any, Mapping

import numpy as np

from . import (LocalView, LocalViews, TrackerView, TrackerViews, checked_command, checked_commands,
               concatenate_local_views, concatenate_tracker_views)
from ..errors import PluginError, ScenarioError
from .registry import ROLES, construct, load
from ..scenario import AgentSpec

BATCH_RTOL = 1e-9  #: command_batch must match command to this, relative to the row's largest |entry|
N_VIEWS = 8
CALL_TIME_LIMIT = 10.0  #: seconds each constructor / command / command_batch call may take (``--call-time-limit``)


class PluginCheckError(PluginError):
    """Every problem :func:`check_controller` found in one plug-in; ``problems`` lists them. ``hung``: a call
    overran the time limit and still runs in a daemon thread (the CLI then ends with ``os._exit``)."""

    def __init__(self, name: str, problems: list[str], hung: bool = False) -> None:
        self.name, self.problems, self.hung = name, list(problems), hung
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"controller {name!r} failed {len(self.problems)} check(s):\n{lines}")

    def __reduce__(self):  # deviation 94: crosses a process boundary intact
        return type(self), (self.name, self.problems, self.hung), self.__dict__


def _spec(rng: np.random.Generator) -> AgentSpec:
    """A valid agent: r < R, μR² > 1, α in [π/4, π/2)."""
    r = float(rng.uniform(0.1, 0.5))
    R = float(rng.uniform(4 * r, 10 * r))
    return AgentSpec(position=tuple(rng.uniform(-3, 3, 3)), yaw=float(rng.uniform(-math.pi, math.pi)),
                     body_radius=r, sensing_range=R, half_angle=float(rng.uniform(math.pi / 4, 0.45 * math.pi)),
                     mu=float(2.0 / R ** 2 + rng.uniform(0, 100)), u_max=float(rng.uniform(0.1, 2.0)),
                     yaw_rate_max=float(rng.uniform(0.2, 2.0)))


def _separated(rng: np.random.Generator, centre: np.ndarray, m: int, clearance: float, spread: float) -> np.ndarray:
    """``m`` points within ``spread`` of ``centre``, each more than ``clearance`` from it and from one another."""
    pts: list[np.ndarray] = []
    while len(pts) < m:
        p = centre + rng.uniform(-spread, spread, 3)
        if all(np.linalg.norm(p - q) > clearance for q in [centre, *pts]):
            pts.append(p)
    return np.array(pts, dtype=np.float64).reshape(-1, 3)


def local_views(spec: AgentSpec, n: int = N_VIEWS, seed: int = 0) -> list[LocalView]:
    """``n`` random valid local-law views of agent ``spec``: random teams of 1 to 5 agents (random integrals
    and voltages), several agents' views of each team, as one real step gives them (same ``time``,
    ``positions`` and ``voltages`` objects); :func:`teams` groups them back."""
    rng = np.random.default_rng(seed)
    out: list[LocalView] = []
    k = 0
    while len(out) < n:
        team = int(rng.integers(1, 6))
        centre = np.asarray(spec.position, float) + rng.uniform(-1, 1, 3)
        others = _separated(rng, centre, team - 1, 2.2 * spec.body_radius, spec.sensing_range)
        positions = np.asarray(np.insert(others, int(rng.integers(team)), centre, axis=0))
        voltages = rng.uniform(10.0, 12.6, team)
        time = float(k * rng.uniform(0.05, 5.0))
        k += 1
        for me in rng.permutation(team)[:min(team, n - len(out))]:
            out.append(LocalView(agent=int(me), time=time, position=positions[int(me)],
                                 yaw=float(rng.uniform(-math.pi, math.pi)), a=rng.normal(0, 2.0, 6),
                                 e_hat=float(-abs(rng.normal(0, 5))), e_hat_aug=float(-abs(rng.normal(0, 5))),
                                 positions=positions, voltages=voltages, spec=spec))
    return out


def teams(views: list) -> list[list[int]]:
    """Indices of the views that one step could batch together: local views of one team at one time
    (``LocalViews`` keeps one ``positions``/``voltages``/``time`` for the whole batch); tracker views all."""
    if not views or not isinstance(views[0], LocalView):
        return [list(range(len(views)))]
    groups: dict[tuple, list[int]] = {}
    for k, v in enumerate(views):
        groups.setdefault((id(v.positions), id(v.voltages), v.time), []).append(k)
    return list(groups.values())


def tracker_views(spec: AgentSpec, n: int = N_VIEWS, seed: int = 0) -> list[TrackerView]:
    """``n`` random valid tracker views: a target, 0 to 4 neighbours clear of the agent, level or tilted."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        pos = np.asarray(spec.position, float) + rng.uniform(-1, 1, 3)
        m = k % 5
        r_others = rng.uniform(0.1, 0.5, m)
        others = _separated(rng, pos, m, spec.body_radius + 0.5 + 0.1, 0.9 * spec.sensing_range)
        tilt = k % 3 == 2
        out.append(TrackerView(position=pos, yaw=float(rng.uniform(-math.pi, math.pi)),
                               target=pos + rng.uniform(-3 * spec.sensing_range, 3 * spec.sensing_range, 3),
                               target_yaw=None if k % 4 == 1 else float(rng.uniform(-math.pi, math.pi)),
                               others=others, r_self=spec.body_radius, r_others=r_others,
                               sensing_range=spec.sensing_range, u_max=spec.u_max, yaw_rate_max=spec.yaw_rate_max,
                               yaw_gain=float(rng.uniform(0.5, 2.0)), r_z_fraction=float(rng.uniform(0.1, 0.9)),
                               slow_radius=float(rng.uniform(0.0, 0.5)),
                               roll=float(rng.uniform(-0.2, 0.2)) if tilt else 0.0,
                               pitch=float(rng.uniform(-0.2, 0.2)) if tilt else 0.0))
    return out


def _arrays(view) -> dict[str, Any]:
    return {f.name: copy.deepcopy(getattr(view, f.name)) for f in fields(view)}


def _mutated(view, before: dict[str, Any]) -> list[str]:
    bad = []
    for key, old in before.items():
        new = getattr(view, key)
        if isinstance(old, np.ndarray):
            same = isinstance(new, np.ndarray) and old.shape == new.shape and np.array_equal(old, new, equal_nan=True)
        else:
            same = new is old or new == old
        if not same:
            bad.append(key)
    return bad


class _Problems:
    """Problems in the order found; one that recurs on several views is listed once, with those views."""

    def __init__(self) -> None:
        self._seen: dict[tuple[str, str], list[int]] = {}

    def add(self, where: str, text: str, view: int | None = None) -> None:
        views = self._seen.setdefault((where, text), [])
        if view is not None:
            views.append(view)

    def __bool__(self) -> bool:
        return bool(self._seen)

    def lines(self) -> list[str]:
        out = []
        for (where, text), views in self._seen.items():
            if views:
                where += f" (view{'s' if len(views) > 1 else ''} {', '.join(map(str, views))})"
            out.append(f"{where}: {text}")
        return out


class _CallFailed(Exception):
    """A guarded plug-in call raised (anything, SystemExit included) or overran the time limit."""


class _Caller:
    """Plug-in calls in a daemon thread, joined with a time limit (issue 24): whatever the call raises,
    BaseException included, comes back as :class:`_CallFailed`; a call that overruns is left running
    (``hung``) and reported, and no further call is made."""

    def __init__(self, limit: float | None) -> None:
        self.limit, self.hung = limit, False

    def __call__(self, fn, *args):
        import threading

        if self.hung:
            raise _CallFailed("not called: an earlier call is still running")
        box: dict[str, Any] = {}

        def target() -> None:
            try:
                box["value"] = fn(*args)
            except BaseException as exc:  # noqa: BLE001 - SystemExit, KeyboardInterrupt, custom BaseExceptions
                box["error"] = exc

        t = threading.Thread(target=target, name="taichi-cov-check-call", daemon=True)
        t.start()
        t.join(self.limit)
        if t.is_alive():
            self.hung = True
            raise _CallFailed(f"did not return within the call time limit of {self.limit:g} s (still running; "
                              "--call-time-limit sets the limit)")
        if "error" in box:
            exc = box["error"]
            if isinstance(exc, PluginError):
                raise _CallFailed(str(exc)) from exc
            raise _CallFailed(f"raised {type(exc).__name__}: {exc}") from exc
        return box.get("value")


def _resolve(name_or_class) -> tuple[str, Any]:
    if isinstance(name_or_class, str):
        return name_or_class, load(name_or_class)
    return getattr(name_or_class, "__name__", repr(name_or_class)), name_or_class


def check_controller(name_or_class, settings: Mapping[str, Any] | None = None, role: str | None = None,
                     n_views: int = N_VIEWS, seed: int = 0, call_time_limit: float | None = CALL_TIME_LIMIT) -> None:
    """Check a controller plug-in; raise :class:`PluginCheckError` listing every problem, else return None.

    ``name_or_class``: an installed entry-point name or the class itself. ``settings``: the table a
    scenario's ``[settings.<name>]`` would hand it (None: none). ``role``: the role it must fill
    (default: the one it declares). ``call_time_limit``: seconds each call of the plug-in (constructor,
    ``command``, ``command_batch``, each in a daemon thread) may take; None: no limit. Whatever a call raises,
    ``SystemExit`` and other BaseExceptions included, is a problem listed like any other.
    """
    if call_time_limit is not None and not (isinstance(call_time_limit, (int, float)) and
                                            math.isfinite(call_time_limit) and call_time_limit > 0):
        raise ValueError(f"call_time_limit = {call_time_limit!r}: must be a finite number > 0 s (or None)")
    call = _Caller(call_time_limit)
    if role is not None and role not in ROLES:
        raise ValueError(f"role = {role!r}: must be one of {', '.join(ROLES)}")
    if not (isinstance(n_views, int) and n_views >= 1):
        raise ValueError(f"n_views = {n_views!r}: must be an integer >= 1")
    name, cls = _resolve(name_or_class)  # a plug-in that is not installed or does not import: PluginError
    problems = _Problems()
    declared = getattr(cls, "role", None)
    if declared not in ROLES:
        problems.add("role", f"the class attribute `role` is {declared!r}; it must be one of {', '.join(ROLES)}")
    elif role is not None and declared != role:
        problems.add("role", f"declares role {declared!r}, but must fill role {role!r}")
    use = role or (declared if declared in ROLES else None)
    if not callable(getattr(cls, "command", None)):
        problems.add("command", "the class has no command(view) method")
        use = None
    if use is None:
        raise PluginCheckError(name, problems.lines())
    rng = np.random.default_rng(seed)
    specs = [_spec(rng) for _ in range(2)]
    table = None if settings is None else dict(settings)

    def build(spec):
        try:
            return call(construct, cls, name, spec, table, "<check_controller>")
        except _CallFailed as failed:
            exc = failed.__cause__
            if isinstance(exc, ScenarioError):
                problems.add("settings rejected", exc.allowed)
            elif isinstance(exc, PluginError):
                cause = exc.__cause__
                problems.add("constructor", str(exc) if cause is None else f"raised {type(cause).__name__}: {cause}")
            else:
                problems.add("constructor", str(failed))
        return None

    single = build(specs[0])
    batched = build(specs[0]) if single is not None else None
    if single is None or batched is None:
        raise PluginCheckError(name, problems.lines(), hung=call.hung)
    make = local_views if use == "local" else tracker_views
    views = make(specs[0], n_views, seed) + make(specs[1], max(1, n_views // 2), seed + 1)
    commands: list[np.ndarray | None] = []
    for k, view in enumerate(views):
        before = _arrays(view)
        try:
            commands.append(checked_command(name, call(single.command, view)))
        except PluginError as exc:
            problems.add("command", str(exc), k)
            commands.append(None)
        except _CallFailed as exc:  # raised anything (BaseException too) or overran the time limit
            problems.add("command", str(exc), k)
            commands.append(None)
        if call.hung:
            raise PluginCheckError(name, problems.lines(), hung=True)
        changed = _mutated(view, before)
        if changed:
            problems.add("command", f"changed its view ({', '.join(changed)}); views are read-only", k)
    if callable(getattr(batched, "command_batch", None)):
        _check_batch(name, batched, views, commands, problems, call)
        if call.hung:
            raise PluginCheckError(name, problems.lines(), hung=True)
        if getattr(cls, "pure_batch", False):
            _check_teams(name, batched, views, problems, call)
            if call.hung:
                raise PluginCheckError(name, problems.lines(), hung=True)
    elif hasattr(batched, "command_batch"):
        problems.add("command_batch", "the attribute exists but is not callable")
    if problems:
        raise PluginCheckError(name, problems.lines())


def _differs(row: np.ndarray, ref: np.ndarray) -> bool:
    """Beyond BATCH_RTOL relative to the larger row's largest |entry|."""
    scale = max(float(np.max(np.abs(ref))), float(np.max(np.abs(row))), 1e-300)
    return bool(np.max(np.abs(row - ref)) > BATCH_RTOL * scale)


def regroupings(views: list) -> list[list[int]]:
    """Other batches of the same views a step could build (deviation 96): each team's views in reverse
    order, and split in two, after a trailing half first. A run calls ``command_batch`` on one instance for
    whichever agents share its group at that step, in agent order, so a row must not depend on its
    neighbours in the batch, its place in it, or what the instance remembers from earlier batches."""
    out = []
    for g in teams(views):
        if len(g) > 1:
            h = len(g) // 2
            out += [g[::-1], g[h:], g[:h]]
    return out


def _check_batch(name: str, ctl, views: list, commands: list, problems: _Problems, call=None) -> None:
    call = call or _Caller(CALL_TIME_LIMIT)
    seen: dict[int, np.ndarray] = {}  # each view's row in the first batch that held it
    moved: dict[int, tuple] = {}  # views whose row changed when regrouped: (row, the batch)
    # one agent, then every batch a step could build (a team's agents at one time; for trackers, all views),
    # then the same views batched otherwise: reversed, split (deviation 96)
    canonical = [[0], *(g for g in teams(views) if len(g) > 1 or len(views) == 1)]
    for n_batch, index in enumerate([*canonical, *regroupings(views)]):
        regrouped = n_batch >= len(canonical)
        group = [views[k] for k in index]
        where = f"command_batch of {len(group)}" + (" (regrouped)" if regrouped else "")
        before = [_arrays(v) for v in group]
        try:
            out = checked_commands(name, call(ctl.command_batch, list(group)), len(group))
        except PluginError as exc:
            problems.add(where, str(exc))
            continue
        except _CallFailed as exc:  # raised anything (BaseException too) or overran the time limit
            problems.add(where, str(exc))
            if call.hung:
                return
            continue
        for k, v, b in zip(index, group, before):
            changed = _mutated(v, b)
            if changed:
                problems.add(where, f"changed its views ({', '.join(changed)}); views are read-only", k)
        if regrouped:
            for k, row in zip(index, out):
                if k in seen and _differs(row, seen[k]):
                    moved.setdefault(k, (row.tolist(), index))
            continue
        for k, row in zip(index, out):
            seen.setdefault(k, row)
        bad = []
        for k, row in zip(index, out):
            ref = commands[k]
            if ref is None:
                continue
            if _differs(row, ref):
                bad.append(k)
                if len(bad) == 1:
                    first = (row.tolist(), ref.tolist())
        if bad:
            problems.add(where, f"disagrees with command beyond {BATCH_RTOL:g} relative on view"
                         f"{'s' if len(bad) > 1 else ''} {', '.join(map(str, bad))} (view {bad[0]}: {first[0]}, "
                         f"command: {first[1]})")
    if moved:
        k = min(moved)
        row, index = moved[k]
        problems.add("command_batch", f"a row depends on how the views are batched: view {k} gave {row} in a "
                     f"batch of views {index}, {seen[k].tolist()} before (views {', '.join(map(str, sorted(moved)))}"
                     "); a step batches whichever agents share the plug-in, in agent order, on one instance: "
                     "keep no state between rows or calls")


def twin_team(views: list, shift: float = 1.5):
    """Another team of the same layout as ``views`` (one team's views at one time): every position, target and
    neighbour moved by one vector, the yaws turned, the integrals and deficits rescaled, other voltages; as
    valid as the original (the relative geometry is kept)."""
    d = np.array([shift, -0.5 * shift, 0.25 * shift])
    if isinstance(views[0], LocalView):
        v0 = views[0]
        positions = np.asarray(v0.positions) + d
        voltages = np.asarray(v0.voltages)[::-1].copy()
        return [LocalView(agent=v.agent, time=v.time, position=positions[v.agent], yaw=float(-v.yaw),
                          a=np.asarray(v.a) * 0.7, e_hat=0.9 * v.e_hat, e_hat_aug=0.8 * v.e_hat_aug,
                          positions=positions, voltages=voltages, spec=v.spec) for v in views]
    return [TrackerView(position=np.asarray(v.position) + d, yaw=float(-v.yaw), target=np.asarray(v.target) + d,
                        target_yaw=None if v.target_yaw is None else float(-v.target_yaw),
                        others=np.asarray(v.others).reshape(-1, 3) + d, r_self=v.r_self, r_others=v.r_others,
                        sensing_range=v.sensing_range, u_max=v.u_max, yaw_rate_max=v.yaw_rate_max,
                        yaw_gain=v.yaw_gain, r_z_fraction=v.r_z_fraction, slow_radius=v.slow_radius, roll=v.roll,
                        pitch=v.pitch) for v in views]


def _team_batches(views: list) -> list[list[int]]:
    """The views a step would give one team's ``pure_batch`` call: a local team's agents at one time; the
    trackers' views of one level-flight flag (a batch's flag picks the tracker's formulas)."""
    if isinstance(views[0], LocalView):
        return [g for g in teams(views) if len(g) > 0]
    level = [k for k, v in enumerate(views) if v.roll == 0.0 and v.pitch == 0.0]
    tilted = [k for k in range(len(views)) if k not in set(level)]
    return [g for g in (level, tilted) if g]


def _check_teams(name: str, ctl, views: list, problems: _Problems, call) -> None:
    """A ``pure_batch`` plug-in is called once for the rows of several teams (``team`` marks each row's): each
    team's rows must be bitwise its rows alone (deviation 123), or a batch of runs is not each run alone."""
    for index in _team_batches(views):
        a = [views[k] for k in index]
        b = twin_team(a)
        if isinstance(a[0], LocalView):
            pa, pb = LocalViews.of(a), LocalViews.of(b)
            joint = concatenate_local_views([pa, pb])
        else:
            pa, pb = TrackerViews.of(a), TrackerViews.of(b)
            joint = concatenate_tracker_views([pa, pb], teams=True)
        where = f"command_batch of two teams of {len(a)} (pure_batch)"
        try:
            alone = [checked_commands(name, call(ctl.command_batch, p), len(p)) for p in (pa, pb)]
            both = checked_commands(name, call(ctl.command_batch, joint), len(joint))
        except PluginError as exc:
            problems.add(where, str(exc))
            continue
        except _CallFailed as exc:
            problems.add(where, str(exc))
            if call.hung:
                return
            continue
        want = np.concatenate(alone)
        if not np.array_equal(both, want):
            k = int(np.flatnonzero((both != want).any(axis=1))[0])
            team, row = (0, k) if k < len(a) else (1, k - len(a))
            problems.add(where, f"row {row} of team {team} is {both[k].tolist()} in one call with the other team and "
                         f"{want[k].tolist()} alone; a plug-in that sets pure_batch must give each row bitwise from "
                         "its own view (a batch of runs calls it once for all their teams' agents)")
