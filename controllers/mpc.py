"""Receding-horizon (MPC) waypoint tracker built on CasADi: an alternative to eq. 52–56.

Model (world frame G, relative to the agent's current position, step ``dt``)::

    p_{k+1} = p_k + dt v_k,      Ψ_{k+1} = Ψ_k + dt s_k,      k = 0 .. N−1

with ``|v_k| ≤ U_max``, ``|s_k| ≤ yaw_rate_max`` and, against every neighbour j (predicted at constant
velocity), ``‖p_k − p_j,k‖ ≥ r_i + r_j + margin`` for k = 1 .. N. Cost::

    Σ_{k=1}^{N} w_position ‖p_k − p_*‖² + w_yaw (Ψ_k − Ψ_*)²  +  Σ_{k=0}^{N−1} w_velocity ‖v_k‖² + w_yaw_rate s_k²
    + (w_terminal − 1) (w_position ‖p_N − p_*‖² + w_yaw (Ψ_N − Ψ_*)²)

Ψ_* is unwrapped to the branch nearest the current yaw (Ψ_* ← Ψ + wrap(Ψ_* − Ψ)), so the plan never turns
the long way round. Two formulations (``MPCSettings.solver``):

``"osqp"`` (default) — a convex QP solved by OSQP through ``casadi.qpsol`` (the conic interface):

* speed: the inscribed cube ``|(R_box v_k)_m| ≤ U_max/√3`` (m = 1, 2, 3) — a polyhedral *inner*
  approximation of the ball |v| ≤ U_max. ``R_box`` is an orthonormal frame chosen each call so that one of
  the cube's diagonals points at the waypoint: the agent can fly at the full U_max straight at p_*, and
  never faster than U_max in any direction. (An axis-aligned cube would cap straight flight along an axis at
  U_max/√3 ≈ 0.58 U_max.)
* separation: linearised about the previous (shifted) plan p̄: ``n_jk · (p_k − p_j,k) ≥ r_i + r_j + margin``
  with ``n_jk = (p̄_k − p_j,k)/‖p̄_k − p_j,k‖``. Each half-space lies outside the ball around p_j,k
  (‖p − p_j‖ ≥ n·(p − p_j)), so the linearisation is conservative: a QP solution satisfies the true constraint.
  When the neighbour lies ahead on the way to p_* the normal is tilted by ``deadlock_tilt`` towards the
  agent's right (ẑ × direction to p_*) so a head-on meeting resolves as "keep right" instead of a standstill.

``"ipopt"`` — the full nonconvex NLP: ``v_k·v_k ≤ U_max²`` and ``‖p_k − p_j,k‖² ≥ (r_i + r_j + margin)²``,
solved by IPOPT (print_level 0).

Both problems are built once per tracker (in the constructor, so settings that cannot be built are refused as
a :class:`~taichi_cov.errors.SettingsError` before a run starts; after unpickling, on the next command; with a fixed
``max_neighbours``; absent neighbours are padded far away with an inactive constraint) and reused every call,
warm-started from the previous plan shifted by one step. CasADi objects do not pickle: ``__getstate__`` drops
them and the next ``command`` in the receiving process rebuilds.

Neighbours' velocities are finite differences of their positions between calls (each current neighbour is
matched to the nearest previous one; a match implying a speed above ``neighbour_speed_max`` counts as
unknown, i.e. stationary). The time between calls is ``view.time`` differences when the view carries a
``time`` attribute, otherwise ``MPCSettings.call_dt``.

Safety net: when the solver raises, reports failure/infeasibility, returns non-finite values, or its first
step would bring the agent closer than r_i + r_j to a predicted neighbour, the command of the paper's
Lyapunov-barrier tracker (eq. 55–56) is returned for that step and ``fallbacks`` is incremented. The MPC's
first velocity is projected onto the ball |v| ≤ U_max (removing solver-tolerance excess, ≤ 1e-3) and s is
clipped to ±yaw_rate_max, so the command never exceeds either bound.

The command is the first control of the plan: ``(u, v, w) = R_1(Φ, Θ, Ψ)^T v_0`` and ``s = s_0`` (the
model's Ψ̇ = s, i.e. level flight, as in the kinematics above).

One module (over 500 lines) because it is one plug-in: its settings' validation, the CasADi problem it
builds from them and the solver's fallback are read together by whoever changes any of them.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import numpy as np

from taichi_cov.control import SettingsError, TrackerView
from taichi_cov.model.reference import rotation

from .lyapunov_barrier import LyapunovBarrierTracker, wrap_angle
from .solver_options import check_solver_options

SOLVERS = ("osqp", "ipopt")

#: distance [m] at which absent neighbours are parked (their constraints are disabled as well)
_FAR = 1.0e3


def _freeze(obj: Any) -> Any:
    """Dicts → sorted tuples of (key, value) pairs, recursively (so the settings stay hashable)."""
    if isinstance(obj, Mapping):
        return tuple(sorted((str(k), _freeze(v)) for k, v in obj.items()))
    if isinstance(obj, list):
        return tuple(_freeze(v) for v in obj)
    return obj


def _thaw(obj: Any) -> Any:
    """Inverse of :func:`_freeze` for option tuples."""
    if isinstance(obj, tuple) and all(isinstance(x, tuple) and len(x) == 2 and isinstance(x[0], str) for x in obj):
        return {k: _thaw(v) for k, v in obj}
    return obj


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


@dataclass(frozen=True)
class MPCSettings:
    """Parameters of :class:`MPCTracker`. Build from a scenario table with :meth:`from_mapping`."""

    horizon: int = 10
    """N, number of control steps in the plan."""
    dt: float = 0.2
    """Plan step [s]; the plan looks N·dt seconds ahead (independent of the simulation step)."""
    w_position: float = 1.0
    """Weight of ‖p_k − p_*‖² [1/m²], stages k = 1 .. N."""
    w_yaw: float = 1.0
    """Weight of (Ψ_k − Ψ_*)² [1/rad²] with Ψ_* unwrapped to the nearest branch; unused when target_yaw is None."""
    w_velocity: float = 0.05
    """Weight of ‖v_k‖² [s²/m²] (control effort), stages k = 0 .. N−1."""
    w_yaw_rate: float = 0.01
    """Weight of s_k² [s²/rad²], stages k = 0 .. N−1."""
    w_terminal: float = 5.0
    """Multiplier of the position and yaw weights at the last stage k = N (≥ 1)."""
    margin: float = 0.1
    """Extra clearance [m]: the plan keeps ‖p_k − p_j,k‖ ≥ r_i + r_j + margin."""
    max_neighbours: int = 9
    """Neighbour slots in the built problem (fixed); with more neighbours the nearest ones are used."""
    solver: str = "osqp"
    """ "osqp" (convex QP, linearised separation, default) or "ipopt" (full nonconvex NLP)."""
    solver_options: Any = ()
    """Options merged over the defaults and passed to ``casadi.qpsol``/``casadi.nlpsol`` (a dict; nested
    dicts for the plug-in, e.g. ``{"osqp": {"eps_abs": 1e-6}}`` or ``{"ipopt": {"max_iter": 50}}``)."""
    call_dt: float = 0.1
    """Seconds between successive ``command`` calls (the simulation step), used for neighbour velocities
    when the view has no ``time``."""
    predict_neighbours: bool = True
    """Predict neighbours at constant velocity (finite differences); False: treat them as stationary."""
    neighbour_speed_max: float = 10.0
    """A neighbour match implying a speed above this [m/s] is discarded (velocity unknown → stationary)."""
    deadlock_tilt: float = 0.3
    """Tilt [rad] of the linearised separation normal towards the right for neighbours ahead (QP); for the
    NLP, the initial guess is nudged right by 0.1·deadlock_tilt metres (at the horizon) instead. 0: off."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "solver_options", _freeze(self.solver_options or {}))
        if not (isinstance(self.horizon, int) and not isinstance(self.horizon, bool) and self.horizon >= 1):
            raise SettingsError(f"mpc.horizon = {self.horizon!r}: must be an integer >= 1")
        if not (isinstance(self.max_neighbours, int) and self.max_neighbours >= 0):
            raise SettingsError(f"mpc.max_neighbours = {self.max_neighbours!r}: must be an integer >= 0")
        if self.solver not in SOLVERS:
            raise SettingsError(f"mpc.solver = {self.solver!r}: must be one of {', '.join(SOLVERS)}")
        check_solver_options(self.solver, self.options())  # an allow-list: no jit, compiler, files, libraries
        for name in ("dt", "call_dt", "neighbour_speed_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SettingsError(f"mpc.{name} = {v!r}: must be a finite number > 0")
        for name in ("w_position", "w_yaw", "w_velocity", "w_yaw_rate", "margin", "deadlock_tilt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise SettingsError(f"mpc.{name} = {v!r}: must be a finite number >= 0")
        if not (isinstance(self.w_terminal, (int, float)) and self.w_terminal >= 1):
            raise SettingsError(f"mpc.w_terminal = {self.w_terminal!r}: must be >= 1")
        if self.w_velocity + self.w_position == 0:
            raise SettingsError("mpc.w_position and mpc.w_velocity must not both be 0")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | "MPCSettings" | None) -> "MPCSettings":
        """Settings from a (TOML) table; unknown keys raise ValueError listing the allowed ones."""
        if data is None:
            return cls()
        if isinstance(data, MPCSettings):
            return data
        allowed = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise SettingsError(f"mpc: unknown key(s) {', '.join(unknown)}; allowed keys: {', '.join(sorted(allowed))}")
        return cls(**dict(data))

    def options(self) -> dict:
        """``solver_options`` as a plain (nested) dict."""
        return _thaw(self.solver_options) if self.solver_options else {}

    def to_dict(self) -> dict:
        d = asdict(self)
        d["solver_options"] = self.options()
        return d


_DEFAULT_OPTIONS = {
    "osqp": {
        "error_on_fail": False,
        "warm_start_primal": True,
        "warm_start_dual": True,
        "osqp": {"verbose": False, "eps_abs": 1e-5, "eps_rel": 1e-5, "max_iter": 4000, "polish": True},
    },
    "ipopt": {
        "error_on_fail": False,
        "print_time": False,
        "ipopt": {"print_level": 0, "sb": "yes", "max_iter": 200, "tol": 1e-6, "acceptable_tol": 1e-4,
                  "mu_init": 1e-3, "warm_start_init_point": "yes", "warm_start_bound_push": 1e-6,
                  "warm_start_mult_bound_push": 1e-6},
    },
}

#: IPOPT statuses that count as a usable solution
_IPOPT_OK = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
#: OSQP statuses that count as a usable solution
_OSQP_OK = {"solved", "solved inaccurate"}


def _unit(a: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Row-wise unit vectors; rows of (near) zero length get ``fallback``."""
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return np.where(n > 1e-9, a / np.where(n > 1e-9, n, 1.0), fallback)


def _diagonal_frame(direction: np.ndarray) -> np.ndarray:
    """Orthonormal R with R^T (1,1,1)/√3 = direction: the cube |R v|_∞ ≤ c has a corner along ``direction``."""
    d = np.asarray(direction, float)
    n = np.linalg.norm(d)
    if not np.isfinite(n) or n < 1e-12:
        return np.eye(3)
    d = d / n
    a = np.ones(3) / math.sqrt(3.0)
    # Rodrigues rotation Q taking d to a; then R = Q maps d ↦ a, i.e. R^T a = d.
    v = np.cross(d, a)
    c = float(d @ a)
    if c < -1.0 + 1e-12:  # opposite: rotate by π about any axis ⟂ d
        axis = _unit(np.cross(d, np.eye(3)[np.argmin(np.abs(d))])[None, :], np.eye(3)[0])[0]
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


class MPCTracker:
    """Role ``"tracker"``: MPC waypoint tracking with separation constraints (see the module docstring).

    ``MPCTracker(spec=None, mpc=None)``: settings come from ``mpc`` (an :class:`MPCSettings` or a mapping),
    else from ``spec.mpc`` when the spec carries one, else the defaults.

    Public counters: ``fallbacks`` (steps answered by the Lyapunov-barrier tracker), ``builds`` (problem
    constructions, 1 per process), ``solve_times`` (seconds per ``command`` call, the one-off build excluded),
    ``build_time`` (seconds), ``last_error`` (why the last call fell back; None when it did not),
    ``last_plan`` ((N+1, 3) world positions of the last accepted plan).
    """

    role = "tracker"

    def __init__(self, spec: object = None, mpc: MPCSettings | Mapping[str, Any] | None = None) -> None:
        if mpc is None:
            mpc = getattr(spec, "mpc", None)
        self.settings: MPCSettings = MPCSettings.from_mapping(mpc)
        self.spec = spec
        self.fallback = LyapunovBarrierTracker(spec)
        self.fallbacks = 0
        self.builds = 0
        self.build_time = 0.0
        self.solve_times: list[float] = []
        self.last_error: str | None = None
        self.last_plan: np.ndarray | None = None  # (N+1, 3) positions of the last accepted plan, world frame
        self.last_yaw_plan: np.ndarray | None = None  # (N+1,) yaw of the last accepted plan (unwrapped)
        self._reset_memory()
        self._solver = None
        try:  # built now, so a tracker that cannot be built is an error before the run starts
            self._build()
        except Exception as exc:  # noqa: BLE001 - e.g. a bad solver option
            raise SettingsError(f"the {self.settings.solver} problem cannot be built with these settings: "
                                f"{type(exc).__name__}: {exc}") from exc

    def counters(self) -> dict[str, int]:
        """Summed over agents into ``summary["controllers"]`` by the simulation."""
        return {"mpc_fallbacks": int(self.fallbacks)}

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_solver"] = None  # CasADi Functions do not pickle; rebuilt lazily where they run
        return state

    def __setstate__(self, state: dict) -> None:
        settings = state.get("settings")  # from a pickle or a checkpoint: validated like a scenario's table
        if not isinstance(settings, MPCSettings):
            raise SettingsError(f"mpc: the tracker's settings are a {type(settings).__name__}, not MPCSettings")
        MPCSettings(**{f.name: getattr(settings, f.name) for f in fields(MPCSettings)})
        self.__dict__.update(state)
        self._solver = None  # never a solver object from outside: rebuilt from the checked settings

    def _reset_memory(self) -> None:
        N = self.settings.horizon
        self._V = np.zeros((N, 3))  # previous plan's controls
        self._S = np.zeros(N)
        self._lam_g: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._have_plan = False
        self._prev_others: np.ndarray | None = None
        self._prev_time: float | None = None

    def reset(self) -> None:
        """Forget the warm start and the neighbour history (e.g. on a new waypoint or after a landing)."""
        self._reset_memory()

    # ------------------------------------------------------------------ building
    def _build(self) -> None:
        """Build the CasADi solver once (fixed horizon and neighbour count)."""
        import casadi as ca

        t0 = time.perf_counter()
        st = self.settings
        N, M, h = st.horizon, st.max_neighbours, st.dt
        P = ca.SX.sym("P", 3, N)  # p_1 .. p_N (p_0 = 0: the problem is centred on the agent)
        Y = ca.SX.sym("Y", 1, N)  # Ψ_1 .. Ψ_N relative to the current yaw
        V = ca.SX.sym("V", 3, N)  # v_0 .. v_{N-1}
        S = ca.SX.sym("S", 1, N)  # s_0 .. s_{N-1}
        x = ca.vertcat(ca.vec(P), ca.vec(Y), ca.vec(V), ca.vec(S))
        target = ca.SX.sym("target", 3)
        yaw_t = ca.SX.sym("yaw_t")
        yaw_on = ca.SX.sym("yaw_on")  # 1: steer yaw, 0: do not
        f = 0
        dyn = []
        for k in range(N):
            prev_p = P[:, k - 1] if k > 0 else ca.DM.zeros(3)
            prev_y = Y[0, k - 1] if k > 0 else 0
            dyn += [P[:, k] - prev_p - h * V[:, k], Y[0, k] - prev_y - h * S[0, k]]
            w = st.w_terminal if k == N - 1 else 1.0
            e = P[:, k] - target
            f += w * (st.w_position * ca.dot(e, e) + yaw_on * st.w_yaw * (Y[0, k] - yaw_t) ** 2)
            f += st.w_velocity * ca.dot(V[:, k], V[:, k]) + st.w_yaw_rate * S[0, k] ** 2
        g_dyn = ca.vertcat(*dyn)
        if st.solver == "osqp":
            Rb = ca.SX.sym("Rbox", 3, 3)
            nrm = ca.SX.sym("n", 3, M * N)  # normal of neighbour j at stage k: column j*N + k
            g_box = ca.vertcat(*[ca.mtimes(Rb, V[:, k]) for k in range(N)])
            g_sep = ca.vertcat(*[ca.dot(nrm[:, j * N + k], P[:, k]) for j in range(M) for k in range(N)])
            p = ca.vertcat(target, yaw_t, yaw_on, ca.vec(Rb), ca.vec(nrm))
            g = ca.vertcat(g_dyn, g_box, g_sep) if M else ca.vertcat(g_dyn, g_box)
            opts = _merge(_DEFAULT_OPTIONS["osqp"], check_solver_options("osqp", st.options()))
            solver = ca.qpsol("mpc_qp", "osqp", {"x": x, "p": p, "f": f, "g": g}, opts)
        else:
            pj = ca.SX.sym("pj", 3, M)
            vj = ca.SX.sym("vj", 3, M)
            g_speed = ca.vertcat(*[ca.dot(V[:, k], V[:, k]) for k in range(N)])
            sep = []
            for j in range(M):
                for k in range(N):
                    d = P[:, k] - (pj[:, j] + (k + 1) * h * vj[:, j])
                    sep.append(ca.dot(d, d))
            p = ca.vertcat(target, yaw_t, yaw_on, ca.vec(pj), ca.vec(vj))
            g = ca.vertcat(g_dyn, g_speed, *sep)
            opts = _merge(_DEFAULT_OPTIONS["ipopt"], check_solver_options("ipopt", st.options()))
            solver = ca.nlpsol("mpc_nlp", "ipopt", {"x": x, "p": p, "f": f, "g": g}, opts)
        self._solver = solver
        self._nx = int(x.numel())
        self._ng = int(g.numel())
        self.builds += 1
        self.build_time = time.perf_counter() - t0

    # ------------------------------------------------------------------ helpers
    def _neighbour_velocities(self, others: np.ndarray, now: float | None) -> np.ndarray:
        """Constant-velocity estimates (M, 3) from the previous call's positions; zero where unknown."""
        st = self.settings
        vel = np.zeros_like(others)
        prev = self._prev_others
        if not st.predict_neighbours or prev is None or len(prev) == 0 or len(others) == 0:
            return vel
        elapsed = st.call_dt if (now is None or self._prev_time is None) else now - self._prev_time
        if not (np.isfinite(elapsed) and elapsed > 0):
            return vel
        d = np.linalg.norm(others[:, None, :] - prev[None, :, :], axis=2)
        idx = np.argmin(d, axis=1)
        dmin = d[np.arange(len(others)), idx]
        ok = dmin <= st.neighbour_speed_max * elapsed
        vel[ok] = (others[ok] - prev[idx[ok]]) / elapsed
        return vel

    def _shifted_plan(self) -> tuple[np.ndarray, np.ndarray]:
        """Controls of the previous plan shifted by one step (last repeated), or zeros on the first call."""
        if not self._have_plan:
            N = self.settings.horizon
            return np.zeros((N, 3)), np.zeros(N)
        V = np.vstack([self._V[1:], self._V[-1:]])
        S = np.concatenate([self._S[1:], self._S[-1:]])
        return V, S

    # ------------------------------------------------------------------ the role
    def command(self, view: TrackerView) -> np.ndarray:
        """Body-frame (u, v, w, s); never NaN: a failed *solve* falls back to eq. 55–56 (counted in ``fallbacks``)."""
        if self._solver is None:  # unpickled: rebuild here (it built once already, with these settings)
            self._build()
        t0 = time.perf_counter()
        self.last_error = None
        try:
            out = self._solve(view)
        except Exception as exc:  # noqa: BLE001
            out = None
            reason = f"{type(exc).__name__}: {exc}"
        else:
            reason = (self.last_error or "solver failed or infeasible") if out is None else None
        if out is None:
            out = self._fallback(view, reason)
        self.solve_times.append(time.perf_counter() - t0)
        return out

    def _fallback(self, view: TrackerView, reason: str | None) -> np.ndarray:
        self.fallbacks += 1
        self.last_error = reason
        self._have_plan = False  # the plan is stale; warm start from rest next time
        self._lam_g = self._lam_x = None
        try:
            cmd = np.asarray(self.fallback.command(view), dtype=np.float64).reshape(4)
            if np.all(np.isfinite(cmd)):
                return cmd
            self.last_error = f"{reason}; barrier command not finite"
        except Exception as exc:  # noqa: BLE001
            self.last_error = f"{reason}; barrier tracker failed too: {type(exc).__name__}: {exc}"
        return np.zeros(4)  # hover: the only command that is always safe to issue

    def _solve(self, view: TrackerView) -> np.ndarray | None:
        st = self.settings
        N, M, h = st.horizon, st.max_neighbours, st.dt
        p0 = np.asarray(view.position, dtype=np.float64).reshape(3)
        yaw0 = float(view.yaw)
        target = np.asarray(view.target, dtype=np.float64).reshape(3) - p0
        u_max, rate = float(view.u_max), float(view.yaw_rate_max)
        steer = view.target_yaw is not None
        yaw_t = wrap_angle(float(view.target_yaw) - yaw0) if steer else 0.0  # unwrapped: Ψ_* − Ψ in (−π, π]

        others_w = np.asarray(view.others, dtype=np.float64).reshape(-1, 3)
        r_others_all = np.broadcast_to(np.asarray(view.r_others, dtype=np.float64), (len(others_w),))
        now = getattr(view, "time", None)
        vel_all = self._neighbour_velocities(others_w, now)
        if not st.predict_neighbours:
            vel_all[:] = 0.0
        # remember this call's neighbours (all of them) for the next finite difference
        self._prev_others, self._prev_time = others_w.copy(), (None if now is None else float(now))

        # nearest M neighbours into the fixed slots; the rest are padded far away and disabled
        order = np.argsort(np.linalg.norm(others_w - p0, axis=1))[:M]
        m = len(order)
        rel = np.zeros((M, 3))
        rel[:, 0] = _FAR
        vel = np.zeros((M, 3))
        rho = np.zeros(M)
        rel[:m] = others_w[order] - p0
        vel[:m] = vel_all[order]
        rho[:m] = float(view.r_self) + r_others_all[order] + st.margin
        steps = np.arange(1, N + 1, dtype=np.float64)
        pred = rel[:, None, :] + steps[None, :, None] * h * vel[:, None, :]  # (M, N, 3) p_j,k, k = 1..N

        V0, S0 = self._shifted_plan()
        V0 = np.clip(V0, -u_max, u_max)
        S0 = np.clip(S0, -rate, rate)
        P0 = np.cumsum(h * V0, axis=0)  # shifted plan re-integrated from the current position
        Y0 = np.cumsum(h * S0)
        x0 = np.concatenate([P0.reshape(-1), Y0, V0.reshape(-1), S0])
        if st.solver == "ipopt" and m and st.deadlock_tilt > 0:
            # symmetry breaker: a head-on, exactly collinear start is a saddle the NLP cannot leave
            # (IPOPT's iterates stay on the line); nudge the initial positions towards the right
            right = _unit(np.cross(target, [0.0, 0.0, 1.0])[None, :], np.array([0.0, -1.0, 0.0]))[0]
            x0[:3 * N] += (st.deadlock_tilt * 0.1 * steps[:, None] / N * right[None, :]).reshape(-1)

        lbx = np.full(self._nx, -np.inf)
        ubx = np.full(self._nx, np.inf)
        lbx[-N:], ubx[-N:] = -rate, rate  # |s_k| ≤ yaw_rate_max
        lbx[4 * N:7 * N], ubx[4 * N:7 * N] = -u_max, u_max  # redundant with the speed constraint, helps OSQP
        if not steer:
            lbx[-N:] = ubx[-N:] = 0.0
        n_dyn = 4 * N
        lbg = np.zeros(self._ng)
        ubg = np.zeros(self._ng)
        if st.solver == "osqp":
            R = _diagonal_frame(target)
            c = u_max / math.sqrt(3.0)  # inscribed cube of the ball |v| ≤ U_max
            lbg[n_dyn:n_dyn + 3 * N], ubg[n_dyn:n_dyn + 3 * N] = -c, c
            # linearisation points: the shifted plan p̄_k, k = 1..N (at rest on the first call)
            diff = P0[None, :, :] - pred  # (M, N, 3) p̄_k − p_j,k
            away = _unit(-pred, np.array([-1.0, 0.0, 0.0]))  # from neighbour to the agent's current position
            nrm = _unit(diff, away)
            if st.deadlock_tilt > 0 and m:
                to_t = target[None, None, :] - P0[None, :, :]  # (1, N, 3)
                ahead = np.einsum("mkc,mkc->mk", -diff, np.broadcast_to(to_t, diff.shape)) > 0
                right = np.cross(np.broadcast_to(to_t, diff.shape), np.array([0.0, 0.0, 1.0]))
                right = right - np.einsum("mkc,mkc->mk", right, nrm)[..., None] * nrm
                right = _unit(right, np.zeros(3))
                tilted = _unit(nrm + math.tan(st.deadlock_tilt) * right, nrm)
                nrm = np.where(ahead[..., None], tilted, nrm)
            lo = rho[:, None] + np.einsum("mkc,mkc->mk", nrm, pred)  # n·p_k ≥ ρ + n·p_j,k
            lo[m:] = -np.inf
            lbg[n_dyn + 3 * N:] = lo.reshape(-1)
            ubg[n_dyn + 3 * N:] = np.inf
            # columns of nrm in the problem: j*N + k
            par = np.concatenate([target, [yaw_t, 1.0 if steer else 0.0], R.T.reshape(-1),
                                  nrm.reshape(M * N, 3).reshape(-1)])
        else:
            lbg[n_dyn:n_dyn + N], ubg[n_dyn:n_dyn + N] = -np.inf, u_max ** 2
            lo = np.repeat((rho ** 2)[:, None], N, axis=1)
            lo[m:] = -np.inf
            lbg[n_dyn + N:] = lo.reshape(-1)
            ubg[n_dyn + N:] = np.inf
            par = np.concatenate([target, [yaw_t, 1.0 if steer else 0.0], rel.reshape(-1), vel.reshape(-1)])

        args = dict(x0=x0, p=par, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        if self._lam_g is not None:
            args["lam_g0"] = self._lam_g
            args["lam_x0"] = self._lam_x
        sol = self._solver(**args)
        stats = self._solver.stats()
        ok = bool(stats.get("success", False))
        # a loosely converged answer is still usable: only its first step is flown, and that step is checked
        # below against the true separation and projected onto the speed bound
        ok = ok or stats.get("return_status") in (_IPOPT_OK if st.solver == "ipopt" else _OSQP_OK)
        xs = np.asarray(sol["x"], dtype=np.float64).reshape(-1)
        if not ok or not np.all(np.isfinite(xs)):
            self.last_error = f"solver status {stats.get('return_status')!r}"
            return None
        P = xs[:3 * N].reshape(N, 3)
        Y = xs[3 * N:4 * N]
        V = xs[4 * N:7 * N].reshape(N, 3)
        S = xs[7 * N:]
        v0 = V[0].copy()
        speed = float(np.linalg.norm(v0))
        if speed > u_max:  # solver tolerance (≤ ~1e-3) only: project back onto the ball
            v0 *= u_max / speed
        s0 = float(np.clip(S[0], -rate, rate)) if steer else 0.0
        # the true (unlinearised, margin-free) separation must hold after the first step
        if m:
            p1 = h * v0
            d1 = np.linalg.norm(p1[None, :] - pred[:m, 0, :], axis=1)
            need = rho[:m] - st.margin
            if np.any(d1 < need - 1e-6):
                self.last_error = "first step violates separation"
                return None
        self._V, self._S, self._have_plan = V, S, True
        self._lam_g = np.asarray(sol["lam_g"], dtype=np.float64).reshape(-1)
        self._lam_x = np.asarray(sol["lam_x"], dtype=np.float64).reshape(-1)
        if not (np.all(np.isfinite(self._lam_g)) and np.all(np.isfinite(self._lam_x))):
            self._lam_g = self._lam_x = None
        self.last_plan = np.vstack([p0, p0 + P])
        self.last_yaw_plan = np.concatenate([[yaw0], yaw0 + Y])
        body = rotation(float(view.roll), float(view.pitch), yaw0).T @ v0  # R_1^{-1} = R_1^T
        cmd = np.array([body[0], body[1], body[2], s0])
        return cmd if np.all(np.isfinite(cmd)) else None
