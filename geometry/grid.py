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

    def domain_order(self) -> np.ndarray:
        """int64 array of the grid's shape: each domain voxel's position in ``mask`` order (C order), −1 outside.

        Box-sized (8 B per box voxel): for tests and small grids only; the run never builds it
        (:meth:`domain_voxels_in_ball` counts positions from :meth:`column_starts`).
        """
        order = np.full(self.shape, -1, dtype=np.int64)
        order[self.mask] = np.arange(int(self.mask.sum()))
        return order

    def mask_digest(self) -> str:
        """SHA-1 of the mask, packed to bits one x plane at a time (no box-sized temporary: README deviation 113);
        equal masks of equal shapes give equal digests. Cached on the grid."""
        digest = self.__dict__.get("_mask_digest")
        if digest is None:
            import hashlib

            h = hashlib.sha1(repr(self.shape).encode())
            for i in range(self.shape[0]):
                h.update(np.packbits(self.mask[i]).tobytes())
            digest = h.hexdigest()
            object.__setattr__(self, "_mask_digest", digest)
        return digest

    def column_starts(self) -> np.ndarray:
        """int64 (nx, ny): the ``mask``-order position of the first domain voxel of each z column (8 B per column)."""
        starts = self.__dict__.get("_column_starts")
        if starts is None:
            per = np.empty(self.shape[:2], dtype=np.int64)
            for i in range(self.shape[0]):  # one x plane at a time: no box-sized temporary
                per[i] = np.count_nonzero(self.mask[i], axis=1)
            flat = per.reshape(-1)
            starts = np.concatenate([[0], np.cumsum(flat)[:-1]]).reshape(self.shape[:2])
            starts.flags.writeable = False
            object.__setattr__(self, "_column_starts", starts)
        return starts

    def _ball_box(self, c: np.ndarray, r: float):
        lo = np.maximum(np.floor((c - r - self.origin) / self.spacing).astype(np.int64), 0)
        hi = np.minimum(np.ceil((c + r - self.origin) / self.spacing).astype(np.int64) + 1, self.shape)
        return lo, hi

    def domain_ijk_in_ball(self, centre, radius: float) -> np.ndarray:
        """(M, 3) int32 indices, in C order, of the domain voxels whose centre is within ``radius`` of ``centre``.

        Visits only the ball's bounding box of voxels, so the cost follows the ball, not the grid.
        """
        c = np.asarray(centre, dtype=np.float64).reshape(3)
        r = float(radius)
        if not r >= 0:
            return np.zeros((0, 3), dtype=np.int32)
        lo, hi = self._ball_box(c, r)
        if np.any(hi <= lo):
            return np.zeros((0, 3), dtype=np.int32)
        ax = [self.origin[d] + (np.arange(lo[d], hi[d]) + 0.5) * self.spacing[d] - c[d] for d in range(3)]
        d2 = ax[0][:, None, None] ** 2 + ax[1][None, :, None] ** 2 + ax[2][None, None, :] ** 2
        sel = (d2 <= r * r) & self.mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        return (np.argwhere(sel) + lo).astype(np.int32)

    def domain_voxels_in_ball(self, centre, radius: float) -> np.ndarray:
        """Ascending positions (in ``mask`` order) of the domain voxels whose centre is within ``radius`` of ``centre``.

        Visits only the ball's bounding box of voxels (and the z columns below it), so the cost follows the ball.
        """
        ijk = self.domain_ijk_in_ball(centre, radius).astype(np.int64)
        if len(ijk) == 0:
            return np.zeros(0, dtype=np.int64)
        lo, hi = ijk.min(axis=0), ijk.max(axis=0) + 1
        # position = the column's first position + the domain voxels below it in its column
        below = np.cumsum(self.mask[lo[0]:hi[0], lo[1]:hi[1], :hi[2]], axis=2, dtype=np.int64)
        i, j, k = ijk.T
        return self.column_starts()[i, j] + below[i - lo[0], j - lo[1], k] - 1
