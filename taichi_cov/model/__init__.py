"""The paper's plain math, in NumPy: no Taichi, no files, no state.

- :mod:`.reference`: the sensing model and the coverage equations (eq. 1–21) as a small, readable reference
  that the kernels are tested against;
- :mod:`.kinematics`: frames, rotations and the body-frame integrals (eq. 16–21);
- :mod:`.bounds`: the paper's bounds (team size, κ, the persistent-coverage bound);
- :mod:`.waypoints`: waypoint choice, arrival yaws, transfer yaws (eq. 46–51);
- :mod:`.learned`: the learned local law's MLP and its features;
- :mod:`.modes`: the automaton's modes and edge names as data.

May import: ``geometry`` and :mod:`taichi_cov.errors`, nothing else of the package.
"""
