"""``test_badshape``: imports fine but returns a malformed command (3 numbers instead of 4)."""
from __future__ import annotations

import numpy as np


class BadShapeLaw:
    """Role "local"; ``command`` returns shape (3,), which the core must reject naming the plug-in."""

    role = "local"

    def __init__(self, spec=None) -> None:
        pass

    def command(self, view) -> np.ndarray:
        return np.zeros(3)
