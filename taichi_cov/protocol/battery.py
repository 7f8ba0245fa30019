"""Battery discharge curves, packs and the waiting period (§2.2, Assumption 2).

A curve gives the voltage ``V(tau)`` of one battery as a function of ``tau``, the time since
deployment, for a battery of lifespan ``T``: ``V(0) = V_0`` and ``V(T) = V^co`` exactly, and
``V`` is non-increasing.  Time is normalised by ``T`` (``s = tau / T``), so one shape fits any
lifespan.  Outside ``[0, T]``: ``V(tau < 0) = V_0`` (a fresh pack on the pad) and, past the
cutoff, ``V`` continues linearly with the cutoff slope, so a run that keeps an agent flying past
``t^co`` shows ``V < V^co`` (a violation of Remark 2) instead of hiding it.

Two curves share one interface (:class:`DischargeCurve`): the parametric :class:`LipoCurve`
and :class:`TraceCurve`, a recorded discharge read from a CSV file.
"""
from __future__ import annotations

import csv
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from taichi_cov.errors import ScenarioError, TaichiCovError
from geometry import portable as pm

#: The six battery lifespans of the paper's experiment (§4.1, Fig. 8) [s].
PAPER_LIFESPANS: tuple[float, ...] = (743.0, 758.0, 759.0, 755.0, 786.0, 563.0)
#: The paper's T* for those batteries (§4.1) [s].
PAPER_T_STAR: float = 990.0

#: Default tolerance [V] for "non-increasing" and "reaches the cutoff" in a CSV trace.
TRACE_TOL: float = 1e-6


class TraceFileError(TaichiCovError, ValueError):
    """A discharge-trace CSV is malformed: names the file, the line and the value."""


def _bad(owner: str, name: str, value: object, allowed: str) -> ValueError:
    return ValueError(f"{owner}.{name} = {value!r} is out of range; allowed: {allowed}")


def _positive_lifespan(owner: str, lifespan):
    """The lifespan as a float, or as an array for one value per battery (curves are element-wise)."""
    T = np.asarray(lifespan, dtype=np.float64)
    if not np.all(np.isfinite(T) & (T > 0)):
        raise _bad(owner, "lifespan", lifespan, "finite and > 0 s")
    return float(T) if T.ndim == 0 else T


@runtime_checkable
class DischargeCurve(Protocol):
    """What the simulation needs of a discharge curve."""

    v0: float
    v_cutoff: float

    def voltage(self, tau: ArrayLike, lifespan: float) -> np.ndarray:
        """V(tau) for a battery of the given lifespan, tau = time since deployment [s]."""
        ...

    def rate(self, tau: ArrayLike, lifespan: float) -> np.ndarray:
        """dV/dtau [V/s] (<= 0)."""
        ...

    def rate_at_cutoff(self, lifespan: float) -> float:
        """|dV/dt| at tau = T [V/s], the quantity bounding kappa in Theorem 2 (eq. 32)."""
        ...


