"""The schema of a simulation's state: every leaf of a decoded checkpoint checked by value (issue 31, deviation 87).

A checkpoint's bytes are hashed, but a crafted one re-encoded with the project's own encoder passes the hashes;
what it holds is then checked here before anything is restored: :func:`check_state` walks the decoded state
against :func:`state_schema` — a tree of rules, one per member, with the ranges a scenario's values have
(finite, sign, bounds, integers, modes within their enum, counts >= 0, shapes of N agents and of the field's
voxels). A member without a rule is refused (so a new state member cannot slip through unchecked: it needs a
rule here first), and so is a missing one. The restored plug-in objects must be of the classes the scenario's
``[controllers]`` name, agent by agent (deviation 88). Every problem is one :class:`CheckpointError` naming the
file and the entry.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .checkpoint import CheckpointError


class _Bad(Exception):
    def __init__(self, where: str, what: str) -> None:
        super().__init__(where, what)
        self.where, self.what = where, what


Rule = Callable[[Any, str], None]


def _short(v: Any) -> str:
    text = repr(v.tolist() if isinstance(v, np.ndarray) and v.size <= 4 else v)
    return text if len(text) <= 40 else text[:37] + "..."


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def real(lo: float | None = None, hi: float | None = None, *, integer: bool = False, shape: tuple | None = None,
         nan: bool = False, inf: bool = False, values: tuple | None = None) -> Rule:
    """A number (``shape`` None) or an array of ``shape`` (ints, or None for any length) of real numbers in
    [lo, hi]; finite unless ``nan`` / ``inf`` allow those; integers when ``integer``; one of ``values``."""
    allowed = ("finite" + (" or NaN" if nan else "") + (" or ±inf" if inf else "")
               + ("" if lo is None else f", >= {lo:g}") + ("" if hi is None else f", <= {hi:g}")
               + (", an integer" if integer else "") + ("" if values is None else f", one of {list(values)}"))

    def check(v: Any, where: str) -> None:
        if shape is None:
            if not _is_num(v) and not (isinstance(v, np.ndarray) and v.ndim == 0 and v.dtype.kind in "iuf"):
                raise _Bad(where, f"= {_short(v)}: must be a number ({allowed})")
            a = np.asarray(v)
        else:
            if not isinstance(v, np.ndarray) or v.dtype.kind not in "iuf":
                raise _Bad(where, f"= {_short(v)}: must be an array of real numbers")
            if v.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, v.shape)):
                want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
                raise _Bad(where, f"has shape {v.shape}, expected {want}")
            a = v
        if integer and a.dtype.kind not in "iu":
            raise _Bad(where, f"= {_short(v)}: must be an integer ({allowed})")
        if a.size == 0:
            return
        af = a.astype(np.float64) if a.dtype.kind == "f" else a
        bad = np.zeros(a.shape, dtype=bool)
        if a.dtype.kind == "f":
            bad |= np.isnan(af) if not nan else False
            bad |= np.isinf(af) if not inf else False
        with np.errstate(invalid="ignore"):
            if lo is not None:
                bad |= af < lo
            if hi is not None:
                bad |= af > hi
        if values is not None:
            bad |= ~np.isin(a, np.asarray(values))
        if bad.any():
            first = a[bad].flat[0] if a.ndim else a[()]
            at = "" if a.ndim == 0 else f" (at {tuple(int(i) for i in np.argwhere(bad)[0])})"
            raise _Bad(where, f"holds {_short(first.item() if hasattr(first, 'item') else first)}{at}: "
                              f"must be {allowed}")
    return check


def boolean(shape: tuple | None = None) -> Rule:
    def check(v: Any, where: str) -> None:
        if shape is None:
            if not isinstance(v, (bool, np.bool_)):
                raise _Bad(where, f"= {_short(v)}: must be true or false")
            return
        if not isinstance(v, np.ndarray) or v.dtype.kind != "b" or v.ndim != len(shape) or \
                any(s is not None and s != d for s, d in zip(shape, v.shape)):
            raise _Bad(where, f"= {_short(v)}: must be a bool array of shape {shape}")
    return check


def text(*choices: str) -> Rule:
    def check(v: Any, where: str) -> None:
        if not isinstance(v, str) or (choices and v not in choices):
            raise _Bad(where, f"= {_short(v)}: must be " + (f"one of {list(choices)}" if choices else "a string"))
    return check


def optional(rule: Rule) -> Rule:
    def check(v: Any, where: str) -> None:
        if v is not None:
            rule(v, where)
    return check


def table(members: dict[str, Rule], optional_keys: tuple = ()) -> Rule:
    """A dict with exactly these keys (``optional_keys`` may be absent), each checked by its rule."""
    def check(v: Any, where: str) -> None:
        if not isinstance(v, dict):
            raise _Bad(where, f"= {_short(v)}: must be a table")
        unknown = [k for k in v if k not in members]
        if unknown:
            raise _Bad(f"{where}[{unknown[0]!r}]", "is not a member of the state (no rule for it): refused")
        missing = [k for k in members if k not in v and k not in optional_keys]
        if missing:
            raise _Bad(f"{where}[{missing[0]!r}]", "is missing")
        for k, x in v.items():
            members[k](x, f"{where}[{k!r}]")
    return check


def mapping(key: Rule, value: Rule) -> Rule:
    def check(v: Any, where: str) -> None:
        if not isinstance(v, dict):
            raise _Bad(where, f"= {_short(v)}: must be a table")
        for k, x in v.items():
            key(k, f"{where} key {k!r}")
            value(x, f"{where}[{k!r}]")
    return check


def sequence(rule: Rule, length: int | None = None, kind: type = list) -> Rule:
    def check(v: Any, where: str) -> None:
        if type(v) is not kind or (length is not None and len(v) != length):
            raise _Bad(where, f"= {_short(v)}: must be a {kind.__name__}"
                              + ("" if length is None else f" of {length}"))
        for k, x in enumerate(v):
            rule(x, f"{where}[{k}]")
    return check


def pair(first: Rule, second: Rule, kind: type = tuple) -> Rule:
    def check(v: Any, where: str) -> None:
        if type(v) is not kind or len(v) != 2:
            raise _Bad(where, f"= {_short(v)}: must be a pair")
        first(v[0], f"{where}[0]")
        second(v[1], f"{where}[1]")
    return check


def plain(v: Any, where: str) -> None:
    """An event record's value (landings, losses, repartitions...): None, bool, str, finite numbers, and lists or
    tables of those."""
    if v is None or isinstance(v, (bool, np.bool_, str)):
        return
    if isinstance(v, (list, tuple)):
        for k, x in enumerate(v):
            plain(x, f"{where}[{k}]")
        return
    if isinstance(v, dict):
        for k, x in v.items():
            text()(k, f"{where} key {k!r}")
            plain(x, f"{where}[{k!r}]")
        return
    if isinstance(v, np.ndarray):
        real(shape=(None,) * v.ndim)(v, where)
        return
    real()(v, where)


def _state_of(obj: Any) -> dict:
    get = getattr(type(obj), "__getstate__", None)
    state = obj.__getstate__() if get is not None and get is not object.__getstate__ else None
    return state if isinstance(state, dict) else dict(getattr(obj, "__dict__", {}))


def obj(cls: type, members: Rule) -> Rule:
    def check(v: Any, where: str) -> None:
        if type(v) is not cls:
            raise _Bad(where, f"is a {type(v).__qualname__}, expected a {cls.__qualname__}")
        members(_state_of(v), f"{where}.")
    return check


def plugins(role: str, classes: list[type], names: list[str]) -> Rule:
    """The agents' plug-in objects: exactly the classes the scenario's [controllers] name (deviation 88), each
    one's attributes plain values with finite numbers (its own ``__setstate__`` checked the rest on decoding)."""
    def member(v: Any, where: str) -> None:
        if isinstance(v, np.ndarray) and v.dtype.kind == "b":
            return
        if dataclass_like(v):
            member(_state_of(v), f"{where}.")
            return
        plain(v, where)

    def check(v: Any, where: str) -> None:
        if type(v) is not list or len(v) != len(classes):
            raise _Bad(where, f"holds {len(v) if isinstance(v, list) else _short(v)} {role} plug-ins, "
                              f"expected {len(classes)} (one per agent)")
        for i, (x, cls, name) in enumerate(zip(v, classes, names)):
            if type(x) is not cls:
                raise _Bad(f"{where}[{i}]", f"is a {type(x).__module__}:{type(x).__qualname__}, but the scenario's "
                                            f"{role} for agent {i} is {name!r} ({cls.__module__}:{cls.__qualname__}): "
                                            "refused")
            for k, y in _state_of(x).items():
                member(y, f"{where}[{i}].{k}")
    return check


