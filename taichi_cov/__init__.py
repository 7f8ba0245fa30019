"""taichi-cov: complete 3-D dynamic coverage by energy-constrained multi-UAV sensor networks."""
import os

# Taichi prints a banner at import unless this is false; set before anything imports Taichi.
# `taichi-cov --verbose` (or ENABLE_TAICHI_HEADER_PRINT=1 in the environment) shows it.
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

from .scenario import Scenario, load_scenario  # noqa: E402

__version__ = "0.1.0"
__all__ = ["Scenario", "Simulation", "check_controller", "load_scenario", "__version__"]


def __getattr__(name: str):
    # Simulation pulls in Taichi; import it (and the plug-in checker) lazily so `import taichi_cov` stays light.
    if name == "Simulation":
        from .step.simulation import Simulation

        return Simulation
    if name == "check_controller":
        from .control.checker import check_controller

        return check_controller
    raise AttributeError(name)