# ---------------------------------------------------------------------------------------------
# Parametric LiPo curve
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LipoCurve:
    """Parametric LiPo discharge: an initial drop, a linear plateau and an exponential knee.

    With ``s = tau / T`` and the span ``dV = v0 - v_cutoff``::

        V(s) = v_cutoff + dV * [ w_d (e^{-s/a} - e^{-1/a}) / (1 - e^{-1/a})      # initial drop
                               + w_p (1 - s)                                      # plateau
                               + w_k (1 - e^{(s-1)/b}) / (1 - e^{-1/b}) ] / W      # knee

    with ``w_p = plateau``, ``w_k = knee``, ``w_d = 1 - plateau - knee``, ``a = drop_width``,
    ``b = knee_width`` and ``W = w_d + w_p + w_k``.  Every term is non-increasing and vanishes
    at ``s = 1``, so ``V(T) = v_cutoff`` exactly for any ``T``.  ``plateau`` and ``knee`` are the
    fractions of the span lost along the plateau and in the knee; the rest is the initial drop.
    The defaults (12.6 V → ~11.8 V drop, ~11.0 V at the knee, 10 V cutoff) make ``|dV/dt|``
    largest at the cutoff, the assumption of Theorem 2.
    """

    v0: float = 12.6  #: V_0, fresh-pack voltage [V] (3S LiPo, 4.2 V per cell)
    v_cutoff: float = 10.0  #: V^co [V]
    plateau: float = 0.3  #: fraction of v0 - v_cutoff lost linearly along the plateau
    knee: float = 0.4  #: fraction of v0 - v_cutoff lost in the knee before the cutoff
    drop_width: float = 0.08  #: time constant of the initial drop, as a fraction of T
    knee_width: float = 0.08  #: time constant of the knee, as a fraction of T

    def __post_init__(self) -> None:
        n = type(self).__name__
        if not (math.isfinite(self.v_cutoff) and self.v_cutoff > 0):
            raise _bad(n, "v_cutoff", self.v_cutoff, "finite and > 0 V")
        if not (math.isfinite(self.v0) and self.v0 > self.v_cutoff):
            raise _bad(n, "v0", self.v0, f"finite and > v_cutoff = {self.v_cutoff} V")
        for name in ("plateau", "knee"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise _bad(n, name, v, "0 <= value <= 1")
        if self.plateau + self.knee > 1.0:
            raise _bad(n, "knee", self.knee, f"plateau + knee <= 1 (plateau = {self.plateau})")
        for name in ("drop_width", "knee_width"):
            v = getattr(self, name)
            if not (0.0 < v <= 1.0):
                raise _bad(n, name, v, "0 < value <= 1 (a fraction of the lifespan)")

    @property
    def drop(self) -> float:
        """Fraction of the span lost in the initial drop, 1 - plateau - knee."""
        return max(0.0, 1.0 - self.plateau - self.knee)

    def _weights(self) -> tuple[float, float, float, float, float]:
        return self._constants[:5]

    @functools.cached_property
    def _constants(self) -> tuple[float, ...]:
        """(w_d, w_p, w_k, 1 − e^{−1/a}, 1 − e^{−1/b}, e^{−1/a}, g1 of :meth:`rate_at_cutoff`): functions of the
        fields alone, computed once per curve (the voltages of every step read them; README deviation 122)."""
        wd, wp, wk = self.drop, self.plateau, self.knee
        cd = -float(pm.expm1(-1.0 / self.drop_width))  # 1 - e^{-1/a}
        ck = -float(pm.expm1(-1.0 / self.knee_width))  # 1 - e^{-1/b}
        a, b = self.drop_width, self.knee_width
        e1a = float(pm.exp(-1.0 / a))
        g1 = (wd * e1a / (a * cd) + wp + wk / (b * ck)) / (wd + wp + wk)
        return wd, wp, wk, cd, ck, e1a, g1

    def voltage(self, tau: ArrayLike, lifespan: float) -> np.ndarray:
        """V(tau) [V]; V(0) = v0, V(T) = v_cutoff exactly, linear extrapolation past T."""
        T = _positive_lifespan(type(self).__name__, lifespan)
        t = np.asarray(tau, dtype=np.float64)
        s = np.clip(t / T, 0.0, 1.0)
        wd, wp, wk, cd, ck, e1a, g1 = self._constants
        a, b = self.drop_width, self.knee_width
        h = (wd * (pm.exp(-s / a) - e1a) / cd
             + wp * (1.0 - s)
             - wk * pm.expm1((s - 1.0) / b) / ck) / (wd + wp + wk)
        v = self.v_cutoff + (self.v0 - self.v_cutoff) * h
        v = np.where(s <= 0.0, self.v0, v)  # V_i(t_i^d) = V_0 (§2.2)
        v = np.where(s >= 1.0, self.v_cutoff, v)  # V_i(t_i^co) = V^co, T_i = t_i^co - t_i^d (§2.2)
        return np.where(t > T, self.v_cutoff - ((self.v0 - self.v_cutoff) * g1 / T) * (t - T), v)  # rate_at_cutoff(T)

    def rate(self, tau: ArrayLike, lifespan: float) -> np.ndarray:
        """dV/dtau [V/s]: 0 before deployment, the cutoff slope after T."""
        T = _positive_lifespan(type(self).__name__, lifespan)
        t = np.asarray(tau, dtype=np.float64)
        s = np.clip(t / T, 0.0, 1.0)
        wd, wp, wk, cd, ck = self._weights()
        a, b = self.drop_width, self.knee_width
        dh = -(wd * pm.exp(-s / a) / (a * cd) + wp + wk * pm.exp((s - 1.0) / b) / (b * ck)) / (wd + wp + wk)
        r = (self.v0 - self.v_cutoff) * dh / T
        return np.where(t < 0.0, 0.0, r)

    def rate_at_cutoff(self, lifespan: float) -> float:
        """|dV/dt| at tau = T [V/s] (Theorem 2, eq. 32)."""
        T = _positive_lifespan(type(self).__name__, lifespan)
        return (self.v0 - self.v_cutoff) * self._constants[6] / T


# ---------------------------------------------------------------------------------------------
# Recorded trace
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TraceCurve:
    """A recorded discharge, normalised to ``s = tau / T`` in [0, 1] and interpolated linearly.

    ``s`` starts at 0 and ends at 1; ``volts`` is non-increasing and ends exactly at
    ``v_cutoff``.  Build one from a file with :meth:`from_csv`.
    """

    s: tuple[float, ...]  #: normalised sample times, 0 = s[0] < s[1] < ... < s[-1] = 1
    volts: tuple[float, ...]  #: voltages at those times [V], non-increasing, volts[-1] = v_cutoff
    v_cutoff: float = 10.0  #: V^co [V]
    recorded_lifespan: float = 1.0  #: seconds from the first sample to the cutoff in the recording
    source: str = "<memory>"  #: where the trace came from (for messages)
    _s: np.ndarray = field(init=False, repr=False)
    _v: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n = type(self).__name__
        s = np.asarray(self.s, dtype=np.float64)
        v = np.asarray(self.volts, dtype=np.float64)
        if s.ndim != 1 or s.size < 2:
            raise _bad(n, "s", self.s, "at least 2 samples")
        if v.shape != s.shape:
            raise _bad(n, "volts", self.volts, f"one voltage per sample ({s.size})")
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(v))):
            raise _bad(n, "volts", self.volts, "finite numbers")
        if s[0] != 0.0 or s[-1] != 1.0 or np.any(np.diff(s) <= 0):
            raise _bad(n, "s", self.s, "strictly increasing from 0 to 1")
        if np.any(np.diff(v) > 0):
            raise _bad(n, "volts", self.volts, "non-increasing")
        if v[-1] != self.v_cutoff or not v[0] > self.v_cutoff:
            raise _bad(n, "volts", self.volts, f"start above and end exactly at v_cutoff = {self.v_cutoff} V")
        if not (math.isfinite(self.recorded_lifespan) and self.recorded_lifespan > 0):
            raise _bad(n, "recorded_lifespan", self.recorded_lifespan, "finite and > 0 s")
        for a in (s, v):
            a.flags.writeable = False
        object.__setattr__(self, "s", tuple(float(x) for x in s))
        object.__setattr__(self, "volts", tuple(float(x) for x in v))
        object.__setattr__(self, "_s", s)
        object.__setattr__(self, "_v", v)

    @property
    def v0(self) -> float:
        """V_0, the trace's first voltage [V]."""
        return float(self._v[0])

    @classmethod
    def from_csv(cls, path: str | Path, v_cutoff: float = 10.0, tol: float = TRACE_TOL) -> "TraceCurve":
        """Read ``time (s), volts`` rows (an optional header line is skipped) and cut at V^co.

        Checks: at least 2 rows, time strictly increasing, volts non-increasing within ``tol``,
        a first voltage above ``v_cutoff + tol`` and a last one at most ``v_cutoff + tol``.  The
        trace is cut where it first reaches ``v_cutoff`` (interpolated between samples) and that
        instant is mapped to tau = T.  Errors (:class:`TraceFileError`) name the file, the line
        and the value.
        """
        if not (math.isfinite(v_cutoff) and v_cutoff > 0):
            raise _bad(cls.__name__, "v_cutoff", v_cutoff, "finite and > 0 V")
        if not (math.isfinite(tol) and tol >= 0):
            raise _bad(cls.__name__, "tol", tol, "finite and >= 0 V")
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as e:
            raise TraceFileError(f"{p}: cannot read discharge trace: {e.strerror or e}") from e
        data_lines: list[int] = []
        times: list[float] = []
        volts: list[float] = []
        header_seen = False
        for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
            cells = [c.strip() for c in row]
            if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
                continue
            while len(cells) > 2 and cells[-1] == "":
                cells.pop()  # a trailing comma
            if len(cells) != 2:
                raise TraceFileError(f"{p}: line {lineno}: {row!r}: expected two columns, time (s), volts; "
                                     f"found {len(cells)}")
            try:
                t, v = float(cells[0]), float(cells[1])
            except ValueError:
                if not times and not header_seen:  # one header line before the data
                    header_seen = True
                    continue
                raise TraceFileError(f"{p}: line {lineno}: {cells[0]!r}, {cells[1]!r}: not numbers") from None
            if not (math.isfinite(t) and math.isfinite(v)):
                raise TraceFileError(f"{p}: line {lineno}: time {t!r}, volts {v!r}: must be finite")
            if times and not t > times[-1]:
                raise TraceFileError(f"{p}: line {lineno}: time {t!r} s: must be strictly increasing "
                                     f"(previous row has {times[-1]!r} s)")
            if volts and v > volts[-1] + tol:
                raise TraceFileError(f"{p}: line {lineno}: volts {v!r} V: must be non-increasing "
                                     f"(previous row has {volts[-1]!r} V, tolerance {tol} V)")
            data_lines.append(lineno)
            times.append(t)
            volts.append(v)
        if len(times) < 2:
            raise TraceFileError(f"{p}: {len(times)} data row(s): a trace needs at least 2 rows of time (s), volts")
        if volts[0] <= v_cutoff + tol:
            raise TraceFileError(f"{p}: line {data_lines[0]}: volts {volts[0]!r} V: the trace must start above "
                                 f"the cutoff voltage {v_cutoff} V")
        if volts[-1] > v_cutoff + tol:
            raise TraceFileError(f"{p}: line {data_lines[-1]}: volts {volts[-1]!r} V: the trace never reaches the "
                                 f"cutoff voltage {v_cutoff} V (its last value must be <= {v_cutoff + tol} V)")
        t_arr = np.asarray(times)
        v_arr = np.minimum.accumulate(np.asarray(volts))  # absorb noise within tol
        k = int(np.argmax(v_arr <= v_cutoff + tol))  # first sample that reaches the cutoff
        if v_arr[k] >= v_cutoff - tol:  # a sample at the cutoff (within tol)
            t_cut = float(t_arr[k])
        else:  # crossed between samples k-1 and k: interpolate the crossing instant
            v_prev, v_next = v_arr[k - 1], v_arr[k]
            t_cut = float(t_arr[k - 1] + (v_prev - v_cutoff) / (v_prev - v_next) * (t_arr[k] - t_arr[k - 1]))
        span = t_cut - float(t_arr[0])
        s = np.append((t_arr[:k] - t_arr[0]) / span, 1.0)
        v = np.append(v_arr[:k], v_cutoff)
        return cls(s=tuple(s), volts=tuple(v), v_cutoff=float(v_cutoff), recorded_lifespan=span, source=str(p))

    def voltage(self, tau: ArrayLike, lifespan: float) -> np.ndarray:
        """V(tau) [V], linear in normalised time; V(0) = v0, V(T) = v_cutoff, extrapolated past T."""
        T = _positive_lifespan(type(self).__name__, lifespan)
        t = np.asarray(tau, dtype=np.float64)
        v = np.interp(t / T, self._s, self._v)
        return np.where(t > T, self.v_cutoff - self.rate_at_cutoff(T) * (t - T), v)

    def rate(self, tau: ArrayLike, lifespan: float) -> np.ndarray:
        """dV/dtau [V/s], piecewise constant (the right-hand slope at sample points)."""
        T = _positive_lifespan(type(self).__name__, lifespan)
        t = np.asarray(tau, dtype=np.float64)
        slopes = np.diff(self._v) / np.diff(self._s) / T
        seg = np.clip(np.searchsorted(self._s, t / T, side="right") - 1, 0, slopes.size - 1)
        r = slopes[seg]
        return np.where(t < 0.0, 0.0, r)

    def rate_at_cutoff(self, lifespan: float) -> float:
        """|dV/dt| at tau = T [V/s]: the slope of the last segment (Theorem 2, eq. 32)."""
        T = _positive_lifespan(type(self).__name__, lifespan)
        return (self._v[-2] - self._v[-1]) / (self._s[-1] - self._s[-2]) / T


