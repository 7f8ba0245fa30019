"""User-facing errors: one clear message naming where, what and the allowed range; each survives a pickle round
trip (a study's worker sends it to the command: deviation 94). And how a KeyboardInterrupt is told from the
user's Ctrl-C (counted SIGINTs: deviation 95)."""
from __future__ import annotations

import signal


class TaichiCovError(Exception):
    """Base class of errors caused by user input; the CLI prints them without a traceback."""


class ScenarioError(TaichiCovError, ValueError):
    """An invalid scenario value: names the source file, the field, the value and what is allowed."""

    def __init__(self, source: str, field: str, value: object, allowed: str) -> None:
        self.source, self.field, self.value, self.allowed = source, field, value, allowed
        super().__init__(f"{source}: {field} = {value!r}: {allowed}")

    def __reduce__(self):  # deviation 94: crosses a process boundary (a study's worker) intact
        return type(self), (self.source, self.field, self.value, self.allowed), self.__dict__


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
    """A controller plug-in's constructor raised (anything: ``SystemExit``, ``KeyboardInterrupt`` and other
    BaseExceptions too, but the user's Ctrl-C); a plug-in failure (the CLI's exit 1), not a user's input error."""


class PluginFailure(PluginError):
    """A controller plug-in raised (``SystemExit`` and its own ``KeyboardInterrupt`` included) while computing a command, or overran
    ``[controllers] call_time_limit``; names the plug-in, its role and the agents, the original chained."""

    def __init__(self, message: str, plugin: str, role: str, agents: tuple[int, ...]) -> None:
        self.plugin, self.role, self.agents = plugin, role, agents
        super().__init__(message)

    def __reduce__(self):  # deviation 94: crosses a process boundary (a study's worker) intact
        return type(self), (self.args[0], self.plugin, self.role, self.agents), self.__dict__


class PluginTimeout(PluginFailure):
    """A controller plug-in call ran longer than ``[controllers] call_time_limit``."""


# deviation 95: the user's Ctrl-C or a KeyboardInterrupt some code raised? Every SIGINT handler taichi-cov
# installs counts the signals it receives, so a KeyboardInterrupt caught around a plug-in's call with no
# SIGINT counted since the call began was raised by the plug-in itself: its failure, not the user's.
_sigint = {"count": 0}


def counts_sigint(handler):
    """``handler`` (a SIGINT handler) that first counts the signal, for :func:`interrupt_is_users`."""
    def counting(signum, frame):
        _sigint["count"] += 1
        return handler(signum, frame)

    counting.counts_sigint = True
    return counting


def sigints() -> int:
    """How many SIGINTs the counting handlers have received in this process."""
    return _sigint["count"]


def interrupt_is_users(since: int) -> bool:
    """Whether a KeyboardInterrupt caught now may be the user's Ctrl-C: a SIGINT was counted since ``since``
    (:func:`sigints` when the call began), or SIGINT's handler is not a counting one (then no one can tell,
    and it is taken for the user's). Under ``SIG_IGN`` (a study's worker) no Ctrl-C raises anything."""
    if _sigint["count"] > since:
        return True
    try:
        handler = signal.getsignal(signal.SIGINT)
    except (ValueError, AttributeError):  # pragma: no cover - no signals here
        return True
    return not (handler is signal.SIG_IGN or getattr(handler, "counts_sigint", False))
