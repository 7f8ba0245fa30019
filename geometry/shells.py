"""Energy-aware partition of D into nested shells around the charging station (paper §3.1.3).

The power-critical agent i_cr keeps the inner ball of radius R_cr (eq. 30); the other N - 1
agents get shells of equal volume between R_cr and R_D (eq. 33-36), the outermost to the agent
with the most charge.

"Radius" is measured by a per-domain shell norm rho(p):

* hemisphere: the Euclidean norm |p|, so shells are the paper's hemispherical shells;
* cuboid (lx, ly, lz): rho(p) = max(|x| lz / (lx/2), |y| lz / (ly/2), |z|). Its level sets are
  boxes similar to the domain standing on the floor (the infinity-norm shells of the paper's
  experiment, §4.1), R_D = lz, and the sub-box {rho <= r} has volume lx ly lz (r / lz)^3 --
  proportional to r^3 exactly as for a hemisphere, so eq. 33-36 apply unchanged;
* mesh and box union (``geometry.boxes``): the Euclidean norm with R_D the largest vertex distance from O. Eq. 35-36 then give
  equal-volume *hemispherical* shells, which are equal-volume pieces of the mesh only where the
  mesh looks like a hemisphere about O (a documented approximation).

Eq. 36 as printed subtracts (R_{rho-1}^3 - R_cr^3)/(N - 1) at every step, which shrinks the
shells geometrically and contradicts the equal-volume requirement eq. 34 that it is meant to
solve (and Theorem 4's R_{N-2} = R_D / (N-1)^(1/3) for R_cr = 0). We implement eq. 34 exactly:
R_rho^3 = R_{rho-1}^3 - (R_D^3 - R_cr^3)/(N - 1), which is eq. 35 for rho = 1.
"""
from __future__ import annotations

import math

import numpy as np
import trimesh

from . import portable as pm

from .boxes import BoxUnion
from .domains import Cuboid, Domain, Hemisphere, MeshDomain, _as_points, _box_dome, _close_shell, _close_solid, _hemisphere_dome

__all__ = [
    "shell_norm",
    "shell_scale",
    "shell_norm_bounds",
    "domain_radius",
    "critical_radius",
    "shell_radii",
    "subdomain_bounds",
    "subdomain_index",
    "shell_mesh",
]


def shell_norm(domain: Domain, points: np.ndarray) -> np.ndarray:
    """rho(p) for each point, shape ``(n,)``: the radius-like coordinate whose level sets are the shells."""
    p = _as_points(points)
    if isinstance(domain, Cuboid):
        hx, hy, lz = domain.half
        # Axis-scaled infinity norm: boxes similar to the domain (paper §4.1).
        return np.maximum.reduce([np.abs(p[:, 0]) * (lz / hx), np.abs(p[:, 1]) * (lz / hy), np.abs(p[:, 2])])
    if isinstance(domain, (Hemisphere, MeshDomain, BoxUnion)):
        return np.linalg.norm(p, axis=1)
    raise TypeError(f"no shell norm for domain type {type(domain).__name__}")


def shell_scale(domain: Domain) -> "np.ndarray | None":
    """The per-axis factors s with ``shell_norm(p) = max_k |p_k| s_k`` (cuboid), or None where the shell norm
    is Euclidean (hemisphere, mesh): the form the coverage kernel's shell masks take."""
    if isinstance(domain, Cuboid):
        hx, hy, lz = domain.half
        return np.array([lz / hx, lz / hy, 1.0])
    if isinstance(domain, (Hemisphere, MeshDomain, BoxUnion)):
        return None
    raise TypeError(f"no shell norm for domain type {type(domain).__name__}")


