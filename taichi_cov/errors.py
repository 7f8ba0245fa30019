"""User-facing errors: one clear message naming where, what and the allowed range."""
from __future__ import annotations


class TaichiCovError(Exception):
    """Base class of errors caused by user input; the CLI prints them without a traceback."""


class ScenarioError(TaichiCovError, ValueError):
    """An invalid scenario value: names the source file, the field, the value and what is allowed."""

    def __init__(self, source: str, field: str, value: object, allowed: str) -> None:
        self.source, self.field, self.value, self.allowed = source, field, value, allowed
        super().__init__(f"{source}: {field} = {value!r}: {allowed}")


class PluginError(TaichiCovError):
    """A controller plug-in could not be found, imported, or returned a malformed command."""


class SimulationError(TaichiCovError):
    """The simulation hit a state it must not continue from (e.g. NaN in an agent's state)."""


class SettingsError(ValueError):
    """Raised by a plug-in's constructor to reject its ``[settings.<name>]`` table (the one deliberate refusal).

    The core reports it as a scenario error on ``settings.<name>``; any other exception from a
    plug-in's constructor is that plug-in's bug and is reported as a :class:`PluginError` naming it.
    """


class PluginBuildError(PluginError):
    """A controller plug-in's constructor raised (anything: ``SystemExit`` and other BaseExceptions too, but
    Ctrl-C); a plug-in failure (the CLI's exit 1), not a user's input error."""


class PluginFailure(PluginError):
    """A controller plug-in raised (``SystemExit`` included) while computing a command, or overran
    ``[controllers] call_time_limit``; names the plug-in, its role and the agents, the original chained."""

    def __init__(self, message: str, plugin: str, role: str, agents: tuple[int, ...]) -> None:
        self.plugin, self.role, self.agents = plugin, role, agents
        super().__init__(message)


class PluginTimeout(PluginFailure):
    """A controller plug-in call ran longer than ``[controllers] call_time_limit``."""
