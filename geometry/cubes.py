"""The cube grid of global coverage mode (paper §3.2): cubes D^j, their waypoints W^j and weights.

D is cut into cubes of side sqrt(2) R_i (inscribed in the sphere of sensor orientations), laid
from the lower corner of D's bounding box -- the voxel grid's origin -- so every cube is a block
of whole voxels when the side is a multiple of the spacing. Cubes are truncated at the boundary:
a cube keeps only its domain voxels, a cube with none is dropped, and its waypoint is the
centroid of what is left (the paper's "shifted centroid").
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .grid import Grid

__all__ = ["CubeGrid"]


@dataclass(frozen=True, eq=False)
class CubeGrid:
    """Cubes D^1 .. D^Nc over a voxel grid. Build with ``CubeGrid.build(grid, side)``."""

    labels: np.ndarray  # int32, grid.shape: cube index of each voxel, -1 outside the domain
    centroids: np.ndarray  # (Nc, 3) W^j: centroid of each cube's domain voxels
    volumes: np.ndarray  # (Nc,) V_{D^j} = n_voxels * voxel_volume
    n_voxels: np.ndarray  # (Nc,) domain voxels per cube
    cube_centres: np.ndarray  # (Nc, 3) centre of each full, untruncated cube
    side: float  # cube edge length, metres
    voxel_volume: float  # cubic metres

    def __post_init__(self) -> None:
        for a in (self.labels, self.centroids, self.volumes, self.n_voxels, self.cube_centres):
            a.flags.writeable = False

    @classmethod
    def build(cls, grid: Grid, side: float) -> "CubeGrid":
        """Tile ``grid``'s box with cubes of edge ``side`` starting at ``grid.origin``; keep non-empty cubes."""
        side = float(side)
        if not math.isfinite(side) or side <= 0:
            raise ValueError(f"side must be a finite number > 0 (sqrt(2) * sensing range), got {side!r}")
        centres = grid.centres()
        cube_ijk = np.floor((centres - grid.origin) / side).astype(np.int64)  # (*shape, 3)
        n_cubes = cube_ijk.reshape(-1, 3).max(axis=0) + 1
        flat = np.ravel_multi_index(tuple(np.moveaxis(cube_ijk, -1, 0)), tuple(n_cubes))
        inside = grid.mask
        used, compact = np.unique(flat[inside], return_inverse=True)  # cubes in x-major order
        labels = np.full(grid.shape, -1, dtype=np.int32)
        labels[inside] = compact.astype(np.int32)
        counts = np.bincount(compact, minlength=len(used))
        pts = centres[inside]
        sums = np.stack([np.bincount(compact, weights=pts[:, d], minlength=len(used)) for d in range(3)], axis=1)
        centroids = sums / counts[:, None]  # shifted centroid of the truncated cube
        ijk = np.stack(np.unravel_index(used, tuple(n_cubes)), axis=1)
        cube_centres = grid.origin + (ijk + 0.5) * side
        cubes = cls(
            labels=labels,
            centroids=centroids,
            volumes=counts * grid.voxel_volume,
            n_voxels=counts.astype(np.int64),
            cube_centres=cube_centres,
            side=side,
            voxel_volume=grid.voxel_volume,
        )
        pts.flags.writeable = False
        object.__setattr__(cubes, "_centres", pts)  # domain voxel centres, for truncated_centroids
        return cubes

    @property
    def n_cubes(self) -> int:
        """N_c."""
        return int(len(self.centroids))

    def _check(self, values: np.ndarray, name: str) -> np.ndarray:
        v = np.asarray(values, dtype=np.float64)
        if v.shape != self.labels.shape:
            raise ValueError(f"{name} must have the grid's shape {self.labels.shape}, got {v.shape}")
        return v

    def cube_sums(self, values: np.ndarray) -> np.ndarray:
        """Integral of a per-voxel field over each cube: sum over its domain voxels times voxel volume."""
        v = self._check(values, "values")
        inside = self.labels >= 0
        return np.bincount(self.labels[inside], weights=v[inside], minlength=self.n_cubes) * self.voxel_volume

    def weights(self, Qhat: np.ndarray, c_star: float) -> np.ndarray:
        """Coverage weight C_hat^j of each cube, eq. 48 (smaller = less covered, preferred by eq. 50a).

        C_hat^j = int_{D^j} min(C*, Qhat) + delta(C* V_j - int_{D^j} min(C*, Qhat)). The argument
        of the "Dirac delta" is zero exactly when Qhat >= C* on all of D^j, and positive
        otherwise; we read delta(0) = +inf and delta(x > 0) = 0, so fully covered cubes weigh
        +inf (never chosen) and the rest weigh their capped coverage integral. "Fully covered"
        is tested voxel by voxel (every domain voxel has Qhat >= C*), not by comparing floating
        sums.
        """
        q = self._check(Qhat, "Qhat")
        return self.weights_on_domain(q[self.labels >= 0], c_star)

    def weights_on_domain(self, qhat: np.ndarray, c_star: float) -> np.ndarray:
        """As :meth:`weights`, from Q̂ at the domain voxels only (in the grid's C order, ``grid.mask``)."""
        q = np.asarray(qhat, dtype=np.float64).reshape(-1)
        if q.shape != self.domain_labels.shape:
            raise ValueError(f"qhat must have one value per domain voxel ({self.domain_labels.size}), got {q.size}")
        return self.weights_on_voxels(np.arange(q.size), q, c_star)

    def weights_on_voxels(self, voxels: np.ndarray, qhat: np.ndarray, c_star: float) -> np.ndarray:
        """Eq. 48 with Q̂ given at the listed domain voxels (``grid.mask`` indices) and Q̂ ≥ C* at every
        other one — as on agent i's augmented map outside its shell — so the work follows the list."""
        c_star = float(c_star)
        if not math.isfinite(c_star) or c_star <= 0:
            raise ValueError(f"c_star must be a finite number > 0, got {c_star!r}")
        q = np.asarray(qhat, dtype=np.float64).reshape(-1)
        lab = self.domain_labels[np.asarray(voxels, dtype=np.int64).reshape(-1)]
        if q.shape != lab.shape:
            raise ValueError(f"{lab.size} voxels but {q.size} coverage values")
        listed = np.bincount(lab, minlength=self.n_cubes)
        capped = (np.bincount(lab, weights=np.minimum(c_star, q), minlength=self.n_cubes)
                  + c_star * (self.n_voxels - listed)) * self.voxel_volume  # eq. 48, first term
        short = np.bincount(lab, weights=(q < c_star).astype(np.float64), minlength=self.n_cubes)
        return np.where(short == 0, np.inf, capped)  # eq. 48, delta term

    def truncated_centroids(self, voxels: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
        """Cubes truncated further to the given domain voxels (``grid.mask`` indices, or one bool per
        domain voxel): the centroid of each truncated cube (N_c, 3) and whether it is non-empty (N_c,).

        The paper shifts W^j to the centroid of D^j ∩ D; this applies the same rule to D^j ∩ D_i.
        Empty cubes get their untruncated centroid (they are never candidates).
        """
        v = np.asarray(voxels)
        if v.dtype == bool:
            if v.shape != self.domain_labels.shape:
                raise ValueError(f"keep must have one value per domain voxel ({self.domain_labels.size}), got {v.size}")
            v = np.flatnonzero(v)
        v = v.astype(np.int64).reshape(-1)
        lab = self.domain_labels[v]
        counts = np.bincount(lab, minlength=self.n_cubes)
        pts = self._domain_centres()[v]
        sums = np.stack([np.bincount(lab, weights=pts[:, d], minlength=self.n_cubes) for d in range(3)], axis=1)
        nonempty = counts > 0
        out = self.centroids.copy()
        out[nonempty] = sums[nonempty] / counts[nonempty, None]
        return out, nonempty

    def _domain_centres(self) -> np.ndarray:
        pts = self.__dict__.get("_centres")
        if pts is None:
            raise ValueError("this CubeGrid was not built from a grid (no voxel centres)")
        return pts

    @property
    def domain_labels(self) -> np.ndarray:
        """Cube index of each domain voxel, in the grid's C order."""
        lab = self.__dict__.get("_domain_labels")
        if lab is None:
            lab = self.labels[self.labels >= 0]
            object.__setattr__(self, "_domain_labels", lab)
        return lab
