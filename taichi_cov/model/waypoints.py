"""Global-coverage waypoint choice (eq. 49–51): actuation cost, cube selection, arrival yaw.

Pure NumPy/SciPy, no state. Cube centroids W^j and coverage weights Ĉ_i^j (eq. 48, +inf for a
fully covered cube) are taken as plain arrays so this module does not depend on the cube grid.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.optimize import minimize_scalar

from .kinematics import wrap_angle
from .reference import Pose, Sensor, h1, level_geometry, sensing, sensing_at_headings, sensing_at_own_headings
from geometry import portable as pm


def transfer_yaw(p) -> float:
    """Ψ_* of eq. 57: heading of the xy-projection of −p_i; 0 where x = y = 0."""
    p = np.asarray(p, dtype=np.float64).reshape(3)
    if p[0] == 0.0 and p[1] == 0.0:
        return 0.0
    return wrap_angle(float(pm.atan2(-p[1], -p[0])))  # eq. 57 (the positive ‖p_i‖ denominators cancel)


def transfer_yaws(p: np.ndarray) -> np.ndarray:
    """:func:`transfer_yaw` for (M, 3) positions at once: (M,)."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    if len(p) <= _FEW:  # deviation 145: a few agents, one at a time (the same operations on NumPy scalars)
        return np.array([0.0 if x == 0.0 and y == 0.0 else wrap_angle(pm.atan2(-y, -x))
                         for x, y in p[:, :2].tolist()], dtype=np.float64)
    at_axis = (p[:, 0] == 0.0) & (p[:, 1] == 0.0)
    return np.where(at_axis, 0.0, wrap_angle(pm.atan2(-p[:, 1], -p[:, 0])))  # eq. 57


#: up to this many positions :func:`transfer_yaws` takes one at a time (array calls cost more for a few)
_FEW = 4


def actuation_increment(u: float, v: float, w: float, s: float, gamma, dt: float) -> float:
    """dt · (γ1|u| + γ2|v| + γ3|w| + γ4|s|): one Euler step of Γ_i (eq. 49)."""
    return float(actuation_increments([[u, v, w, s]], gamma, dt)[0])


def actuation_increments(cmd: np.ndarray, gamma, dt: float) -> np.ndarray:
    """:func:`actuation_increment` for (M, 4) commands at once: (M,). The four terms are summed as
    (u + w) + (v + s), whatever the BLAS (README deviation 82): the motion kernel sums in that order."""
    g = np.asarray(gamma, dtype=np.float64).reshape(4)
    if np.any(g < 0):
        raise ValueError(f"actuation cost weights γ must be ≥ 0, got {g}")
    a = np.abs(np.asarray(cmd, dtype=np.float64).reshape(-1, 4))
    return dt * ((a[:, 0] * g[0] + a[:, 2] * g[2]) + (a[:, 1] * g[1] + a[:, 3] * g[3]))  # eq. 49 integrand × dt


def waypoint_costs(p_i, centroids, cube_weights, gamma_acc: float, lambda0: float, lambda1: float,
                   allowed=None) -> np.ndarray:
    """(Λ0 + Γ_i)‖p_i − W^j‖ + Λ1 Ĉ_i^j per cube (eq. 50a); +inf for non-candidates."""
    p = np.asarray(p_i, dtype=np.float64).reshape(3)
    W = np.asarray(centroids, dtype=np.float64).reshape(-1, 3)
    C = np.asarray(cube_weights, dtype=np.float64).reshape(-1)
    if len(C) != len(W):
        raise ValueError(f"{len(W)} centroids but {len(C)} cube weights")
    if np.any(np.isnan(C)):
        raise ValueError("cube weights contain NaN")
    cost = (lambda0 + gamma_acc) * np.linalg.norm(W - p[None, :], axis=1) + lambda1 * C  # eq. 50a
    cand = np.isfinite(C)  # eq. 48: Ĉ = ∞ marks a fully covered cube
    if allowed is not None:
        a = np.asarray(allowed, dtype=bool).reshape(-1)
        if len(a) != len(C):
            raise ValueError(f"allowed mask has {len(a)} entries, expected {len(C)}")
        cand &= a
    return np.where(cand, cost, np.inf)


def choose_waypoint(p_i, centroids, cube_weights, gamma_acc: float, lambda0: float, lambda1: float,
                    allowed=None) -> int:
    """j̃ of eq. 50a (first index on ties); −1 when no cube is a candidate (all covered / not allowed).

    ``allowed`` (Nc,) bool restricts the choice, e.g. to cubes inside the agent's subdomain.
    """
    cost = waypoint_costs(p_i, centroids, cube_weights, gamma_acc, lambda0, lambda1, allowed)
    if cost.size == 0 or not np.any(np.isfinite(cost)):
        return -1
    return int(np.argmin(cost))  # eq. 50a–b: p_* = W^j̃