def dataclass_like(v: Any) -> bool:
    return hasattr(v, "__dict__") and not isinstance(v, (type, np.ndarray, np.generic))


def _rng() -> Rule:
    return table({"bit_generator": text("PCG64"),
                  "state": table({"state": _big_int(128), "inc": _big_int(128)}),
                  "has_uint32": real(0, 1, integer=True), "uinteger": real(0, 2 ** 32 - 1, integer=True)})


def _big_int(bits: int) -> Rule:
    def check(v: Any, where: str) -> None:
        if type(v) is not int or not 0 <= v < 2 ** bits:
            raise _Bad(where, f"= {_short(v)}: must be an integer in [0, 2^{bits})")
    return check


@dataclass(frozen=True)
class Layout:
    """What the shapes and bounds of a simulation's state follow (from the simulation it is restored into)."""

    n_agents: int
    n_domain: int
    n_blocks: int
    decay: bool
    hybrid: bool
    lo: tuple  # a box the positions lie in: the domain's bounding box, widened by its diagonal
    hi: tuple
    local: list  # (class, name) of each agent's local law
    trackers: list  # (class, name) of each agent's tracker (empty: local protocol)
    disturbance_streams: tuple


def layout_of(sim) -> Layout:
    grid = sim.grid
    lo = np.asarray(grid.origin, dtype=np.float64)
    hi = lo + np.asarray(grid.shape) * np.asarray(grid.spacing)
    pad = float(np.linalg.norm(hi - lo))
    return Layout(sim.scenario.n_agents, int(grid.n_domain), int(sim.field.layout.n_blocks)
                  if hasattr(sim.field, "layout") else -1, bool(sim.decay), sim.protocol is not None,
                  tuple(lo - pad), tuple(hi + pad),
                  [(type(x), n) for x, n in zip(sim.local_laws, sim._law_names)],
                  [(type(x), n) for x, n in zip(sim.trackers, sim._tracker_names)], tuple(sim._dist_rng))


