"""Commands that look before flying: ``plan``, ``bound``, ``scenarios``, ``controllers``, ``check-controller``."""
from __future__ import annotations

import os
import sys

from .run import _count

def _cmd_plan(args) -> int:
    from ..protocol.deployment import schedule_for
    from ..scenario import load_scenario, team_size_check

    from ..scenario import MAX_STEPS

    sc = load_scenario(args.scenario)
    t_end = args.t_final or sc.t_final
    if t_end / sc.dt > MAX_STEPS:  # the run's own cap, before the schedule is listed (issue 31)
        raise ValueError(f"--t-final = {t_end:g}: at most {MAX_STEPS:.0e} steps of time.dt = {sc.dt:g} s "
                         f"({MAX_STEPS * sc.dt:g} s), as for a run")
    b = sc.battery
    print(f"{sc.name}: N = {sc.n_agents}, T* = {b.t_star:g} s, virtual deployment points every T*/N = "
          f"{b.t_star / sc.n_agents:g} s, schedule = {b.schedule}")
    print(team_size_check(sc).message)
    if sc.decay_rate or sc.decay_map:
        from ..scenario.sizing import scenario_bound

        print(scenario_bound(sc).message)
    print(f"{'agent':>5s} {'battery':>7s} {'virtual':>9s} {'T_w':>7s} {'take-off':>9s} {'T_i':>7s} {'cutoff':>9s}")
    for s in schedule_for(sc, t_end):
        print(f"{s.agent:5d} {s.battery_index:7d} {s.nominal:9.1f} {s.takeoff - s.nominal:7.1f} {s.takeoff:9.1f} "
              f"{s.lifespan:7.1f} {s.cutoff:9.1f}")
    return 0


def _cmd_bound(args) -> int:
    from ..model.bounds import bound_for

    if args.persistent is not None:
        return _cmd_bound_persistent(args)
    only = [flag for flag, v in (("--decay-rate", args.decay_rate), ("--level", args.level)) if v is not None]
    if only:
        raise ValueError(f"bound: {' and '.join(only)} appl{'y' if len(only) > 1 else 'ies'} only with "
                         "--persistent SCENARIO")
    missing = [flag for flag, v in (("--u-max", args.u_max), ("--t-star", args.t_star), ("--radius", args.radius))
               if v is None]
    if missing:
        raise ValueError(f"bound: {', '.join(missing)} required (or --persistent SCENARIO)")
    r = bound_for(args.u_max, args.t_star, args.radius)
    print(f"f = U_max T*/R_D = {r.f:.6g}")
    print(r.message)
    return 0 if r.feasible else 1


def _cmd_bound_persistent(args) -> int:
    from ..scenario.sizing import scenario_bound
    from ..scenario import load_scenario

    given = [flag for flag, v in (("--u-max", args.u_max), ("--t-star", args.t_star), ("--radius", args.radius))
             if v is not None]
    if given:
        raise ValueError(f"bound: {', '.join(given)} do not apply with --persistent (the scenario gives them)")
    sc = load_scenario(args.persistent)
    b = scenario_bound(sc, level=args.level, decay_rate=args.decay_rate)
    print(b.message)
    print(f"{sc.name}: N = {sc.n_agents} " + ("meets" if sc.n_agents >= b.n_min else "is below") +
          f" the persistent bound N >= {b.n_min} (necessary, not sufficient: overlap and travel raise it)")
    return 0 if sc.n_agents >= b.n_min else 1


def _cmd_scenarios(args) -> int:
    from ..scenario import builtin_names, load_scenario

    rows = []
    for name in builtin_names():
        sc = load_scenario(name)
        rows.append((name, _count(sc.n_agents, "agent"), sc.domain.kind, sc.description))
    print(_aligned(("name", "team", "domain", "description"), rows))
    return 0


def _cmd_controllers(args) -> int:
    from ..control.registry import available

    rows = []
    for info in available():
        role, _, why = str(info.role).partition(": ")  # a plug-in that fails to load: "broken: <error>"
        rows.append((info.name, role, info.package, info.target + (f"  ({why})" if why else "")))
    print(_aligned(("name", "role", "package", "entry point"), rows))
    return 0


def _cmd_check_controller(args) -> int:
    from ..control.checker import PluginCheckError, check_controller

    settings = None
    if args.scenario is not None:
        from ..scenario import load_scenario

        settings = load_scenario(args.scenario).plugin_settings.get(args.name)
    from ..control.checker import CALL_TIME_LIMIT

    limit = CALL_TIME_LIMIT if args.call_time_limit is None else args.call_time_limit
    try:
        check_controller(args.name, settings=settings, role=args.role, call_time_limit=limit)
    except PluginCheckError as exc:
        print(f"taichi-cov: {exc}", file=sys.stderr, flush=True)
        if exc.hung:  # a plug-in call still runs in a daemon thread: end without waiting for it
            sys.stdout.flush()
            os._exit(1)
        return 1
    print(f"controller {args.name!r}: every check passed (construction, settings, command"
          f"{', command_batch' if _has_batch(args.name) else ''} on generated views)")
    return 0


def _has_batch(name: str) -> bool:
    from ..control.registry import load

    return callable(getattr(load(name), "command_batch", None))


def _aligned(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    """A plain-text table: columns padded to their widest cell, the last one left free."""
    widths = [max(len(r[k]) for r in [header, *rows]) for k in range(len(header) - 1)]
    lines = ["  ".join([c.ljust(w) for c, w in zip(r[:-1], widths)] + [r[-1]]).rstrip() for r in [header, *rows]]
    return "\n".join(lines)
