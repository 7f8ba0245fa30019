"""Test-only taichi-cov controller plug-ins, registered under the entry-point group ``taichi_cov.controllers``.

* ``test_spin`` (role "local", :class:`~taichi_cov_testplugin.spin.SpinLaw`): hovers in place and turns at a
  constant yaw rate — a valid, trivially recognisable local-coverage law.
* ``test_broken``: its module raises ImportError on import (the loader must name the plug-in).
* ``test_badshape`` (role "local"): returns a 3-vector instead of (u, v, w, s) (the core must reject it).

Importing this package imports none of them, so the broken one only fails when it is looked up.
"""

__version__ = "0.1.0"