def arrival_objective(psi: float, points: np.ndarray, weight: np.ndarray, p_star, sensor: Sensor) -> float:
    """Σ_p w(p) S_i(q̃_*, p) with q̃_* = [p_*, 0, 0, Ψ] (the integral of eq. 51 up to the volume element)."""
    return float(np.sum(weight * sensing(points, Pose(np.asarray(p_star, dtype=np.float64), float(psi)), sensor)))


#: points per block of eq. 51's sums: the (headings x points) arrays stay ~40 MB (72 headings, f64)
ARRIVAL_CHUNK = 1 << 16


def _heading_scores(P: np.ndarray, w: np.ndarray, p_star: np.ndarray, yaws, sensor: Sensor,
                    geometry: "list | None" = None) -> np.ndarray:
    """Σ_p w(p) S_i at each heading, ``ARRIVAL_CHUNK`` points at a time (one block, hence one dot product,
    up to that many points: the sum is then the same as over all points at once). ``geometry``: the chunks'
    :func:`level_geometry` (:func:`_chunk_geometry`), for many calls at one position."""
    if geometry is None:
        geometry = _chunk_geometry(P, p_star, sensor)
    out = np.sum(sensing_at_headings(geometry[0], yaws, sensor) * w[None, :ARRIVAL_CHUNK], axis=1)
    for k, a in enumerate(range(ARRIVAL_CHUNK, len(P), ARRIVAL_CHUNK), start=1):
        out = out + np.sum(sensing_at_headings(geometry[k], yaws, sensor) * w[None, a:a + ARRIVAL_CHUNK], axis=1)
    return out


def _chunk_geometry(P: np.ndarray, p_star: np.ndarray, sensor: Sensor) -> list:
    """:func:`level_geometry` of each ``ARRIVAL_CHUNK`` of the points (at least one, possibly empty)."""
    return [level_geometry(P[a:a + ARRIVAL_CHUNK], p_star, sensor) for a in range(0, max(len(P), 1), ARRIVAL_CHUNK)]


def arrival_yaw(points, Qhat_at_points, c_star: float, p_star, sensor: Sensor, n_yaw: int = 72,
                default: float = 0.0, volumes=None) -> float:
    """Ψ_* of eq. 51: the heading at p_* whose footprint sees the largest h'(C* − Q̂_i) mass.

    Grid search over ``n_yaw`` headings Ψ = −π + 2πk/n_yaw, then a bounded scalar refinement within
    one grid step of the best. ``volumes`` (n,) weights each point (uniform voxels: leave None, the
    argmax does not depend on a constant). Returns ``default`` when every heading scores zero.
    Result wrapped to (−π, π].
    """
    if n_yaw < 1:
        raise ValueError(f"n_yaw must be ≥ 1, got {n_yaw}")
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    Qh = np.asarray(Qhat_at_points, dtype=np.float64).reshape(-1)
    if len(Qh) != len(P):
        raise ValueError(f"{len(P)} points but {len(Qh)} coverage values")
    w = h1(c_star - Qh)  # h'(C* − Q̂_i) of eq. 51
    if volumes is not None:
        w = w * np.asarray(volumes, dtype=np.float64).reshape(-1)
    ps = np.asarray(p_star, dtype=np.float64).reshape(3)
    near = (w > 0) & (np.linalg.norm(P - ps[None, :], axis=1) < sensor.sensing_range)
    P, w = P[near], w[near]
    if len(P) == 0:
        return float(default)
    grid = -np.pi + 2.0 * np.pi * np.arange(n_yaw) / n_yaw
    geometry = _chunk_geometry(P, ps, sensor)  # what does not depend on the heading, once (deviation 122)
    vals = _heading_scores(P, w, ps, grid, sensor, geometry)  # eq. 51 on the grid, all headings at once
    k = int(np.argmax(vals))
    best, best_val = float(grid[k]), float(vals[k])
    if not best_val > 0.0:
        return float(default)
    step = 2.0 * np.pi / n_yaw
    res = minimize_scalar(lambda a: -float(_heading_scores(P, w, ps, a, sensor, geometry)[0]),
                          bounds=(best - step, best + step), method="bounded", options={"xatol": 1e-4})
    if res.success and -res.fun > best_val:
        best = float(res.x)
    w_ = float(np.mod(best + np.pi, 2.0 * np.pi) - np.pi)
    return np.pi if w_ == -np.pi else w_