def agent_positions(lay: Layout) -> Rule:
    """The rule of the team's (N, 3) positions: finite, within the domain's box widened by its diagonal."""
    pos = real(shape=(lay.n_agents, 3))
    lo, hi = np.asarray(lay.lo), np.asarray(lay.hi)

    def position(v: Any, where: str) -> None:
        pos(v, where)
        outside = np.any((v < lo) | (v > hi), axis=-1)
        if outside.any():
            i = int(np.argmax(outside))
            raise _Bad(where, f"holds {_short(v[i])} (agent {i}): must lie within {lo.round(3).tolist()} .. "
                              f"{hi.round(3).tolist()} m (the domain's bounding box, widened by its diagonal)")
    return position


def state_schema(lay: Layout) -> Rule:
    """The rule tree of a simulation's state (:func:`taichi_cov.step.run_state.state_dict`)."""
    from ..model.modes import Mode

    n = lay.n_agents
    modes = tuple(int(m) for m in Mode)
    t = real(0.0)  # a time, a duration or a non-negative quantity [s, ...]
    count = real(0, integer=True)
    lo, hi = np.asarray(lay.lo), np.asarray(lay.hi)
    position = agent_positions(lay)

    def positions(shape: tuple) -> Rule:
        base = real(shape=shape)

        def check(v: Any, where: str) -> None:
            base(v, where)
            if v.size and np.any((v.reshape(-1, 3) < lo) | (v.reshape(-1, 3) > hi)):
                raise _Bad(where, f"holds a point outside {lo.round(3).tolist()} .. {hi.round(3).tolist()} m")
        return check

    volts = real(0.0, shape=(n,), nan=not lay.hybrid)  # NaN: no battery (the local protocol)
    agents = table({
        "position": position, "yaw": real(shape=(n,)), "pitch": real(shape=(n,)), "roll": real(shape=(n,)),
        "mode": real(integer=True, shape=(n,), values=modes), "airborne": boolean((n,)),
        "voltage": volts, "shell": real(-1.0, shape=(n, 2), inf=True), "energy": real(shape=(n,)),
        "target": positions((n, 3)), "target_yaw": real(shape=(n,)), "cube": real(-1, integer=True, shape=(n,)),
        "subwaypoints": positions((n, None, 3)), "has_subwaypoints": boolean((n,)),
        "wp_index": real(0, integer=True, shape=(n,)), "yaw_swept": real(shape=(n,)),
        "gamma_acc": real(0.0, shape=(n,)), "last_speed": real(0.0, shape=(n,)),
        "mode_time": real(0.0, shape=(n, len(modes))), "stranded": boolean((n,)),
        "t_deploy": real(shape=(n,), nan=True), "lifespan": real(0.0, shape=(n,), nan=True),
        "next_sortie": real(0, integer=True, shape=(n,)), "lost": boolean((n,)), "gust": real(shape=(n, 3)),
        "sensor_off_until": real(shape=(n,), inf=True)})
    events = sequence(plain)
    team = table({
        "outer_agent": real(-1, n - 1, integer=True), "lone_override": count,
        "watchdog_since": optional(t), "watchdog_last_t": real(inf=True), "watchdog_replans": count,
        "plans": count, "plan_seconds": t})
    field = table({"coords": real(integer=True, shape=(lay.n_blocks if lay.n_blocks >= 0 else None, 3)),
                   "q": real(0.0, shape=(lay.n_domain,)), "now": t,
                   **({"updated": real(0.0, shape=(lay.n_domain,))} if lay.decay else {})})
    members = {
        "time": t, "steps": count, "E": t, "covered": real(0, lay.n_domain, integer=True),
        "sensed": real(0, lay.n_domain, integer=True), "min_pair_distance": real(0.0, inf=True),
        "collisions": count, "_in_collision": boolean((n, n)), "safety_interventions": count,
        "footprint_voxels": count, "_next_log": t,
        "_time_to": mapping(text(), mapping(text(), optional(t))),
        "wall_seconds": t, "kernel_seconds": t,
        "local_laws": plugins("local", [c for c, _ in lay.local], [m for _, m in lay.local]),
        "trackers": plugins("tracker", [c for c, _ in lay.trackers], [m for _, m in lay.trackers]),
        "controller_time": mapping(text("local", "tracker"), pair(t, count, kind=list)),
        "_next_snapshot": t,
        "grown": grown_rule(logged_rules(lay)), "open_deployments": events,
        "log": table({"bytes": count, "chunks": count, "sha256": hex_digest,
                      "counts": grown_rule(logged_rules(lay))}),
        "agents": agents, "team": team, "field": field, "rng": _rng(),
        "disturbance_rng": table({k: _rng() for k in lay.disturbance_streams}),
    }
    if lay.decay:
        members["persistent"] = table({"full_passes": count, "full_pass_seconds": t, "q_mean": t,
                                       "age": sequence(real(), length=3)})
    return table(members)


