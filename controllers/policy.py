"""A learned local-coverage law: an MLP over the normalised integrals, evaluated in NumPy (no torch).

``local = "policy"`` flies the trained default shipped with the package (examples/train_policy.py made
it; docs/learned.md shows how it compares with the gradient law); ``[settings.policy] path = "my.npz"``
(absolute, or relative to the working directory) flies another one. The file is validated at load
(:func:`taichi_cov.model.learned.load_policy`): a bad one is refused naming the file and the field.
"""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from taichi_cov.control import LocalView, LocalViews, SettingsError
from taichi_cov.model.learned import PolicyFileError, integral_features, load_policy
from taichi_cov.scenario import AgentSpec

#: the trained default (package data)
DEFAULT_PATH = Path(str(files("controllers") / "policy_default.npz"))


class PolicyLaw:
    """u, v, w, s = MLP(integral features) · (U_max, U_max, U_max, yaw-rate max); the core saturates and guards."""

    role = "local"

    def __init__(self, spec: AgentSpec, settings: Mapping[str, Any] | None = None) -> None:
        settings = dict(settings or {})
        unknown = sorted(set(settings) - {"path"})
        if unknown:
            raise SettingsError(f"unknown key(s) {', '.join(unknown)} (allowed: path)")
        path = settings.get("path", DEFAULT_PATH)
        if not isinstance(path, (str, Path)) or not str(path):
            raise SettingsError(f"path = {path!r}: expected the path of a policy .npz")
        try:
            self.net = load_policy(Path(path).expanduser())
        except PolicyFileError as exc:
            raise SettingsError(str(exc)) from None
        self.scale = np.array([spec.u_max, spec.u_max, spec.u_max, spec.yaw_rate_max], dtype=np.float64)
        self.sensor = (spec.sensing_range, spec.half_angle, spec.mu)

    def command(self, view: LocalView) -> np.ndarray:
        return self.command_batch(LocalViews.of([view]))[0]

    def command_batch(self, views: LocalViews) -> np.ndarray:
        """(M, 4) commands for M agents of the same spec and file at once."""
        v = LocalViews.of(views)
        x = integral_features(v.a, v.e_hat, v.e_hat_aug, *self.sensor)
        return self.net(x) * self.scale
