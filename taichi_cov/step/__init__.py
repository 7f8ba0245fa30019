"""The step: one simulation of one team and the loop that drives it to its end.

- :mod:`.simulation`: :class:`~.simulation.Simulation`, the state's owner and one step's order of stages;
- :mod:`.run_loop`, :mod:`.run_state`, :mod:`.run_summary`: the loop with its checkpoints, the state as one
  dict and back, the summary and logs;
- :mod:`.act_step` (motion, safety guard, collisions), :mod:`.disturbance_step`, :mod:`.teams` (the step
  of a list of teams: the one step path), :mod:`.plugin_calls` (calling plug-ins with time limits);
- :mod:`.arch` (the Taichi backend's choice) and :mod:`.progress` (the progress bar).

May import every room below it: model, kernels, protocol, scenario, domain, control, files and pictures;
never studies, rl or the CLI (they drive steps; a step does not know them).
"""
