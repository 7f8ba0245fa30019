"""The voxel grid shared by the coverage field, the reference and the geometry."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Grid:
    """A regular voxel grid; voxel ``(i, j, k)`` has centre ``origin + (index + 0.5) * spacing``.

    ``mask`` marks the voxels whose centre lies inside the domain.
    """

    origin: np.ndarray  # (3,) lower corner of voxel (0, 0, 0), metres
    spacing: np.ndarray  # (3,) voxel edge lengths, metres
    mask: np.ndarray  # bool, shape == self.shape

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=np.float64).reshape(3))
        object.__setattr__(self, "spacing", np.asarray(self.spacing, dtype=np.float64).reshape(3))
        object.__setattr__(self, "mask", np.asarray(self.mask, dtype=bool))
        if self.mask.ndim != 3:
            raise ValueError(f"grid mask must be 3-D, got shape {self.mask.shape}")
        if np.any(self.spacing <= 0):
            raise ValueError(f"grid spacing must be > 0, got {self.spacing}")
        for a in (self.origin, self.spacing, self.mask):
            a.flags.writeable = False

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.mask.shape)  # type: ignore[return-value]

    @property
    def voxel_volume(self) -> float:
        return float(np.prod(self.spacing))

    @property
    def n_domain(self) -> int:
        """Number of voxels inside the domain."""
        return int(self.mask.sum())

    @property
    def upper(self) -> np.ndarray:
        """Upper corner of the last voxel."""
        return self.origin + np.asarray(self.shape) * self.spacing

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel-centre coordinates along x, y and z."""
        return tuple(self.origin[d] + (np.arange(self.shape[d]) + 0.5) * self.spacing[d] for d in range(3))  # type: ignore[return-value]

    def centres(self) -> np.ndarray:
        """All voxel centres, shape ``(*self.shape, 3)``."""
        x, y, z = self.axes()
        return np.stack(np.meshgrid(x, y, z, indexing="ij"), axis=-1)

    def index_of(self, points: np.ndarray) -> np.ndarray:
        """Integer voxel index of each point (may fall outside the grid)."""
        return np.floor((np.asarray(points, dtype=np.float64) - self.origin) / self.spacing).astype(np.int64)

    def inside_mask(self, points: np.ndarray) -> np.ndarray:
        """True where a point falls in a grid voxel that is inside the domain."""
        idx = np.atleast_2d(self.index_of(points))
        ok = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)
        out = np.zeros(len(idx), dtype=bool)
        out[ok] = self.mask[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
        return out
