"""Scenarios: what a run is given, read once and validated before any work starts.

- :mod:`.schema`: the frozen parameter dataclasses (:class:`Scenario`, :class:`AgentSpec`, ...), their allowed
  ranges and :func:`validate`;
- :mod:`.loading`: TOML files and built-in names, ``base =`` inheritance, named files, TOML out;
- :mod:`.sizing`: what a scenario's numbers imply (the persistent-coverage bound).

May import: errors, model, kernels' constants, protocol, domain, control's registry (the plug-in names a
scenario may give) and the files wing's archive guard (``files.npz_headers``); never the step, files
above the guard, pictures, studies or the CLI. Every later module trusts a loaded scenario.
"""
from .loading import (builtin_names, builtin_path, decay_rates, load_scenario, named_files, number, read_toml,
                      scenario_data, scenario_from_dict, to_toml, toml_dumps)
from .schema import (CALL_TIME_LIMIT_RANGE, MAX_MAGNITUDE, MAX_STEPS, AgentSpec, AutomatonSpec, BatterySpec,
                     DecayBox, DomainSpec, GlobalSpec, Scenario, check_team_bound, team_size_check,
                     validate)

__all__ = ["AgentSpec", "AutomatonSpec", "BatterySpec", "CALL_TIME_LIMIT_RANGE", "DecayBox", "DomainSpec",
           "GlobalSpec", "MAX_MAGNITUDE", "MAX_STEPS", "Scenario", "builtin_names", "builtin_path", "decay_rates",
           "load_scenario", "named_files", "number", "read_toml", "scenario_data", "scenario_from_dict",
           "check_team_bound", "team_size_check", "to_toml", "toml_dumps", "validate"]
