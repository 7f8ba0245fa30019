"""A learned local-coverage law: an MLP over the normalised integrals, evaluated in NumPy (no torch).

``local = "policy"`` flies the trained default shipped with the package (examples/train_policy.py made
it; docs/learned.md shows how it compares with the gradient law); ``[settings.policy] path = "my.npz"``
(absolute, or relative to the scenario file's folder) flies another one. The file is validated at load
(:func:`taichi_cov.model.learned.load_policy`): a bad one is refused naming the file and the field. It is one
of the scenario's named files (:meth:`PolicyLaw.files`), so its SHA-256 is in the scenario digest and a file
replaced between run and resume is refused, named; a checkpoint holds the law's weights as plain arrays and
rebuilds it through the same validation (docs/deviations.md, 86).
"""
from __future__ import annotations

from importlib.resources import files
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from taichi_cov.control import LocalView, LocalViews, SettingsError
from taichi_cov.model.learned import PolicyFileError, integral_features, load_policy, policy_from_arrays
from taichi_cov.scenario import AgentSpec

#: the trained default (package data)
DEFAULT_PATH = Path(str(files("controllers") / "policy_default.npz"))


class PolicyLaw:
    """u, v, w, s = MLP(integral features) · (U_max, U_max, U_max, yaw-rate max); the core saturates and guards."""

    role = "local"
    #: ``command_batch`` is a function of the views alone, row by row (one row-stable matrix product per layer):
    #: a batch of teams evaluates all their local agents in one call (docs/deviations.md 123)
    pure_batch = True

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

    @staticmethod
    def files(settings: Mapping[str, Any] | None) -> dict[str, Path]:
        """The files these settings name, by settings key (the scenario's named files: its digest covers them)."""
        path = dict(settings or {}).get("path", DEFAULT_PATH)
        return {"path": Path(path).expanduser()} if isinstance(path, (str, Path)) and str(path) else {}

    # a checkpoint holds the weights as plain arrays (deviation 86); the rebuilt law passes load_policy's checks
    _STATE = ("net", "source", "digest", "scale", "sensor")

    def __getstate__(self) -> dict:
        return {"net": self.net.arrays(), "source": self.net.source, "digest": self.net.digest,
                "scale": self.scale, "sensor": self.sensor}

    def __setstate__(self, state: dict) -> None:
        if not isinstance(state, dict) or set(state) != set(self._STATE):
            raise SettingsError(f"policy: the law's state holds {sorted(map(str, state))}, expected "
                                f"{sorted(self._STATE)}" if isinstance(state, dict) else "policy: state is not a table")
        if not isinstance(state["source"], str) or not isinstance(state["digest"], str):
            raise SettingsError("policy: the law's source and digest must be strings")
        try:
            net = policy_from_arrays(state["net"], state["source"], state["digest"])
        except PolicyFileError as exc:
            raise SettingsError(str(exc)) from None
        scale = np.asarray(state["scale"])
        if scale.shape != (4,) or scale.dtype != np.float64 or not (np.isfinite(scale).all() and (scale > 0).all()):
            raise SettingsError("policy: the law's scale must be 4 finite float64 values > 0 (U_max ×3, yaw-rate max)")
        sensor = state["sensor"]
        if not (isinstance(sensor, tuple) and len(sensor) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in sensor)
                and all(np.isfinite(x) and x > 0 for x in sensor)):
            raise SettingsError("policy: the law's sensor must be (sensing range, half-angle, mu), finite floats > 0")
        self.net, self.scale, self.sensor = net, scale, sensor

    def command(self, view: LocalView) -> np.ndarray:
        return self.command_batch(LocalViews.of([view]))[0]

    def command_batch(self, views: LocalViews) -> np.ndarray:
        """(M, 4) commands for M agents of the same spec and file at once (of one team or of several: the
        MLP's rows are independent, bitwise)."""
        v = LocalViews.of(views)
        x = integral_features(v.a, v.e_hat, v.e_hat_aug, *self.sensor)
        return self.net(x) * self.scale