def hex_digest(v: Any, where: str) -> None:
    if not isinstance(v, str) or len(v) != 64 or any(c not in "0123456789abcdef" for c in v):
        raise _Bad(where, f"= {_short(v)}: must be a SHA-256 (64 hex digits)")


def _rule_for(rules: dict[str, Rule], name: Any) -> Rule | None:
    if not isinstance(name, str):
        return None
    if name.startswith("series.extra.") and len(name) > len("series.extra."):
        return rules["series.extra."]
    return rules.get(name) if name != "series.extra." else None


def grown_rule(rules: dict[str, Rule]) -> Rule:
    """A table of record counts by growing list (the state's ``grown``, the log mark's ``counts``)."""
    count = real(0, integer=True)

    def check(v: Any, where: str) -> None:
        if not isinstance(v, dict):
            raise _Bad(where, f"= {_short(v)}: must be a table")
        for k, x in v.items():
            if _rule_for(rules, k) is None:
                raise _Bad(f"{where}[{k!r}]", "is not a growing list of the state (no rule for it): refused")
            count(x, f"{where}[{k!r}]")
    return check


def logged_rules(lay: Layout) -> dict[str, Rule]:
    """The rule of each record of the lists that only grow (deviation 100: in the checkpoint's log), by list name
    (:func:`taichi_cov.step.run_state.growing`); ``series.extra.`` stands for every ``series.extra.<column>``."""
    from ..model.modes import Mode

    n = lay.n_agents
    modes = tuple(int(m) for m in Mode)
    t = real(0.0)
    position = agent_positions(lay)

    out: dict[str, Rule] = {
        "series.t": t, "series.E": t, "series.covered_fraction": real(0.0, 1.0),
        "series.error_reduction": real(hi=1.0), "series.sensed_fraction": real(0.0, 1.0, nan=True),
        "series.extra.": real(nan=True), "series.pos": position, "series.yaw": real(shape=(n,)),
        "series.mode": real(integer=True, shape=(n,), values=modes),
        "series.voltage": real(0.0, shape=(n,), nan=not lay.hybrid),
        "snapshots": pair(t, real(0.0, shape=(None, None))),
    }
    out.update({f"team.{k}": plain for k in ("landings", "strandings", "losses", "deployments")})
    out.update({f"disturbance_log.{k}": plain for k in ("dropouts", "losses", "repartitions")})
    return out


