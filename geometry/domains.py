"""The surveyed volume D: a hemisphere (the paper's domain), a cuboid (the paper's experiment) or a user mesh.

Every kind answers the same questions -- which points are inside, bounds, volume, a watertight
mesh, a voxel grid, a projection back inside -- so the rest of the project never branches on the
shape. The charging station O sits at the origin on the ground plane z = 0 (paper §2.1, §2.2).

Only NumPy and trimesh are used; nothing happens at import time.
"""
from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence, Union

import numpy as np
import trimesh

from . import portable as pm

from .grid import Grid

__all__ = ["Domain", "Hemisphere", "Cuboid", "MeshDomain", "SpacingLike"]

SpacingLike = Union[float, Sequence[float], np.ndarray]

_CHUNK = 1 << 16  # points per contains() call when building a mask
_PLANE_CHUNK = 1 << 21  # points per batch of x planes when building a mask
#: |p|² by broadcasting is within a few ulps of contains()'s einsum; points within this relative band of R_D² are
#: asked of contains() itself, so the mask is contains()'s booleans exactly (README deviation 113)
_BAND = 1e-9


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1 and p.shape[0] == 3:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {np.shape(points)}")
    return p


def _positive(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def _as_spacing(spacing: SpacingLike) -> np.ndarray:
    h = np.asarray(spacing, dtype=np.float64)
    if h.ndim == 0:
        h = np.full(3, float(h))
    if h.shape != (3,) or not np.all(np.isfinite(h)) or np.any(h <= 0):
        raise ValueError(f"spacing must be a finite number > 0 or three of them, got {spacing!r}")
    return h


def _check_margin(margin: float, upper: float, what: str) -> float:
    m = float(margin)
    if not math.isfinite(m) or m < 0.0 or m >= upper:
        raise ValueError(f"margin must be in [0, {upper:g}) for {what}, got {margin!r}")
    return m


# --------------------------------------------------------------------------------------------
# Mesh builders. A "dome" is a surface open at z = 0, faces oriented away from the enclosed
# volume, whose boundary loop (on z = 0) runs counter-clockwise seen from +z. Closing a dome with
# a disc gives a solid; stitching an outer dome to a flipped inner dome gives a shell. shells.py
# reuses these so a shell and its domain are tessellated the same way.
# --------------------------------------------------------------------------------------------
Dome = tuple[np.ndarray, np.ndarray, np.ndarray]  # vertices (n,3), faces (m,3), loop indices (k,)


def _hemisphere_dome(radius: float, resolution: int) -> Dome:
    """Upper half of a UV sphere: ``resolution`` segments around, ``resolution // 4`` rings."""
    n_az = max(8, int(resolution))
    n_pol = max(2, n_az // 4)
    phi = 2.0 * np.pi * np.arange(n_az) / n_az
    theta = np.pi / 2 - np.arange(n_pol) * (np.pi / 2) / n_pol  # ring 0 is the equator
    (st, ct), (sphi, cphi) = pm.sincos(theta), pm.sincos(phi)  # the same bits everywhere (issue 34)
    st, ct = st[:, None], ct[:, None]
    rings = np.stack([st * cphi, st * sphi, np.broadcast_to(ct, (n_pol, n_az))], axis=-1)
    vertices = np.vstack([rings.reshape(-1, 3), [[0.0, 0.0, 1.0]]]) * radius
    vertices[:n_az, 2] = 0.0  # equator exactly on the ground plane
    idx = np.arange(n_pol * n_az).reshape(n_pol, n_az)
    nxt = np.roll(idx, -1, axis=1)
    lo, lo1, up, up1 = idx[:-1], nxt[:-1], idx[1:], nxt[1:]
    quads = np.concatenate([np.stack([lo, lo1, up1], -1).reshape(-1, 3), np.stack([lo, up1, up], -1).reshape(-1, 3)])
    pole = n_pol * n_az
    cap = np.stack([idx[-1], nxt[-1], np.full(n_az, pole)], -1)
    return vertices, np.concatenate([quads, cap]).astype(np.int64), idx[0].copy()


def _box_dome(half_x: float, half_y: float, height: float) -> Dome:
    """Top and four sides of the box [-half_x, half_x] x [-half_y, half_y] x [0, height]."""
    xy = np.array([[-half_x, -half_y], [half_x, -half_y], [half_x, half_y], [-half_x, half_y]])
    vertices = np.vstack([np.c_[xy, np.zeros(4)], np.c_[xy, np.full(4, height)]])
    b, t = np.arange(4), np.arange(4, 8)
    b1, t1 = np.roll(b, -1), np.roll(t, -1)
    sides = np.concatenate([np.stack([b, b1, t1], -1), np.stack([b, t1, t], -1)])
    top = np.array([[4, 5, 6], [4, 6, 7]])
    return vertices, np.concatenate([sides, top]).astype(np.int64), b.copy()


def _close_solid(dome: Dome) -> trimesh.Trimesh:
    """Close a dome with a fan disc on z = 0 (normals -z) around the origin."""
    v, f, loop = dome
    c = len(v)
    disc = np.stack([np.full(len(loop), c), np.roll(loop, -1), loop], -1)
    return trimesh.Trimesh(np.vstack([v, [[0.0, 0.0, 0.0]]]), np.concatenate([f, disc]), process=False)


def _close_shell(outer: Dome, inner: Dome) -> trimesh.Trimesh:
    """Outer dome, inner dome turned inside out, and the ground annulus between their loops."""
    vo, fo, lo = outer
    vi, fi, li = inner
    if len(lo) != len(li):
        raise ValueError("outer and inner domes must have the same boundary loop length")
    off = len(vo)
    li = li + off
    fi = fi[:, ::-1] + off
    lo1, li1 = np.roll(lo, -1), np.roll(li, -1)
    ring = np.concatenate([np.stack([lo1, lo, li], -1), np.stack([lo1, li, li1], -1)])
    return trimesh.Trimesh(np.vstack([vo, vi]), np.concatenate([fo, fi, ring]), process=False)


def _write_mesh(mesh: trimesh.Trimesh, path: str | os.PathLike, overwrite: bool) -> Path:
    path = Path(path)
    file_type = path.suffix.lstrip(".").lower()
    if not file_type:
        raise ValueError(f"cannot export to {str(path)!r}: the file name needs an extension such as .stl, .obj or .ply")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{str(path)!r} exists; pass overwrite=True to replace it")
    try:
        data = mesh.export(file_type=file_type)
    except Exception as exc:  # trimesh raises ValueError/KeyError for unknown formats
        raise ValueError(f"cannot export to {str(path)!r}: trimesh does not write {file_type!r} ({exc})") from exc
    if isinstance(data, str):
        data = data.encode("utf-8")
    with open(path, "wb" if overwrite else "xb") as fh:  # "xb": no race with another writer
        fh.write(data)
    return path


class Domain(ABC):
    """What every domain kind provides. Points are ``(n, 3)`` arrays in metres, O at the origin."""

    @abstractmethod
    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``(n,)``: which points lie in the closed domain."""

    @property
    @abstractmethod
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``: the axis-aligned bounding box of the domain."""

    @property
    @abstractmethod
    def volume(self) -> float:
        """Volume of the domain in cubic metres."""

    @abstractmethod
    def to_trimesh(self) -> trimesh.Trimesh:
        """A watertight mesh of the domain, for export, plots and mesh tests."""

    @abstractmethod
    def clamp(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Project points into the domain shrunk by ``margin`` (points already there stay put)."""

    @abstractmethod
    def describe(self) -> str:
        """One line for logs and reports."""

    def make_grid(self, spacing: SpacingLike) -> Grid:
        """Voxel grid over the bounds: origin = lo, shape = ceil((hi - lo) / spacing), mask = contains(centres).

        The grid starts exactly at the lower corner so that the cube grid of §3.2 (which starts
        there too) and the voxels share one lattice.
        """
        h = _as_spacing(spacing)
        lo, hi = self.bounds
        shape = tuple(int(n) for n in np.maximum(1, np.ceil((hi - lo) / h - 1e-9)))
        # a few x planes at a time (about _CHUNK points, or _PLANE_CHUNK where a domain classifies whole planes):
        # the only box-sized array is the mask (1 B per voxel; README deviation 113)
        mask = np.empty(shape, dtype=bool)
        x, y, z = (lo[d] + (np.arange(shape[d]) + 0.5) * h[d] for d in range(3))
        per = max(1, _PLANE_CHUNK // (shape[1] * shape[2]))
        for i in range(0, shape[0], per):
            mask[i : i + per] = self._planes_mask(x[i : i + per], y, z)
        return Grid(lo, h, mask)

    def _planes_mask(self, xs: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``contains`` of every point of the x planes ``xs`` × ``y`` × ``z``, (len(xs), len(y), len(z)) bool; this
        generic form asks :meth:`contains` about _CHUNK points at a time (a kind may answer whole planes at once,
        giving the same booleans)."""
        yz = np.stack(np.meshgrid(y, z, indexing="ij"), axis=-1).reshape(-1, 2)
        out = np.empty((len(xs), len(y), len(z)), dtype=bool)
        per = max(1, _CHUNK // len(yz))
        for i in range(0, len(xs), per):
            part = xs[i : i + per]
            pts = np.empty((len(part), len(yz), 3))
            pts[:, :, 0] = part[:, None]
            pts[:, :, 1:] = yz[None]
            pts = pts.reshape(-1, 3)
            out[i : i + per] = np.concatenate([self.contains(pts[a : a + _CHUNK]) for a in range(0, len(pts), _CHUNK)]
                                              ).reshape(len(part), len(y), len(z))
        return out

    def export(self, path: str | os.PathLike, overwrite: bool = False) -> Path:
        """Write ``to_trimesh()`` to ``path`` in the format its extension names (.stl, .obj, .ply, ...).

        Refuses to replace an existing file (FileExistsError) unless ``overwrite=True``.
        """
        return _write_mesh(self.to_trimesh(), path, overwrite)


@dataclass(frozen=True)
class Hemisphere(Domain):
    """The paper's domain {p : |p| <= R_D, z >= 0}: flat face on the ground, centred on O (§2.1)."""

    radius: float  # R_D, metres

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius", _positive("Hemisphere.radius", self.radius))

    def contains(self, points: np.ndarray) -> np.ndarray:
        p = _as_points(points)
        return (np.einsum("ij,ij->i", p, p) <= self.radius**2) & (p[:, 2] >= 0.0)

    def _planes_mask(self, xs: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """:meth:`contains` of whole x planes (same booleans, ~20× faster): per (x, y) column the z range inside is
        found from z² against R_D² − x² − y² (z ascending, ≥ 0, as a grid's centres are); the few voxels within a
        relative _BAND of the sphere, where that order of the sums might round otherwise, are asked of
        :meth:`contains` itself."""
        if len(z) == 0 or z[0] < 0.0 or np.any(np.diff(z) < 0):
            return super()._planes_mask(xs, y, z)
        r2 = self.radius**2
        z2 = z * z
        t = r2 - ((xs * xs)[:, None] + (y * y)[None, :])  # (len(xs), len(y)): z² up to t is inside
        k_in = np.searchsorted(z2, t - _BAND * r2, side="right")  # z² ≤ t − band: surely inside
        k_out = np.searchsorted(z2, t + _BAND * r2, side="right")  # z² > t + band: surely outside
        out = np.arange(len(z))[None, None, :] < k_in[:, :, None]
        i, j = np.nonzero(k_out > k_in)
        if len(i):
            n = k_out[i, j] - k_in[i, j]
            rows = np.repeat(np.arange(len(i)), n)
            k = k_in[i, j][rows] + np.arange(len(rows)) - np.repeat(np.cumsum(n) - n, n)
            ii, jj = i[rows], j[rows]
            out[ii, jj, k] = self.contains(np.stack([xs[ii], y[jj], z[k]], axis=1))
        return out

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.radius
        return np.array([-r, -r, 0.0]), np.array([r, r, r])

    @property
    def volume(self) -> float:
        return 2.0 / 3.0 * math.pi * self.radius**3  # half of (4/3) pi R_D^3, as in eq. 33

    def to_trimesh(self, resolution: int = 96) -> trimesh.Trimesh:
        """Closed half UV sphere with its ground disc; ``resolution`` segments around the z axis.

        Vertices lie on the sphere, so the mesh is inscribed: it misses at most about
        ``R (pi / resolution)^2`` of radius near the curved surface.
        """
        return _close_solid(_hemisphere_dome(self.radius, resolution))

    def clamp(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Exact Euclidean projection onto {|p| <= R_D - margin, z >= margin} (margin in [0, R_D/2))."""
        m = _check_margin(margin, self.radius / 2.0, f"a hemisphere of radius {self.radius:g}")
        p = _as_points(points).copy()
        r = self.radius - m
        norm = np.linalg.norm(p, axis=1)
        below = p[:, 2] < m
        far = norm > r
        if not (far.any() or below.any()):
            return p  # every point is inside: none moves (the usual case in a step)
        rho = np.hypot(p[:, 0], p[:, 1])
        # Points on the sphere-plane circle: horizontal radius sqrt(r^2 - m^2) at height m.
        rc = math.sqrt(r * r - m * m)
        safe = np.where(rho > 0, rho, 1.0)
        circle = np.c_[np.where(rho > 0, p[:, 0] / safe, 1.0) * rc, p[:, 1] / safe * rc, np.full(len(p), m)]
        # Above the plane and outside the ball: radial projection, unless it dips below the plane.
        radial = p * (r / np.where(norm > 0, norm, 1.0))[:, None]
        use_radial = far & ~below & (radial[:, 2] >= m)
        # Below the plane: vertical projection, unless it lands outside the ball.
        flat = p.copy()
        flat[:, 2] = m
        use_flat = below & (rho**2 + m * m <= r * r)
        use_circle = (far | below) & ~use_radial & ~use_flat
        out = p
        out[use_radial] = radial[use_radial]
        out[use_flat] = flat[use_flat]
        out[use_circle] = circle[use_circle]
        return out

    def describe(self) -> str:
        return f"hemisphere R_D={self.radius:g} m on the ground about O, volume {self.volume:.4g} m^3"


@dataclass(frozen=True)
class Cuboid(Domain):
    """Axis-aligned box centred on O in x-y with its floor on z = 0 (the paper's experiment, §4.1)."""

    size: tuple[float, float, float]  # (lx, ly, lz), metres

    def __post_init__(self) -> None:
        try:
            vals = tuple(self.size)
        except TypeError:
            vals = ()
        if len(vals) != 3:
            raise ValueError(f"Cuboid.size must be three lengths (lx, ly, lz), each > 0, got {self.size!r}")
        sizes = tuple(_positive(f"Cuboid.size[{i}] ({'xyz'[i]} length)", v) for i, v in enumerate(vals))
        object.__setattr__(self, "size", sizes)

    @property
    def half(self) -> np.ndarray:
        """(lx/2, ly/2, lz): the extent from O along each axis."""
        lx, ly, lz = self.size
        return np.array([lx / 2.0, ly / 2.0, lz])

    def contains(self, points: np.ndarray) -> np.ndarray:
        p = _as_points(points)
        hx, hy, lz = self.half
        return (np.abs(p[:, 0]) <= hx) & (np.abs(p[:, 1]) <= hy) & (p[:, 2] >= 0.0) & (p[:, 2] <= lz)

    def _planes_mask(self, xs: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """:meth:`contains` of whole x planes by broadcasting (the same comparisons of the same numbers)."""
        hx, hy, lz = self.half
        return ((np.abs(xs) <= hx)[:, None, None] & (np.abs(y) <= hy)[None, :, None]
                & ((z >= 0.0) & (z <= lz))[None, None, :])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        hx, hy, lz = self.half
        return np.array([-hx, -hy, 0.0]), np.array([hx, hy, lz])

    @property
    def volume(self) -> float:
        return float(np.prod(self.size))

    def to_trimesh(self) -> trimesh.Trimesh:
        """The box as 12 triangles."""
        hx, hy, lz = self.half
        return _close_solid(_box_dome(hx, hy, lz))

    def clamp(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Clip each coordinate into the box shrunk by ``margin`` (margin in [0, min(size)/2))."""
        m = _check_margin(margin, min(self.size) / 2.0, f"a cuboid of size {self.size}")
        lo, hi = self.bounds
        return np.clip(_as_points(points), lo + m, hi - m)

    def describe(self) -> str:
        lx, ly, lz = self.size
        return f"cuboid {lx:g} x {ly:g} x {lz:g} m centred on O, floor at z=0, volume {self.volume:.4g} m^3"


@dataclass(frozen=True, eq=False)
class MeshDomain(Domain):
    """A closed user mesh (STL/OBJ/PLY, anything trimesh reads), in the project frame with O at the origin."""

    mesh: trimesh.Trimesh
    name: str = "<mesh>"  # the source file, for messages
    _scale: float = field(init=False, repr=False, default=1.0)

    def __post_init__(self) -> None:
        mesh = self.mesh
        where = f"mesh {self.name!r}"
        if not isinstance(mesh, trimesh.Trimesh):
            raise ValueError(f"{where}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
        if len(mesh.faces) == 0:
            raise ValueError(f"{where} contains no triangles")
        mesh = mesh.copy()
        if not mesh.is_watertight:
            raise ValueError(f"{where} is not watertight: a domain must be a closed volume (fill its holes first)")
        if not mesh.is_winding_consistent or mesh.volume < 0:
            mesh.fix_normals()
        if not mesh.volume > 0:
            raise ValueError(f"{where} encloses no volume")
        object.__setattr__(self, "mesh", mesh)
        object.__setattr__(self, "_scale", float(np.ptp(mesh.bounds, axis=0).max()))

    @classmethod
    def from_file(cls, path: str | os.PathLike, scale: float | Sequence[float] = 1.0,
                  offset: Sequence[float] = (0.0, 0.0, 0.0)) -> "MeshDomain":
        """Load ``path`` with trimesh; ValueError naming the file if unreadable, empty or not closed.

        Vertices are mapped to ``p * scale + offset`` (scale: one factor or one per axis, each > 0;
        e.g. 0.001 for a file in millimetres), so the result is in metres in the project frame.
        """
        sc = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,)).copy()
        off = np.asarray(offset, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(sc)) and np.all(sc > 0)):
            raise ValueError(f"mesh scale must be one number or three numbers, each > 0, got {scale!r}")
        if not np.all(np.isfinite(off)):
            raise ValueError(f"mesh offset must be three finite numbers, got {offset!r}")
        name = str(path)
        if not Path(path).is_file():
            raise ValueError(f"cannot read mesh file {name!r}: no such file")
        try:
            mesh = trimesh.load(name, force="mesh")
        except Exception as exc:  # noqa: BLE001 - random bytes make trimesh guess a format (and want its module)
            raise ValueError(f"{name!r} is not a mesh: trimesh found no {Path(name).suffix or 'mesh'} data in it "
                             f"({type(exc).__name__})") from exc
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"{name!r} is not a mesh: no triangles read from it")
        if np.any(sc != 1.0) or np.any(off != 0.0):
            mesh = trimesh.Trimesh(np.asarray(mesh.vertices) * sc + off, mesh.faces, process=False)
        return cls(mesh, name=name)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """trimesh's ray-parity test, in chunks."""
        p = _as_points(points)
        if len(p) == 0:
            return np.zeros(0, dtype=bool)
        return np.concatenate([self.mesh.contains(p[i : i + _CHUNK]) for i in range(0, len(p), _CHUNK)])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        b = np.array(self.mesh.bounds, dtype=np.float64)
        return b[0].copy(), b[1].copy()

    @property
    def volume(self) -> float:
        return float(self.mesh.volume)

    def to_trimesh(self) -> trimesh.Trimesh:
        return self.mesh.copy()

    def clamp(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Approximate: points outside, or closer than ``margin`` to the surface, go to the nearest
        surface point pushed inward along that face's normal by ``margin`` (a hair when 0, so they
        test as inside). Repeated a few times so points near edges and corners clear every face;
        exact for convex meshes, best effort in concave corners."""
        m = float(margin)
        if not math.isfinite(m) or m < 0.0:
            raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
        p = _as_points(points).copy()
        if len(p) == 0:
            return p
        push = max(m, 1e-5 * self._scale)  # trimesh.contains is unreliable within ~1e-7 of faces
        active = np.arange(len(p))
        for _ in range(6):  # one pass per face met at an edge or corner, with room to spare
            q = p[active]
            need = ~self.contains(q)
            if m > 0:
                need |= np.asarray(trimesh.proximity.signed_distance(self.mesh, q)) < m - 1e-9 * self._scale
            active = active[need]
            if len(active) == 0:
                break
            closest, _, tri = trimesh.proximity.closest_point(self.mesh, p[active])
            p[active] = closest - self.mesh.face_normals[tri] * push
        return p

    def describe(self) -> str:
        lo, hi = self.bounds
        return (
            f"mesh {self.name!r}: {len(self.mesh.faces)} faces, bounds {np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()} m, "
            f"volume {self.volume:.4g} m^3"
        )
