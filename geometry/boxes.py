"""A domain made of axis-aligned boxes: rooms, doors, stairwells (issue 23's non-convex volumes).

The union of closed boxes answers every :class:`~geometry.domains.Domain` question exactly --
membership, volume, the nearest point -- without a mesh's ray tests, so buildings can be written
as a few lines of a scenario file and tested on random unions. Only NumPy and trimesh are used.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from .domains import Domain, _as_points, _check_margin

__all__ = ["BoxUnion", "MAX_BOXES", "MAX_CELL_TESTS"]

#: most boxes a union may have (docs/deviations.md 92): a building is tens of boxes; counted before any work
MAX_BOXES = 10_000
#: most (cell, box) membership tests the union's cell arrangement may take (volume, boundary): the cells
#: the box faces cut space into, up to (2n - 1)^3 of them, each tested against every box (deviation 92)
MAX_CELL_TESTS = 200_000_000


@dataclass(frozen=True, eq=False)
class BoxUnion(Domain):
    """The union of closed boxes ``[lo, hi]``, in the project frame (O at the origin)."""

    lo: np.ndarray  #: (n, 3) lower corners [m]
    hi: np.ndarray  #: (n, 3) upper corners [m]
    name: str = "<boxes>"

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, dtype=np.float64).reshape(-1, 3)
        hi = np.asarray(self.hi, dtype=np.float64).reshape(-1, 3)
        if len(lo) == 0 or lo.shape != hi.shape:
            raise ValueError(f"{self.name}: a box union needs at least one box, with as many lower as upper corners")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"{self.name}: box corners must be finite")
        bad = np.flatnonzero(np.any(hi <= lo, axis=1))
        if len(bad):
            k = int(bad[0])
            raise ValueError(f"{self.name}: box {k} has hi {hi[k].tolist()} not above lo {lo[k].tolist()} on every axis")
        if len(lo) > MAX_BOXES:
            raise ValueError(f"{self.name}: {len(lo)} boxes; at most {MAX_BOXES} allowed")
        cells = 1
        for d in range(3):  # the arrangement's size from the distinct face planes, before it is built
            cells *= max(1, len(np.unique(np.concatenate([lo[:, d], hi[:, d]]))) - 1)
        if cells * len(lo) > MAX_CELL_TESTS:
            raise ValueError(f"{self.name}: {len(lo)} boxes cut space into {cells} cells, {cells * len(lo):.3g} "
                             f"cell-box tests; at most {MAX_CELL_TESTS:.0e} allowed: use fewer boxes, or boxes "
                             "that share their faces' planes")
        for a in (lo, hi):
            a.flags.writeable = False
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def from_rows(cls, rows, offset=(0.0, 0.0, 0.0), name: str = "<boxes>") -> "BoxUnion":
        """Boxes from rows ``[x0, y0, z0, x1, y1, z1]``, each moved by ``offset``."""
        r = np.asarray(rows, dtype=np.float64).reshape(-1, 6)
        off = np.asarray(offset, dtype=np.float64).reshape(3)
        return cls(r[:, :3] + off, r[:, 3:] + off, name=name)

    def contains(self, points: np.ndarray) -> np.ndarray:
        p = _as_points(points)
        out = np.zeros(len(p), dtype=bool)
        for lo, hi in zip(self.lo, self.hi):
            out |= np.all((p >= lo) & (p <= hi), axis=1)
        return out

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lo.min(axis=0).copy(), self.hi.max(axis=0).copy()

    def _cells(self) -> tuple[list[np.ndarray], np.ndarray]:
        """The rectilinear cells the box faces cut space into, and which of them the union fills."""
        edges = [np.unique(np.concatenate([self.lo[:, d], self.hi[:, d]])) for d in range(3)]
        mids = [0.5 * (e[1:] + e[:-1]) for e in edges]
        c = np.stack(np.meshgrid(*mids, indexing="ij"), axis=-1).reshape(-1, 3)
        return edges, self.contains(c).reshape(tuple(len(m) for m in mids))

    @property
    def volume(self) -> float:
        edges, full = self._cells()
        w = [np.diff(e) for e in edges]
        return float(np.einsum("i,j,k,ijk->", w[0], w[1], w[2], full.astype(np.float64)))

    def to_trimesh(self) -> trimesh.Trimesh:
        """The union's boundary: the faces between filled and empty rectilinear cells, oriented outwards."""
        edges, full = self._cells()
        pad = np.pad(full, 1)
        verts, faces = [], []
        for d in range(3):
            a, b = (d + 1) % 3, (d + 2) % 3
            diff = pad[tuple(slice(1, None) if k == d else slice(1, -1) for k in range(3))].astype(np.int8) - \
                pad[tuple(slice(None, -1) if k == d else slice(1, -1) for k in range(3))].astype(np.int8)
            for sign in (1, -1):  # +1: filled above the face along d (normal -d); -1: filled below (normal +d)
                for idx in np.argwhere(diff == sign):
                    x = edges[d][idx[d]]
                    ia, ib = idx[a], idx[b]
                    q = np.zeros((4, 3))
                    q[:, d] = x
                    q[:, a] = [edges[a][ia], edges[a][ia + 1], edges[a][ia + 1], edges[a][ia]]
                    q[:, b] = [edges[b][ib], edges[b][ib], edges[b][ib + 1], edges[b][ib + 1]]
                    k = len(verts) * 4
                    verts.append(q)
                    # (a, b, d) is right-handed: counter-clockwise in (a, b) faces +d
                    tri = [[k, k + 1, k + 2], [k, k + 2, k + 3]] if sign == -1 else [[k, k + 2, k + 1], [k, k + 3, k + 2]]
                    faces.extend(tri)
        mesh = trimesh.Trimesh(np.concatenate(verts), np.asarray(faces), process=True)
        return mesh

    def clamp(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Points inside stay (margin 0); others go to the nearest point of the nearest box shrunk by
        ``margin`` (a box thinner than 2 margin shrinks to its mid-plane). Exact projection onto the
        union for margin 0; for margin > 0 a point inside a shrunk box also stays."""
        lo_b, hi_b = self.bounds
        m = _check_margin(margin, float(np.min(hi_b - lo_b)) / 2.0, f"a box union spanning {np.round(hi_b - lo_b, 4).tolist()}")
        p = _as_points(points).copy()
        if len(p) == 0:
            return p
        lo = self.lo + m
        hi = self.hi - m
        mid = 0.5 * (self.lo + self.hi)
        thin = lo > hi
        lo = np.where(thin, mid, lo)
        hi = np.where(thin, mid, hi)
        keep = self.contains(p) if m == 0 else np.zeros(len(p), dtype=bool)
        if m > 0:
            for a, b in zip(lo, hi):
                keep |= np.all((p >= a) & (p <= b), axis=1)
        move = ~keep
        if not move.any():
            return p
        q = p[move]
        best = np.full(len(q), np.inf)
        out = q.copy()
        for a, b in zip(lo, hi):
            c = np.clip(q, a, b)
            d = np.sum((c - q) ** 2, axis=1)
            better = d < best
            best[better] = d[better]
            out[better] = c[better]
        p[move] = out
        return p

    def describe(self) -> str:
        lo, hi = self.bounds
        return (f"{len(self.lo)} boxes {self.name!r}: bounds {np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()} m, "
                f"volume {self.volume:.4g} m^3")

