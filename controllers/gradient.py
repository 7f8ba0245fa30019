"""The paper's local-coverage law (eq. 23, on the augmented map: eq. 26 and 39)."""
from __future__ import annotations

import numpy as np

from taichi_cov.control import GRADIENT_COLUMNS, LinearLocalLaw, LocalView, LocalViews
from taichi_cov.scenario import AgentSpec


class GradientLaw:
    """u = k_u a_i1, v = k_v a_i2, w = k_w a_i3, s = k_s a_i5 on Q̂_i (eq. 39a–d)."""

    role = "local"

    def __init__(self, spec: AgentSpec) -> None:
        self.gains = np.array([spec.k_u, spec.k_v, spec.k_w, spec.k_s], dtype=np.float64)

    def command(self, view: LocalView) -> np.ndarray:
        return self.gains * view.a[[1, 2, 3, 5]]

    def command_batch(self, views: LocalViews) -> np.ndarray:
        """(M, 4): :meth:`command` for M agents with these gains at once."""
        return self.gains * LocalViews.of(views).a[:, [1, 2, 3, 5]]

    def compiled_form(self) -> LinearLocalLaw | None:
        """This law as a fixed linear map of the a_i (eq. 39a–d), for the core to evaluate in its kernel; None
        once ``command`` or ``command_batch`` is not this class's own (replaced on the class or the instance:
        a subclass, a test's injected fault), whose calls the form must then not stand in for."""
        cls = type(self)
        own = (getattr(cls, "command", None), getattr(cls, "command_batch", None)) == _OWN
        if not own or {"command", "command_batch"} & vars(self).keys():
            return None
        return LinearLocalLaw(gains=tuple(self.gains.tolist()), a_columns=GRADIENT_COLUMNS)


#: the entry points the compiled form stands in for, as defined here
_OWN = (GradientLaw.command, GradientLaw.command_batch)
