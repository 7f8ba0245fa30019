"""Learned local laws in plain NumPy: the normalised coverage integrals they see, and the MLP they are.

Pure math, no Taichi and no torch: the ``policy`` plug-in (controllers/policy.py) and the learning
environments (:mod:`taichi_cov.rl`) both use :func:`integral_features`, so a policy trained on the
environment's ``integrals`` observation flies unchanged as a local law. A policy file is an ``.npz``
of plain float arrays (never unpickled), checked by :func:`load_policy`.
"""
from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: the names of :func:`integral_features`' columns (docs/learned.md explains each)
FEATURES = ("log_e_hat", "log_e_hat_aug", "log_a0", "a1", "a2", "a3", "a4", "a5")
N_FEATURES = len(FEATURES)
N_ACTIONS = 4  #: (u, v, w, s) in [-1, 1], scaled by (U_max, U_max, U_max, yaw-rate max)
_RATIO_CLIP = 10.0


def footprint_volume(sensing_range: float, half_angle: float) -> float:
    """Volume of the sensing sector (a spherical cone of radius R and half-angle α) [m³]."""
    return 2.0 * math.pi / 3.0 * sensing_range ** 3 * (1.0 - math.cos(half_angle))


def integral_features(a: np.ndarray, e_hat: np.ndarray, e_hat_aug: np.ndarray, sensing_range: np.ndarray,
                      half_angle: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """(M, 8) normalised ê_i (eq. 12) and a_i0..a_i5 (eq. 16–21) of M agents: the input of a learned law.

    Magnitudes as log(1 + x/s) with s = μ V_footprint (μ² V_footprint for a_i0); the gradients
    a_i1..a_i3 as R a_ik / |ê_i^aug| and the angular a_i4, a_i5 as a_ik / |ê_i^aug| (dimensionless,
    clipped to ±10), so the features do not depend on C* or on the grid's spacing but through the
    deficit itself.
    """
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    m = len(a)
    R = np.broadcast_to(np.asarray(sensing_range, dtype=np.float64), (m,))
    alpha = np.broadcast_to(np.asarray(half_angle, dtype=np.float64), (m,))
    mu_ = np.broadcast_to(np.asarray(mu, dtype=np.float64), (m,))
    vol = 2.0 * np.pi / 3.0 * R ** 3 * (1.0 - np.cos(alpha))
    s = mu_ * vol
    e = np.abs(np.broadcast_to(np.asarray(e_hat, dtype=np.float64), (m,)))
    ea = np.abs(np.broadcast_to(np.asarray(e_hat_aug, dtype=np.float64), (m,)))
    den = ea + 1e-9 * s
    out = np.empty((m, N_FEATURES))
    out[:, 0] = np.log1p(e / s)
    out[:, 1] = np.log1p(ea / s)
    out[:, 2] = np.log1p(np.maximum(a[:, 0], 0.0) / (mu_ * s))
    out[:, 3:6] = np.clip(a[:, 1:4] * (R / den)[:, None], -_RATIO_CLIP, _RATIO_CLIP)
    out[:, 6:8] = np.clip(a[:, 4:6] / den[:, None], -_RATIO_CLIP, _RATIO_CLIP)
    return out


def row_stable_matmul(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``x @ w`` with each output summed as ((x_0 w_0 + x_1 w_1) + x_2 w_2) + … in element-wise NumPy operations
    (a product, then a sum: no FMA, no blocking, no reduction kernel): a row's result depends neither on the
    other rows nor on where the arrays lie in memory (deviation 123). BLAS's ``@`` does not promise the first (a
    gemv for one row, tiles and threads for many), and NumPy's ``einsum`` not the second (it sums a
    Fortran-ordered right operand in another order: a resumed run's commands moved in the last bit)."""
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    out = x[:, :1] * w[0]
    for k in range(1, w.shape[0]):
        out += x[:, k:k + 1] * w[k]
    return out


class PolicyFileError(ValueError):
    """A policy file that cannot be used: missing, unreadable, of the wrong shapes or non-finite."""


@dataclass(frozen=True, repr=False)
class MLPPolicy:
    """y = clip(W_L tanh(… tanh(W_0 x + b_0) …) + b_L, −1, 1): tanh hidden layers, a linear output clipped to
    the action box (SB3's PPO actor mean, deterministic).

    Each layer is one matrix product over all rows, summed in input order (:func:`row_stable_matmul`), so a
    row's output is bitwise the same alone or among the rows of many teams (docs/deviations.md 123)."""

    weights: tuple  # (in_k, out_k) float64 arrays
    biases: tuple  # (out_k,)
    source: str = "<memory>"
    digest: str = ""

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = np.atleast_2d(np.asarray(x, dtype=np.float64))
        last = len(self.weights) - 1
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = row_stable_matmul(h, w) + b
            if k < last:
                h = np.tanh(h)
        return np.clip(h, -1.0, 1.0)

    def __repr__(self) -> str:  # the simulation groups plug-ins by repr: equal files are one batch
        return f"MLPPolicy({self.source!r}, sha256={self.digest[:16]})"

    def arrays(self) -> dict[str, np.ndarray]:
        """The ``.npz`` fields: w0, b0, w1, b1, …"""
        out = {}
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            out[f"w{k}"], out[f"b{k}"] = np.asarray(w, dtype=np.float64), np.asarray(b, dtype=np.float64)
        return out


def save_policy(path: str | Path, weights, biases, **meta: np.ndarray) -> Path:
    """Write an MLP as an ``.npz`` (w0, b0, …; extra plain arrays as ``meta_<name>``), checked by reading it back."""
    path = Path(path)
    arrays = {}
    for k, (w, b) in enumerate(zip(weights, biases)):
        arrays[f"w{k}"], arrays[f"b{k}"] = np.asarray(w, dtype=np.float64), np.asarray(b, dtype=np.float64)
    for key, val in meta.items():
        arrays[f"meta_{key}"] = np.asarray(val)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    load_policy(tmp)
    tmp.replace(path)
    return path


#: most bytes of arrays a policy file may hold, from its members' headers before any is inflated
#: (docs/deviations.md 92): the shipped MLP takes a few kB; a million-weight one 8 MB
MAX_POLICY_BYTES = 64 * 2 ** 20


def load_policy(path: str | Path) -> MLPPolicy:
    """The MLP in ``path``, validated: layers w0/b0 … w{L-1}/b{L-1}, w0 with 8 rows (:data:`FEATURES`), the
    last layer with 4 columns, consecutive shapes, finite floats; object arrays are refused (no unpickling)."""
    from ..files.guards import FileGuardError, read_bytes, regular_file
    from ..files.npz_headers import NpzHeaderError, member_headers

    path = Path(path)
    try:  # a regular file (no FIFO, device or folder), then its members' sizes from their headers (issue 31)
        regular_file(path, "policy file")
        with open(path, "rb") as fh:
            magic = fh.read(2)
        if magic != b"PK":  # np.load would read anything else as a .npy or a pickle
            raise PolicyFileError(f"{path}: not a readable .npz (not a zip archive of .npy arrays)")
        headers = member_headers(path)
        if any(h.dtype.hasobject for h in headers.values()):
            raise PolicyFileError(f"{path}: holds object arrays, which need pickle; policy files are never unpickled")
        total = sum(h.nbytes for h in headers.values())
        if total > MAX_POLICY_BYTES:
            raise PolicyFileError(f"{path}: its arrays would take {total} bytes (from their headers; not read); a "
                                  f"policy file holds at most {MAX_POLICY_BYTES} bytes of arrays")
        raw = read_bytes(path, "policy file")  # its size on disk within the memory limit
    except FileGuardError as exc:
        raise PolicyFileError(str(exc)) from None
    except NpzHeaderError as exc:
        raise PolicyFileError(f"{path}: not a readable .npz ({str(exc).removeprefix(f'{path}: ')})") from None
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except ValueError as exc:  # object arrays need pickle: refused
        raise PolicyFileError(f"{path}: not a plain-array .npz ({exc}); policy files are never unpickled") from None
    except Exception as exc:  # noqa: BLE001 - not a zip / npz at all
        raise PolicyFileError(f"{path}: not a readable .npz: {type(exc).__name__}: {exc}") from None
    return policy_from_arrays(data, str(path), hashlib.sha256(raw).hexdigest())


def policy_from_arrays(data: dict, source: str, digest: str = "") -> MLPPolicy:
    """The MLP of the arrays ``data`` (w0, b0, …; ``meta_*`` ignored), validated as :func:`load_policy` validates
    a file: what a checkpointed ``policy`` law is rebuilt from (docs/deviations.md, 86). ``source`` names it in
    an error."""
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise PolicyFileError(f"{source}: the policy's arrays are not a table of named arrays")
    data = {k: np.asarray(v) for k, v in data.items()}
    layer_keys = [k for k in data if re.fullmatch(r"[wb]\d+", k)]
    n_layers = 1 + max((int(k[1:]) for k in layer_keys), default=-1)
    if n_layers == 0:
        raise PolicyFileError(f"{source}: field 'w0' missing (an MLP needs w0, b0, …, w{{L-1}}, b{{L-1}})")
    weights, biases = [], []
    width = N_FEATURES
    for k in range(n_layers):
        for name in (f"w{k}", f"b{k}"):
            if name not in data:
                raise PolicyFileError(f"{source}: field {name!r} missing")
            arr = data[name]
            if arr.dtype.kind != "f":
                raise PolicyFileError(f"{source}: field {name!r} has dtype {arr.dtype}, expected a float array")
            if not np.isfinite(arr).all():
                raise PolicyFileError(f"{source}: field {name!r} holds non-finite values (NaN or inf)")
        w, b = data[f"w{k}"], data[f"b{k}"]
        if w.ndim != 2 or w.shape[0] != width:
            raise PolicyFileError(f"{source}: field 'w{k}' has shape {w.shape}, expected ({width}, n)"
                                  + (f" ({N_FEATURES} inputs: {', '.join(FEATURES)})" if k == 0 else ""))
        if b.shape != (w.shape[1],):
            raise PolicyFileError(f"{source}: field 'b{k}' has shape {b.shape}, expected ({w.shape[1]},)")
        width = w.shape[1]
        weights.append(w.astype(np.float64))
        biases.append(b.astype(np.float64))
    if width != N_ACTIONS:
        raise PolicyFileError(f"{source}: field 'w{n_layers - 1}' has {width} columns, expected {N_ACTIONS} "
                              "(u, v, w, s)")
    extra = sorted(k for k in set(data) - set(layer_keys) if not k.startswith("meta_"))
    if extra:
        raise PolicyFileError(f"{source}: unknown field(s) {', '.join(map(repr, extra))} (allowed: w0, b0, …, meta_*)")
    return MLPPolicy(tuple(weights), tuple(biases), source, digest)
