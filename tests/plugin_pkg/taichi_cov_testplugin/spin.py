"""``test_spin``: zero linear velocity and a constant yaw rate (role "local")."""
from __future__ import annotations

import numpy as np

#: commanded yaw rate [rad/s], clipped to the agent's yaw_rate_max
SPIN_RATE = 0.3


class SpinLaw:
    """Body-frame command (0, 0, 0, min(SPIN_RATE, yaw_rate_max)) whatever the view."""

    role = "local"

    def __init__(self, spec=None) -> None:
        limit = getattr(spec, "yaw_rate_max", SPIN_RATE)
        self.rate = float(min(SPIN_RATE, limit))

    def command(self, view) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, self.rate])
