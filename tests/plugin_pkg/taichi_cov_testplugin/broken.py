"""``test_broken``: a plug-in whose module fails to import (taichi-cov must report it by name)."""

raise ImportError("taichi_cov_testplugin.broken is deliberately broken (test plug-in)")


class BrokenLaw:  # pragma: no cover - never reached
    role = "local"