# ---------------------------------------------------------------------------------------------
# Packs, one battery in flight, waiting period
# ---------------------------------------------------------------------------------------------


def waiting_period(T_i: float, T_star: float) -> float:
    """T_i^w = T* - T_i (§2.2): how long an agent holds on the pad before deploying battery i."""
    if not (math.isfinite(T_i) and T_i > 0):
        raise ValueError(f"waiting_period: T_i = {T_i!r} is out of range; allowed: finite and > 0 s")
    if not math.isfinite(T_star):
        raise ValueError(f"waiting_period: T_star = {T_star!r} is out of range; allowed: finite")
    tw = T_star - T_i  # T_i + T_i^w = T* (§2.2)
    if tw < 0:
        raise ValueError(f"waiting_period: T_star = {T_star!r} < T_i = {T_i!r}: T* must bound every lifespan")
    return float(tw)


@dataclass(frozen=True)
class BatteryPack:
    """The batteries one agent uses, in order; sortie k uses ``lifespans[k % len]``."""

    lifespans: tuple[float, ...]  #: T_i of each battery [s], e.g. :data:`PAPER_LIFESPANS`
    curve: DischargeCurve = field(default_factory=LipoCurve)

    def __post_init__(self) -> None:
        lifes = tuple(float(x) for x in self.lifespans)
        if not lifes:
            raise _bad("BatteryPack", "lifespans", self.lifespans, "at least one battery")
        for j, x in enumerate(lifes):
            if not (math.isfinite(x) and x > 0):
                raise _bad("BatteryPack", f"lifespans[{j}]", x, "finite and > 0 s")
        if not isinstance(self.curve, DischargeCurve):
            raise _bad("BatteryPack", "curve", self.curve, "a LipoCurve, a TraceCurve or another DischargeCurve")
        object.__setattr__(self, "lifespans", lifes)

    def __len__(self) -> int:
        return len(self.lifespans)

    @property
    def max_lifespan(self) -> float:
        """The longest lifespan; T* must be at least this."""
        return max(self.lifespans)

    def lifespan(self, sortie: int) -> float:
        """Lifespan of the battery used on the agent's ``sortie``-th flight (0-based, cycling)."""
        if sortie < 0:
            raise _bad("BatteryPack", "sortie", sortie, ">= 0")
        return self.lifespans[sortie % len(self.lifespans)]

    def battery(self, sortie: int, t_deploy: float) -> "Battery":
        """The battery of that sortie, deployed at ``t_deploy``."""
        return Battery(self.curve, self.lifespan(sortie), t_deploy)


