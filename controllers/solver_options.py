"""The CasADi options a scenario (or a checkpoint) may hand the MPC plug-in: an allow-list, per solver.

CasADi options are not only numbers: ``jit = true, compiler = "shell", jit_options = {compiler = ...}``
compiles generated code with a command of the caller's choice, ``output_file`` / ``option_file_name``
make IPOPT open files, ``hsllib`` / ``pardisolib`` / some ``linear_solver`` values load shared
libraries. A scenario file is data that researchers share, so only the keys below reach CasADi, each
with a type and range; anything else is refused at load time (a :class:`SettingsError` naming the key).

``ALLOWED[solver]`` is the table for ``casadi.qpsol(..., "osqp", ...)`` ("osqp") and
``casadi.nlpsol(..., "ipopt", ...)`` ("ipopt"); a nested table (the solver's own options) is a dict
of the same form. README "Security notes" lists the same keys.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from taichi_cov.errors import SettingsError


@dataclass(frozen=True)
class Flag:
    """A bool (TOML true/false)."""

    def check(self, v: Any) -> str | None:
        return None if isinstance(v, bool) else "must be true or false"

    def example(self) -> Any:
        return False  # (True for "verbose" would only print)


@dataclass(frozen=True)
class Int:
    lo: int = 0
    hi: int = 10 ** 9

    def check(self, v: Any) -> str | None:
        ok = isinstance(v, int) and not isinstance(v, bool) and self.lo <= v <= self.hi
        return None if ok else f"must be an integer in [{self.lo}, {self.hi}]"

    def example(self) -> Any:
        return max(self.lo, min(self.hi, 50))


@dataclass(frozen=True)
class Real:
    lo: float = 0.0  #: exclusive lower bound (a value must be > lo)
    hi: float = 1e12

    def check(self, v: Any) -> str | None:
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and self.lo < v <= self.hi
        return None if ok else f"must be a finite number in ({self.lo:g}, {self.hi:g}]"

    def example(self) -> Any:
        return min(self.hi, max(self.lo + 1e-3, 1e-3)) if self.hi < 1 else max(self.lo + 1e-3, 1e-3)


@dataclass(frozen=True)
class Choice:
    values: tuple[str, ...]

    def check(self, v: Any) -> str | None:
        return None if isinstance(v, str) and v in self.values else f"must be one of {', '.join(map(repr, self.values))}"

    def example(self) -> Any:
        return self.values[0]


YES_NO = Choice(("yes", "no"))
TOL = Real(0.0, 1e6)

_OSQP = {
    "verbose": Flag(), "eps_abs": TOL, "eps_rel": TOL, "eps_prim_inf": TOL, "eps_dual_inf": TOL,
    "max_iter": Int(1), "polish": Flag(), "polish_refine_iter": Int(0, 1000), "rho": Real(0.0, 1e6),
    "sigma": Real(0.0, 1e6), "alpha": Real(0.0, 1.999), "adaptive_rho": Flag(), "adaptive_rho_interval": Int(0),
    "adaptive_rho_tolerance": Real(1.0, 1e6), "scaling": Int(0, 100),
    "scaled_termination": Flag(), "check_termination": Int(0), "delta": Real(0.0, 1.0),
}
_IPOPT = {
    "print_level": Int(0, 12), "sb": YES_NO, "max_iter": Int(0), "max_cpu_time": Real(0.0, 1e6),
    "tol": TOL, "acceptable_tol": TOL, "acceptable_iter": Int(0), "acceptable_obj_change_tol": TOL,
    "acceptable_constr_viol_tol": TOL, "acceptable_dual_inf_tol": TOL, "acceptable_compl_inf_tol": TOL,
    "constr_viol_tol": TOL, "dual_inf_tol": TOL, "compl_inf_tol": TOL,
    "mu_init": Real(0.0, 1e6), "mu_strategy": Choice(("monotone", "adaptive")),
    "warm_start_init_point": YES_NO, "warm_start_bound_push": Real(0.0, 0.5), "warm_start_bound_frac": Real(0.0, 0.5),
    "warm_start_mult_bound_push": Real(0.0, 1e6), "warm_start_slack_bound_push": Real(0.0, 0.5),
    "warm_start_slack_bound_frac": Real(0.0, 0.5), "bound_push": Real(0.0, 0.5), "bound_frac": Real(0.0, 0.5),
    "hessian_approximation": Choice(("exact", "limited-memory")), "limited_memory_max_history": Int(0, 1000),
    "nlp_scaling_method": Choice(("gradient-based", "none")), "honor_original_bounds": YES_NO,
    "linear_solver": Choice(("mumps",)),  # the others (ma27, pardiso, spral, ...) load shared libraries
    "print_frequency_iter": Int(1),
}
#: per solver: the top-level options of casadi.qpsol / casadi.nlpsol, nested tables for the solver's own
ALLOWED: dict[str, dict[str, Any]] = {
    "osqp": {"error_on_fail": Flag(), "warm_start_primal": Flag(), "warm_start_dual": Flag(),
             "print_time": Flag(), "verbose": Flag(), "osqp": _OSQP},
    "ipopt": {"error_on_fail": Flag(), "print_time": Flag(), "verbose": Flag(), "calc_lam_p": Flag(),
              "calc_lam_x": Flag(), "bound_consistency": Flag(), "warn_initial_bounds": Flag(), "ipopt": _IPOPT},
}
#: keys refused with their reason wherever they appear (the rest of what is not allowed: "not allowed")
REFUSED = {
    "jit": "compiles generated code with an external command",
    "compiler": "names the command that compiles generated code",
    "jit_options": "options of the external compiler command",
    "jit_name": "names the files the compiler writes", "jit_temp_suffix": "compiler files",
    "jit_cleanup": "compiler files", "jit_serialize": "compiler files",
    "output_file": "opens a file for writing", "option_file_name": "reads options from a file",
    "hsllib": "loads a shared library", "pardisolib": "loads a shared library",
    "dump": "writes files", "dump_dir": "writes files", "dump_in": "writes files", "dump_out": "writes files",
    "iteration_callback": "calls a Python object",
}


def check_solver_options(solver: str, options: Any, where: str = "mpc.solver_options") -> dict:
    """``options`` (a dict, nested dicts for the solver's own table) checked against ``ALLOWED[solver]``.

    Returns a plain copy; raises :class:`SettingsError` naming the first key that is refused, unknown or
    of the wrong type (refusing a dangerous key even where an unknown key would also be refused)."""
    if solver not in ALLOWED:
        raise SettingsError(f"mpc.solver = {solver!r}: has no option allow-list (one of {', '.join(ALLOWED)})")
    return _check_table(ALLOWED[solver], options, where, solver)


def _check_table(table: Mapping[str, Any], options: Any, where: str, solver: str) -> dict:
    if not isinstance(options, Mapping):
        raise SettingsError(f"{where} = {options!r}: must be a table of solver options")
    out = {}
    for key in options:
        if not isinstance(key, str):
            raise SettingsError(f"{where}: option name {key!r} is not a string")
    first = [k for k in REFUSED if k in options]  # dangerous keys first, in REFUSED's order (jit before compiler)
    for key in first + [k for k in options if k not in REFUSED]:
        bad = REFUSED.get(key) or _risky(key)
        if bad:
            raise SettingsError(f"{where}.{key}: refused ({bad}); solver options are data, never code, files "
                                "or libraries (README: Security notes)")
    for key, value in options.items():
        spec = table.get(key)
        if spec is None:
            raise SettingsError(f"{where}.{key}: not an allowed {solver} option (allowed: {', '.join(sorted(table))})")
        if isinstance(spec, dict):
            out[key] = _check_table(spec, value, f"{where}.{key}", solver)
            continue
        why = spec.check(value)
        if why:
            raise SettingsError(f"{where}.{key} = {value!r}: {why}")
        out[key] = value
    return out


def _risky(key: str) -> str | None:
    """A reason for a key whose name says it compiles, loads or opens something (not in REFUSED by name)."""
    k = key.lower()
    for word, why in (("jit", "compiles code"), ("compiler", "compiles code"), ("file", "opens a file"),
                      ("lib", "loads a library"), ("plugin", "loads a plug-in"), ("dump", "writes files"),
                      ("callback", "calls code"), ("path", "opens a file"), ("dir", "uses a folder")):
        if word in k:
            return why
    return None
