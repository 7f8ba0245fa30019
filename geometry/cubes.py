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
    """Cubes D^1 .. D^Nc over a voxel grid. Build with ``CubeGrid.build(grid, side)``.

    A voxel's cube is arithmetic: ``axis_cubes[d][index_d]`` = floor((centre_d − origin_d) / side) on
    each axis, and ``lattice`` maps those lattice coordinates to the cube index (−1 for a lattice cell
    with no domain voxel), so nothing per voxel is stored (:attr:`labels` builds the box-sized map on
    demand, for tests and small grids).
    """

    axis_cubes: tuple  # three int32 arrays (nx,), (ny,), (nz,): lattice coordinate of each voxel index
    lattice: np.ndarray  # int32 (lx, ly, lz): cube index of each lattice cell, -1 where no domain voxel
    centroids: np.ndarray  # (Nc, 3) W^j: centroid of each cube's domain voxels
    volumes: np.ndarray  # (Nc,) V_{D^j} = n_voxels * voxel_volume
    n_voxels: np.ndarray  # (Nc,) domain voxels per cube
    cube_centres: np.ndarray  # (Nc, 3) centre of each full, untruncated cube
    side: float  # cube edge length, metres
    voxel_volume: float  # cubic metres
    grid: Grid  # the voxel grid the cubes tile

    def __post_init__(self) -> None:
        for a in (*self.axis_cubes, self.lattice, self.centroids, self.volumes, self.n_voxels, self.cube_centres):
            a.flags.writeable = False

    @classmethod
    def build(cls, grid: Grid, side: float) -> "CubeGrid":
        """Tile ``grid``'s box with cubes of edge ``side`` starting at ``grid.origin``; keep non-empty cubes.

        One x plane of the grid at a time: no box-sized array is made. The centroid sums run over the
        domain voxels in C order, as one pass over the whole grid would.
        """
        side = float(side)
        if not math.isfinite(side) or side <= 0:
            raise ValueError(f"side must be a finite number > 0 (sqrt(2) * sensing range), got {side!r}")
        axes = grid.axes()
        axis_cubes = tuple(np.floor((axes[d] - grid.origin[d]) / side).astype(np.int64) for d in range(3))
        n_lat = tuple(int(a.max()) + 1 for a in axis_cubes)
        n_cells = math.prod(n_lat)
        counts = np.zeros(n_cells, dtype=np.int64)
        sums = np.zeros((3, n_cells))
        every = np.arange(n_cells)
        yz_cell = (axis_cubes[1][:, None] * n_lat[2] + axis_cubes[2][None, :])  # (ny, nz)
        # the plane's y and z of every voxel, picked by the mask (a boolean gather: no index arrays; deviation 113)
        ys = np.broadcast_to(axes[1][:, None], yz_cell.shape).copy()
        zs = np.broadcast_to(axes[2][None, :], yz_cell.shape).copy()
        for i in range(grid.shape[0]):
            inside = grid.mask[i]
            if not inside.any():
                continue
            cell = axis_cubes[0][i] * (n_lat[1] * n_lat[2]) + yz_cell[inside]
            counts += np.bincount(cell, minlength=n_cells)
            lab = np.concatenate([every, cell])  # the running sums first: they continue in C order
            for d, coord in enumerate((np.full(len(cell), axes[0][i]), ys[inside], zs[inside])):
                sums[d] = np.bincount(lab, weights=np.concatenate([sums[d], coord]), minlength=n_cells)
        used = np.flatnonzero(counts)  # cubes in x-major order
        lattice = np.full(n_cells, -1, dtype=np.int32)
        lattice[used] = np.arange(len(used), dtype=np.int32)
        n = counts[used]
        centroids = sums[:, used].T / n[:, None]  # shifted centroid of the truncated cube
        ijk = np.stack(np.unravel_index(used, n_lat), axis=1)
        return cls(
            axis_cubes=tuple(a.astype(np.int32) for a in axis_cubes),
            lattice=lattice.reshape(n_lat),
            centroids=centroids,
            volumes=n * grid.voxel_volume,
            n_voxels=n.astype(np.int64),
            cube_centres=grid.origin + (ijk + 0.5) * side,
            side=side,
            voxel_volume=grid.voxel_volume,
            grid=grid,
        )

    def cube_of(self, ijk: np.ndarray) -> np.ndarray:
        """Cube index of each voxel (M, 3) by arithmetic; −1 for a voxel in no cube (meaningful for domain voxels)."""
        v = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
        a = self.axis_cubes
        return self.lattice[a[0][v[:, 0]], a[1][v[:, 1]], a[2][v[:, 2]]]

    @property
    def labels(self) -> np.ndarray:
        """int32, the grid's shape: cube index of each voxel, −1 outside the domain (box-sized, built on first use)."""
        lab = self.__dict__.get("_labels")
        if lab is None:
            a = self.axis_cubes
            lab = self.lattice[a[0][:, None, None], a[1][None, :, None], a[2][None, None, :]]
            lab = np.where(self.grid.mask, lab, -1).astype(np.int32)
            lab.flags.writeable = False
            object.__setattr__(self, "_labels", lab)
        return lab

    @property
    def n_cubes(self) -> int:
        """N_c."""
        return int(len(self.centroids))

    def _check(self, values: np.ndarray, name: str) -> np.ndarray:
        v = np.asarray(values, dtype=np.float64)
        if v.shape != self.grid.shape:
            raise ValueError(f"{name} must have the grid's shape {self.grid.shape}, got {v.shape}")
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
        capped = np.bincount(lab, weights=np.minimum(c_star, q), minlength=self.n_cubes)
        short = np.bincount(lab, weights=(q < c_star).astype(np.float64), minlength=self.n_cubes)
        return self.weights_from_sums(capped, listed, short, c_star)

    def weights_from_sums(self, capped: np.ndarray, listed: np.ndarray, short: np.ndarray, c_star: float) -> np.ndarray:
        """Eq. 48 from per-cube sums over the voxels where Q̂ may be below C*: Σ min(C*, Q̂) (``capped``),
        how many voxels that sum saw (``listed``) and how many of them have Q̂ < C* (``short``); every
        other domain voxel of the cube counts C*."""
        c_star = float(c_star)
        capped = (np.asarray(capped, dtype=np.float64)
                  + c_star * (self.n_voxels - np.asarray(listed))) * self.voxel_volume  # eq. 48, first term
        return np.where(np.asarray(short) == 0, np.inf, capped)  # eq. 48, delta term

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
        pts = self._domain_centres(v)
        sums = np.stack([np.bincount(lab, weights=pts[:, d], minlength=self.n_cubes) for d in range(3)], axis=1)
        nonempty = counts > 0
        out = self.centroids.copy()
        out[nonempty] = sums[nonempty] / counts[nonempty, None]
        return out, nonempty

    def _domain_centres(self, positions: np.ndarray) -> np.ndarray:
        """Centres of the domain voxels at the given ``grid.mask`` positions."""
        ijk = np.argwhere(self.grid.mask)[positions]
        return self.grid.origin + (ijk + 0.5) * self.grid.spacing

    def sums_to_centroids(self, coord_sums: np.ndarray, counts: np.ndarray) -> "tuple[np.ndarray, np.ndarray]":
        """:meth:`truncated_centroids` from per-cube sums of the kept voxels' centres (N_c, 3) and their counts (N_c,)."""
        nonempty = np.asarray(counts) > 0
        out = self.centroids.copy()
        out[nonempty] = coord_sums[nonempty] / np.asarray(counts)[nonempty, None]
        return out, nonempty

    @property
    def domain_labels(self) -> np.ndarray:
        """Cube index of each domain voxel, in the grid's C order."""
        lab = self.__dict__.get("_domain_labels")
        if lab is None:
            lab = self.labels[self.labels >= 0]
            object.__setattr__(self, "_domain_labels", lab)
        return lab