# ---------------------------------------------------------------------- eq. 51 for many plans at once (issue 32)
@dataclass(frozen=True)
class ArrivalProblem:
    """One eq. 51 search: :func:`arrival_yaw`'s arguments (``n_yaw`` headings, ``default`` where none scores)."""

    points: np.ndarray
    qhat: np.ndarray
    c_star: float
    p_star: np.ndarray
    sensor: Sensor
    n_yaw: int = 72
    default: float = 0.0


def arrival_yaws(problems: "Sequence[ArrivalProblem]") -> "list[float]":
    """:func:`arrival_yaw` of each problem, bitwise, with the heading evaluations of all of them together
    (deviation 140): the grid search of every problem in one evaluation over their concatenated points, then
    each problem's bounded refinement (scipy's ``method="bounded"``, :func:`_bounded_search`, step by step the
    same arithmetic) in lockstep, one evaluation per round for every problem still searching. Every element is
    computed by the same elementwise operations as alone, and each problem's sums over a fresh array of its
    own points, so the bits do not depend on the other problems. Problems of one half-angle and ``n_yaw``
    share an evaluation; at most :data:`ARRIVAL_CHUNK` points per evaluation (the arrays stay ~40 MB)."""
    out: "list[float | None]" = [None] * len(problems)
    groups: dict = {}
    for k, pb in enumerate(problems):
        if pb.n_yaw < 1:
            raise ValueError(f"n_yaw must be ≥ 1, got {pb.n_yaw}")
        P = np.asarray(pb.points, dtype=np.float64).reshape(-1, 3)
        Qh = np.asarray(pb.qhat, dtype=np.float64).reshape(-1)
        if len(Qh) != len(P):
            raise ValueError(f"{len(P)} points but {len(Qh)} coverage values")
        w = h1(pb.c_star - Qh)  # h'(C* − Q̂_i) of eq. 51
        ps = np.asarray(pb.p_star, dtype=np.float64).reshape(3)
        near = (w > 0) & (np.linalg.norm(P - ps[None, :], axis=1) < pb.sensor.sensing_range)
        P, w = P[near], w[near]
        if len(P) == 0:
            out[k] = float(pb.default)
            continue
        chunks = [(level_geometry(P[a:a + ARRIVAL_CHUNK], ps, pb.sensor), w[a:a + ARRIVAL_CHUNK])
                  for a in range(0, len(P), ARRIVAL_CHUNK)]
        groups.setdefault((float(pb.sensor.half_angle), int(pb.n_yaw)), []).append((k, chunks))
    for (_, n_yaw), members in groups.items():
        sensor = problems[members[0][0]].sensor
        grid = -np.pi + 2.0 * np.pi * np.arange(n_yaw) / n_yaw
        scores = _scores_together([chunks for _, chunks in members], grid, sensor, per_problem=False)
        searches = []
        for (k, chunks), vals in zip(members, scores):
            j = int(np.argmax(vals))
            best, best_val = float(grid[j]), float(vals[j])
            if not best_val > 0.0:
                out[k] = float(problems[k].default)
                continue
            step = 2.0 * np.pi / n_yaw
            gen = _bounded_search(best - step, best + step, 1e-4)
            searches.append([k, chunks, best, best_val, gen, next(gen)])
        while searches:  # one evaluation per round for every search still running
            x = np.array([float(s[5]) for s in searches])
            f = _scores_together([s[1] for s in searches], x, sensor, per_problem=True)
            running = []
            for s, fk in zip(searches, f):
                try:
                    s[5] = s[4].send(-float(fk))
                    running.append(s)
                except StopIteration as stop:
                    k, best, best_val = s[0], s[2], s[3]
                    xf, fx, success = stop.value
                    if success and -np.asarray(fx)[()] > best_val:
                        best = float(np.reshape(xf, np.asarray(fx).shape)[()])
                    w_ = float(np.mod(best + np.pi, 2.0 * np.pi) - np.pi)
                    out[k] = np.pi if w_ == -np.pi else w_
            searches = running
    return out  # type: ignore[return-value]


