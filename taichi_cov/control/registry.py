"""Finding and constructing controllers by name through ``importlib.metadata`` entry points.

Built-in control laws are registered exactly like third-party ones, under the group
``taichi_cov.controllers`` in a package's ``pyproject.toml``::

    [project.entry-points."taichi_cov.controllers"]
    my_law = "my_package.module:MyLaw"

The object must have a ``role`` attribute ("local" or "tracker"). Entry points are read at
lookup time, so installing a plug-in needs no change here.

Construction (the contract the Protocols in :mod:`taichi_cov.control` state): one instance per
agent, ``cls(spec)`` when the scenario has no ``[settings.<name>]`` table and ``cls(spec, settings)``
(the table as a dict) when it has one. A plug-in rejects its settings by raising
:class:`~taichi_cov.errors.SettingsError` (reported as a scenario error on ``settings.<name>``);
anything else its constructor raises, ``SystemExit``, ``KeyboardInterrupt`` and other BaseExceptions
included (the user's Ctrl-C excepted: deviation 95), is reported as that plug-in's failure (a :class:`~taichi_cov.errors.PluginBuildError`
naming it, the original exception chained: ``--debug`` shows its traceback; the CLI exits 1).
"""
from __future__ import annotations

import contextlib
import difflib
import inspect
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Mapping

from ..errors import PluginBuildError, PluginError, ScenarioError, SettingsError, interrupt_is_users, sigints

GROUP = "taichi_cov.controllers"
ROLES = ("local", "tracker")


@dataclass(frozen=True)
class PluginInfo:
    name: str
    target: str  # "module:Attr"
    package: str
    role: str | None = None


#: the entry points while :func:`one_lookup` holds them (None: read at every lookup, as the module says)
_held: dict | None = None


def _eps():
    if _held is not None:
        return _held
    return {ep.name: ep for ep in entry_points(group=GROUP)}


@contextlib.contextmanager
def one_lookup():
    """Read the entry points once for every lookup inside (deviation 103: a batch builds B simulations of one
    scenario, 12 lookups each, ~40 ms apiece); outside, every lookup reads them again."""
    global _held
    outer = _held
    if outer is None:
        _held = {ep.name: ep for ep in entry_points(group=GROUP)}
    try:
        yield
    finally:
        _held = outer


def available(load: bool = True) -> list[PluginInfo]:
    """Installed controllers; with ``load`` the role is read from each (a broken one says so)."""
    out = []
    for name, ep in sorted(_eps().items()):
        pkg = ep.dist.name if ep.dist is not None else "?"
        role = None
        if load:
            try:
                role = getattr(ep.load(), "role", "?")
            except Exception as exc:  # noqa: BLE001 - report, don't hide
                role = f"broken: {type(exc).__name__}: {exc}"
        out.append(PluginInfo(name, ep.value, pkg, role))
    return out


def load(name: str):
    """The object registered as ``name`` (any role), or a PluginError naming it."""
    eps = _eps()
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none installed"
        near = difflib.get_close_matches(str(name), sorted(eps), n=1)
        hint = f"did you mean {near[0]!r}? " if near else ""
        raise PluginError(f"controller {name!r} is not installed ({hint}entry-point group {GROUP}; known: {known})")
    try:
        return eps[name].load()
    except Exception as exc:  # noqa: BLE001
        raise PluginError(f"controller {name!r} ({eps[name].value}) failed to import: "
                          f"{type(exc).__name__}: {exc}") from exc


def find(name: str, role: str):
    """The controller class registered as ``name``; it must fill ``role``."""
    obj = load(name)
    got = getattr(obj, "role", None)
    if got != role:
        raise PluginError(f"controller {name!r} has role {got!r}, but it was selected for role {role!r}")
    return obj


def require(name: str, role: str, source: str, field: str) -> None:
    """A scenario's controller ``name`` at ``field`` (``controllers.local``, ``agents[3].tracker``) is installed
    and fills ``role``, else a ScenarioError naming the file and the field; one that is installed but does
    not import stays the plug-in's PluginError."""
    eps = _eps()
    if name not in eps:
        try:
            load(name)
        except PluginError as exc:
            raise ScenarioError(source, field, name, str(exc)) from None
    got = getattr(load(name), "role", None)
    if got != role:
        raise ScenarioError(source, field, name, f"controller {name!r} has role {got!r}; {field} takes a {role} "
                            "law (`taichi-cov controllers` lists each law's role)")


def construct(cls, name: str, spec, table: Mapping[str, Any] | None = None, source: str = "<scenario>"):
    """``cls(spec)`` or ``cls(spec, table)`` as the contract says, with its errors reported as above."""
    args = (spec,) if table is None else (spec, table)
    try:
        sig = inspect.signature(cls)
    except (TypeError, ValueError):  # no introspectable signature: let the call decide
        sig = None
    if sig is not None:
        try:
            sig.bind(*args)
        except TypeError as exc:
            if table is not None:
                raise ScenarioError(source, f"settings.{name}", table,
                                    f"controller {name!r} takes no settings (its constructor is "
                                    f"{getattr(cls, '__name__', cls)}{sig})") from None
            raise PluginError(f"controller {name!r}: its constructor {getattr(cls, '__name__', cls)}{sig} cannot "
                              f"be called as (spec): {exc}") from None
    since = sigints()
    try:
        return cls(*args)
    except SettingsError as exc:
        raise ScenarioError(source, f"settings.{name}", table, f"rejected by plug-in {name!r}: {exc}") from None
    except KeyboardInterrupt as exc:
        if interrupt_is_users(since):  # the user's Ctrl-C; one the plug-in raised is its failure (deviation 95)
            raise
        raise PluginBuildError(f"controller {name!r} failed to build: {type(exc).__name__}: {exc} "
                               "(an error in the plug-in's constructor; --debug shows its traceback)") from exc
    except BaseException as exc:  # noqa: BLE001 - the plug-in's own bug, SystemExit too: name it, chain it
        raise PluginBuildError(f"controller {name!r} failed to build: {type(exc).__name__}: {exc} "
                               "(an error in the plug-in's constructor; --debug shows its traceback)") from exc


def build(name: str, role: str, spec, settings: dict | None = None, source: str = "<scenario>"):
    """An instance of controller ``name`` for one agent, given the scenario's ``[settings.<name>]`` table."""
    cls = find(name, role)
    return construct(cls, name, spec, (settings or {}).get(name), source)
