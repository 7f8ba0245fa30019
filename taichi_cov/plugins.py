"""Finding controllers by name through ``importlib.metadata`` entry points.

Built-in control laws are registered exactly like third-party ones, under the group
``taichi_cov.controllers`` in a package's ``pyproject.toml``::

    [project.entry-points."taichi_cov.controllers"]
    my_law = "my_package.module:MyLaw"

The object must have a ``role`` attribute ("local" or "tracker"). Entry points are read at
lookup time, so installing a plug-in needs no change here.
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import entry_points

from .errors import PluginError

GROUP = "taichi_cov.controllers"
ROLES = ("local", "tracker")


@dataclass(frozen=True)
class PluginInfo:
    name: str
    target: str  # "module:Attr"
    package: str
    role: str | None = None


def _eps():
    return {ep.name: ep for ep in entry_points(group=GROUP)}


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


def find(name: str, role: str):
    """The controller class registered as ``name``; it must fill ``role``."""
    eps = _eps()
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none installed"
        raise PluginError(f"controller {name!r} is not installed (entry-point group {GROUP}; known: {known})")
    try:
        obj = eps[name].load()
    except Exception as exc:  # noqa: BLE001
        raise PluginError(f"controller {name!r} ({eps[name].value}) failed to import: "
                          f"{type(exc).__name__}: {exc}") from exc
    got = getattr(obj, "role", None)
    if got != role:
        raise PluginError(f"controller {name!r} has role {got!r}, but it was selected for role {role!r}")
    return obj


def build(name: str, role: str, spec, settings: dict | None = None, source: str = "<scenario>"):
    """An instance of controller ``name`` for one agent, given the scenario's ``[settings.<name>]`` table."""
    from .errors import ScenarioError

    cls = find(name, role)
    table = (settings or {}).get(name)
    try:
        return cls(spec, table) if table is not None else cls(spec)
    except (ValueError, TypeError, KeyError, OverflowError, MemoryError) as exc:
        raise ScenarioError(source, f"settings.{name}", table, f"rejected by plug-in {name!r}: "
                            f"{exc or type(exc).__name__}") from None