def shell_norm_bounds(domain: Domain, lo: np.ndarray, hi: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
    """Bounds on rho over axis-aligned boxes [lo, hi] ((n, 3) each): (min, max), each ``(n,)``.

    Exact up to rounding: widen by a few ulps before testing a shell against them.
    """
    lo, hi = _as_points(lo), _as_points(hi)
    near = np.where(lo > 0, lo, np.where(hi < 0, -hi, 0.0))  # the box point closest to each coordinate plane
    far = np.maximum(np.abs(lo), np.abs(hi))
    s = shell_scale(domain)
    if s is None:  # Euclidean
        return np.linalg.norm(near, axis=1), np.linalg.norm(far, axis=1)
    return (near * s).max(axis=1), (far * s).max(axis=1)  # max_k |p_k| s_k: each axis on its own


def domain_radius(domain: Domain) -> float:
    """R_D measured in ``shell_norm``: the smallest r with the whole domain in {rho <= r}."""
    if isinstance(domain, Hemisphere):
        return domain.radius
    if isinstance(domain, Cuboid):
        return float(domain.size[2])
    if isinstance(domain, MeshDomain):
        return float(np.linalg.norm(domain.mesh.vertices, axis=1).max())
    if isinstance(domain, BoxUnion):
        corners = np.stack([np.where(np.array([(k >> d) & 1 for d in range(3)], bool), domain.hi, domain.lo)
                            for k in range(8)])
        return float(np.linalg.norm(corners, axis=-1).max())
    raise TypeError(f"no domain radius for domain type {type(domain).__name__}")


def _check_radii(R_D: float, R_cr: float, N: int) -> tuple[float, float, int]:
    if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 2:
        raise ValueError(f"N (number of agents) must be an integer >= 2, got {N!r}")
    R_D = float(R_D)
    if not math.isfinite(R_D) or R_D <= 0:
        raise ValueError(f"R_D must be a finite number > 0, got {R_D!r}")
    R_cr = float(R_cr)
    if not math.isfinite(R_cr) or not 0.0 <= R_cr < R_D:
        raise ValueError(f"R_cr must be in [0, R_D) = [0, {R_D:g}), got {R_cr!r}")
    return R_D, R_cr, int(N)


def critical_radius(R_D: float, N: int, kappa: float, V: float, V_co: float) -> float:
    """Operating range of the power-critical agent, eq. 30; never more than 1/N of D's volume."""
    R_D, _, N = _check_radii(R_D, 0.0, N)
    if not (math.isfinite(kappa) and kappa > 0):
        raise ValueError(f"kappa must be a finite number > 0, got {kappa!r}")
    # eq. 30: R_cr = min((R_D^3 / N)^(1/3), kappa (V - V_co)), clipped at 0 below cutoff.
    return float(max(0.0, min(float(pm.cbrt(R_D * R_D * R_D / N)), kappa * (V - V_co))))


def shell_radii(R_D: float, R_cr: float, N: int) -> np.ndarray:
    """[R_1, ..., R_{N-2}]: inner radii of the equal-volume shells D_1 .. D_{N-2} (eq. 34-36).

    Strictly decreasing from below R_D to above R_cr; empty for N = 2 (one shell, R_cr..R_D).
    """
    R_D, R_cr, N = _check_radii(R_D, R_cr, N)
    step = (R_D * R_D * R_D - R_cr * R_cr * R_cr) / (N - 1)  # eq. 33-34: each shell holds V_rem / (N - 1)
    rho = np.arange(1, N - 1, dtype=np.float64)
    # eq. 35 (rho = 1) and eq. 36 read as eq. 34 requires: R_rho^3 = R_D^3 - rho * step.
    return pm.cbrt(R_D * R_D * R_D - rho * step)


def subdomain_bounds(R_D: float, R_cr: float, N: int) -> list[tuple[float, float]]:
    """(inner, outer) in shell norm for D_1 .. D_{N-1} from the outside in, then (0, R_cr) for i_cr.

    Length N: entry ell - 1 is shell D_ell; the last is the critical agent's ball D_{i_cr}.
    """
    R_D, R_cr, N = _check_radii(R_D, R_cr, N)
    edges = np.concatenate([[R_D], shell_radii(R_D, R_cr, N), [R_cr]])
    out = [(float(edges[k + 1]), float(edges[k])) for k in range(N - 1)]
    out.append((0.0, R_cr))
    return out


def subdomain_index(rho: np.ndarray, bounds: list[tuple[float, float]]) -> np.ndarray:
    """Which subdomain each shell-norm value falls in: 0 .. N-2 for D_1 .. D_{N-1}, N-1 for the
    critical ball (closed, as B-bar in eq. 29), -1 beyond the outermost radius.

    Shells are half-open (inner, outer], so every point of D belongs to exactly one subdomain,
    which is what the masks M_2 (eq. 29) and M_3 (eq. 38) need.
    """
    r = np.asarray(rho, dtype=np.float64)
    outer = np.array([b[1] for b in bounds[:-1]])  # decreasing
    R_cr = bounds[-1][1]
    # number of shell outer radii that r does not exceed, minus one, is the shell index
    idx = np.searchsorted(-outer, -r, side="right") - 1
    idx = np.where(r <= R_cr, len(bounds) - 1, idx)
    return np.where(r > outer[0], -1, idx).astype(np.int64)


def shell_mesh(domain: Domain, inner: float, outer: float, resolution: int = 96) -> trimesh.Trimesh:
    """A closed mesh of the shell {inner < rho <= outer} for export and plots (inner = 0: a solid).

    Hemisphere: outer and inner half spheres joined by the ground annulus. Cuboid: the two similar
    boxes joined by the floor ring. Mesh domain: the Euclidean shell itself -- hemispherical if the
    mesh stays above the ground, spherical otherwise -- not clipped to the mesh (no boolean engine
    is a dependency); overlay it on ``domain.to_trimesh()``.
    """
    inner, outer = float(inner), float(outer)
    if not (math.isfinite(outer) and outer > 0):
        raise ValueError(f"outer must be a finite number > 0, got {outer!r}")
    if not (math.isfinite(inner) and 0 <= inner < outer):
        raise ValueError(f"inner must be in [0, outer) = [0, {outer:g}), got {inner!r}")
    if isinstance(domain, Cuboid):
        hx, hy, lz = domain.half

        def dome(r: float):
            return _box_dome(r * hx / lz, r * hy / lz, r)

    elif isinstance(domain, Hemisphere) or (isinstance(domain, (MeshDomain, BoxUnion))
                                            and domain.bounds[0][2] >= -1e-9 * outer):

        def dome(r: float):
            return _hemisphere_dome(r, resolution)

    elif isinstance(domain, (MeshDomain, BoxUnion)):
        sub = max(2, int(round(math.log(max(resolution, 8) / 8.0, 2))) + 1)
        out = trimesh.creation.icosphere(subdivisions=sub, radius=outer)
        if inner == 0:
            return out
        inside = trimesh.creation.icosphere(subdivisions=sub, radius=inner)
        inside.invert()
        return trimesh.util.concatenate([out, inside])
    else:
        raise TypeError(f"no shell mesh for domain type {type(domain).__name__}")
    if inner == 0:
        return _close_solid(dome(outer))
    return _close_shell(dome(outer), dome(inner))
