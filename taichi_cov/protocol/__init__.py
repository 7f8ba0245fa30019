"""The paper's protocol (§3, Appendix 6.1): what every agent does next, as functions of the team's state.

- :mod:`.automaton`: the modes' twelve guards; :mod:`.hybrid`: the hybrid protocol over the team (guards,
  mode entries, planning, take-offs and landings); :mod:`.state`: the team's state arrays;
- :mod:`.battery` (voltage curves, power-critical levels), :mod:`.deployment` (the take-off schedule),
  :mod:`.partition` (shell radii), :mod:`.planning` (per-cube sums for waypoints);
- :mod:`.persistent` (information decay's metrics), :mod:`.disturbances` (wind, sensor faults, losses).

May import: ``geometry``, :mod:`taichi_cov.model`, :mod:`taichi_cov.kernels`, :mod:`taichi_cov.errors`. Never
the scenario loader, the step, files or pictures: the protocol is given its parameters, it does not read them.
"""
