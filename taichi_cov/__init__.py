"""taichi-cov: complete 3-D dynamic coverage by energy-constrained multi-UAV sensor networks."""
from .scenario import Scenario, load_scenario

__version__ = "0.1.0"
__all__ = ["Scenario", "Simulation", "check_controller", "load_scenario", "__version__"]


def __getattr__(name: str):
    # Simulation pulls in Taichi; import it (and the plug-in checker) lazily so `import taichi_cov` stays light.
    if name == "Simulation":
        from .simulation import Simulation

        return Simulation
    if name == "check_controller":
        from .checker import check_controller

        return check_controller
    raise AttributeError(name)