def check_logged(lists: Any, grown: dict, source: str, lay: Layout) -> None:
    """Refuse (CheckpointError naming ``source``, the log, and the record) a decoded log whose lists break their
    rules (:func:`logged_rules`) or whose record counts are not the checkpoint's ``grown``."""
    rules = logged_rules(lay)
    try:
        for name, items in lists.items():
            rule = _rule_for(rules, name)
            if rule is None:
                raise _Bad(f"[{name!r}]", "is not a growing list of the state (no rule for it): refused")
            if type(items) is not list:
                raise _Bad(f"[{name!r}]", "must be a list")
            for k, x in enumerate(items):
                rule(x, f"[{name!r}][{k}]")
        for name in set(lists) | set(grown):
            if len(lists.get(name, [])) != grown.get(name, 0):
                raise _Bad(f"[{name!r}]", f"holds {len(lists.get(name, []))} records, its checkpoint's state "
                                          f"{grown.get(name, 0)}: refused")
    except _Bad as bad:
        raise CheckpointError(f"{source}: refused: log{bad.where} {bad.what}") from None


def check_state(state: Any, source: str, lay: Layout) -> None:
    """Refuse (CheckpointError naming ``source`` and the entry) a decoded state that breaks :func:`state_schema`."""
    try:
        state_schema(lay)(state, "")
    except _Bad as bad:
        raise CheckpointError(f"{source}: refused: state{bad.where} {bad.what}") from None


__all__ = ["Layout", "check_logged", "check_state", "layout_of", "logged_rules", "state_schema"]
