"""Issue 31 item 8 (deviation 94): every error class of taichi_cov crosses a process boundary intact.

A study's worker sends its exception to the command by pickle; an error whose ``__init__`` takes several
arguments did not come back (``ScenarioError.__init__() missing 3 required positional arguments``), so the
command lost the real message. Every TaichiCovError subclass in the package (found by walking the class tree
after importing every module, so a new one cannot be missed) must survive a pickle round trip.
"""
from __future__ import annotations

import importlib
import inspect
import pickle
import pkgutil

import pytest

import taichi_cov
from taichi_cov.errors import PluginFailure, ScenarioError, TaichiCovError
from taichi_cov.studies.runner import portable, run_all


def _import_everything() -> None:
    for mod in pkgutil.walk_packages(taichi_cov.__path__, "taichi_cov."):
        if mod.name.endswith(".__main__"):  # runs the command line
            continue
        try:
            importlib.import_module(mod.name)
        except ImportError:  # an optional extra (Ray, torch) not installed: its module defines no error here
            pass


def _subclasses(cls: type) -> list[type]:
    out = []
    for sub in cls.__subclasses__():
        out += [sub, *_subclasses(sub)]
    return out


_import_everything()
ERRORS = sorted({c for c in [TaichiCovError, *_subclasses(TaichiCovError)] if c.__module__.startswith("taichi_cov")},
                key=lambda c: f"{c.__module__}.{c.__qualname__}")

SAMPLES = {"source": "study.toml", "field": "radius", "value": 80.0, "allowed": "must be <= 40 m",
           "message": "controller 'x' raised", "plugin": "x", "role": "local", "agents": (0, 3),
           "name": "x", "problems": ["p1", "p2"], "hung": True}


def _instance(cls: type) -> BaseException:
    params = [p for p in inspect.signature(cls.__init__).parameters.values() if p.name != "self"
              and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if not params or params[0].kind is inspect.Parameter.VAR_POSITIONAL:
        return cls("a one-line message")
    return cls(*[SAMPLES.get(p.name, f"<{p.name}>") for p in params if p.default is inspect.Parameter.empty])


def test_the_walk_finds_the_errors_of_every_room():
    names = {c.__name__ for c in ERRORS}
    assert {"ScenarioError", "PluginFailure", "PluginTimeout", "PluginCheckError", "CheckpointError",
            "MemoryLimitError", "TraceFileError", "ResultsFolderError"} <= names


@pytest.mark.parametrize("cls", ERRORS, ids=lambda c: c.__qualname__)
def test_every_taichi_cov_error_survives_a_pickle_round_trip(cls):
    exc = _instance(cls)
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is cls and str(back) == str(exc) and back.args == exc.args
    assert vars(back) == vars(exc)


def _raise_scenario_error(k: int) -> None:
    raise ScenarioError("study.toml", "radius", 80.0, f"point {k}: exceeds the bound")


def _raise_plugin_failure() -> None:
    raise PluginFailure("controller 'x' (local law of agent 2) raised RuntimeError: boom", "x", "local", (2,))


class _Stubborn(Exception):
    def __init__(self, a, b):
        super().__init__(f"{a} and {b}")


def _raise_stubborn() -> None:
    raise _Stubborn(1, 2)


def test_a_worker_s_scenario_error_reaches_the_command_with_its_message_and_fields():
    with pytest.raises(ScenarioError) as info:
        run_all(_raise_scenario_error, [(3,)], "local")
    assert str(info.value) == "study.toml: radius = 80.0: point 3: exceeds the bound"
    assert (info.value.field, info.value.value) == ("radius", 80.0)


def test_a_worker_s_plugin_failure_keeps_its_plugin_role_and_agents():
    with pytest.raises(PluginFailure) as info:
        run_all(_raise_plugin_failure, [()], "local")
    assert (info.value.plugin, info.value.role, info.value.agents) == ("x", "local", (2,))


def test_an_exception_that_does_not_unpickle_still_comes_back_with_its_type_and_message():
    assert isinstance(portable(_Stubborn(1, 2)), RuntimeError)
    with pytest.raises(RuntimeError, match="_Stubborn: 1 and 2"):
        run_all(_raise_stubborn, [()], "local")