@dataclass(frozen=True)
class Battery:
    """One battery in flight: deployed at ``t_deploy`` with lifespan ``lifespan``."""

    curve: DischargeCurve
    lifespan: float  #: T_i [s]
    t_deploy: float  #: t_i^d [s]

    def __post_init__(self) -> None:
        _positive_lifespan("Battery", self.lifespan)
        if not math.isfinite(self.t_deploy):
            raise _bad("Battery", "t_deploy", self.t_deploy, "finite")

    @property
    def cutoff_time(self) -> float:
        """t_i^co = t_i^d + T_i (§2.2)."""
        return self.t_deploy + self.lifespan  # T_i = t_i^co - t_i^d (§2.2)

    def voltage(self, t: ArrayLike) -> np.ndarray:
        """V_i(t) at absolute time t [V]."""
        return self.curve.voltage(np.asarray(t, dtype=np.float64) - self.t_deploy, self.lifespan)

    def remaining(self, t: ArrayLike) -> np.ndarray:
        """Time left until the cutoff, t^co - t [s]; negative once past the cutoff."""
        return self.cutoff_time - np.asarray(t, dtype=np.float64)



def battery_curve(sc) -> DischargeCurve:
    """The scenario's discharge curve: the parametric LiPo or a CSV trace (relative to the scenario file)."""
    b = sc.battery
    if b.curve == "lipo":
        return LipoCurve(v0=b.v0, v_cutoff=b.v_cutoff)
    path = Path(b.curve)
    if not path.is_absolute():
        path = Path(sc.base_dir) / path
    try:
        return TraceCurve.from_csv(path, v_cutoff=b.v_cutoff)
    except (OSError, ValueError) as exc:
        raise ScenarioError(sc.source, "battery.curve", b.curve, f"must be 'lipo' or a valid CSV trace: {exc}") from None