def _scores_together(problems: list, yaws: np.ndarray, sensor: Sensor, per_problem: bool) -> list:
    """Σ_p w(p) S_i of each problem (a list of its chunks: (level geometry, weights)): at every heading of
    ``yaws`` ((H,) scores each, ``per_problem`` False) or at its own heading ``yaws[k]`` (a number each). The
    chunks of several problems are evaluated in one :func:`sensing_at_headings` (up to ``ARRIVAL_CHUNK``
    points at a time); each chunk's products then summed on a fresh array of that chunk alone and a problem's
    chunks added in order, as :func:`_heading_scores` does."""
    sums: list = [[] for _ in problems]
    batch: list = []
    size = 0

    def flush():
        if not batch:
            return
        geo = tuple(np.concatenate([g[i] for _, _, g, _ in batch]) for i in range(4))
        if per_problem:
            lens = np.array([len(w) for _, _, _, w in batch])
            k_of = np.array([k for k, _, _, _ in batch])
            s, c = pm.sincos(yaws[k_of])
            S = sensing_at_own_headings(geo, np.repeat(s, lens), np.repeat(c, lens), sensor)
        else:
            S = sensing_at_headings(geo, yaws, sensor)
        a = 0
        for k, _, _, w in batch:
            b = a + len(w)
            if per_problem:
                sums[k].append(float(np.sum((S[a:b] * w)[None, :], axis=1)[0]))
            else:
                sums[k].append(np.sum(S[:, a:b] * w[None, :], axis=1))
            a = b
        batch.clear()

    for k, chunks in enumerate(problems):
        for c, (geo, w) in enumerate(chunks):
            if size + len(w) > ARRIVAL_CHUNK:
                flush()
                size = 0
            batch.append((k, c, geo, w))
            size += len(w)
    flush()
    out = []
    for parts in sums:
        tot = parts[0]
        for p in parts[1:]:
            tot = tot + p
        out.append(tot)
    return out


def _bounded_search(x1: float, x2: float, xatol: float, maxiter: int = 500):
    """scipy.optimize's ``_minimize_scalar_bounded`` (scipy 1.17) as a generator: it yields each x to evaluate,
    is sent f(x), and returns (xf, fx, success). The same operations in the same order, so the same bits as
    ``minimize_scalar(f, bounds=(x1, x2), method="bounded", options={"xatol": xatol})`` (deviation 140;
    ``tests/reference/test_heading_search.py`` compares the two)."""
    maxfun = maxiter
    flag = 0
    sqrt_eps = np.sqrt(2.2e-16)
    golden_mean = 0.5 * (3.0 - np.sqrt(5.0))
    a, b = x1, x2
    fulc = a + golden_mean * (b - a)
    nfc, xf = fulc, fulc
    rat = e = 0.0
    x = xf
    fx = yield x
    num = 1
    fu = np.inf
    ffulc = fnfc = fx
    xm = 0.5 * (a + b)
    tol1 = sqrt_eps * np.abs(xf) + xatol / 3.0
    tol2 = 2.0 * tol1
    while np.abs(xf - xm) > (tol2 - 0.5 * (b - a)):
        golden = 1
        if np.abs(e) > tol1:  # parabolic fit
            golden = 0
            r = (xf - nfc) * (fx - ffulc)
            q = (xf - fulc) * (fx - fnfc)
            p = (xf - fulc) * q - (xf - nfc) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = np.abs(q)
            r = e
            e = rat
            if (np.abs(p) < np.abs(0.5 * q * r)) and (p > q * (a - xf)) and (p < q * (b - xf)):
                rat = (p + 0.0) / q
                x = xf + rat
                if ((x - a) < tol2) or ((b - x) < tol2):
                    si = np.sign(xm - xf) + ((xm - xf) == 0)
                    rat = tol1 * si
            else:
                golden = 1
        if golden:  # golden-section step
            if xf >= xm:
                e = a - xf
            else:
                e = b - xf
            rat = golden_mean * e
        si = np.sign(rat) + (rat == 0)
        x = xf + si * np.maximum(np.abs(rat), tol1)
        fu = yield x
        num += 1
        if fu <= fx:
            if x >= xf:
                a = xf
            else:
                b = xf
            fulc, ffulc = nfc, fnfc
            nfc, fnfc = xf, fx
            xf, fx = x, fu
        else:
            if x < xf:
                a = x
            else:
                b = x
            if (fu <= fnfc) or (nfc == xf):
                fulc, ffulc = nfc, fnfc
                nfc, fnfc = x, fu
            elif (fu <= ffulc) or (fulc == xf) or (fulc == nfc):
                fulc, ffulc = x, fu
        xm = 0.5 * (a + b)
        tol1 = sqrt_eps * np.abs(xf) + xatol / 3.0
        tol2 = 2.0 * tol1
        if num >= maxfun:
            flag = 1
            break
    if np.isnan(xf) or np.isnan(fx) or np.isnan(fu):
        flag = 2
    return xf, fx, flag == 0
