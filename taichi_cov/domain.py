"""Build the geometry objects a scenario describes (domain, grid)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry.domains import Cuboid, Hemisphere, MeshDomain
from geometry.grid import Grid

from .errors import ScenarioError, TaichiCovError

#: peak bytes per voxel of the grid's bounding box: voxel centres while the mask is built (48 B),
#: the mask, dense copies of Q for results and checkpoints (measured: 53 B over the start-up RSS)
BYTES_PER_BOX_VOXEL = 64
BYTES_PER_MESH_FACE = 2048  #: trimesh's caches and ray-test structures per mesh face (rough)
BASE_BYTES = 256 * 2 ** 20  #: the Taichi runtime, its kernels and the Python modules


def build_domain(sc) -> Hemisphere | Cuboid | MeshDomain:
    """The scenario's domain as a geometry object."""
    d = sc.domain
    if d.kind == "hemisphere":
        return Hemisphere(radius=d.radius)
    if d.kind == "cuboid":
        return Cuboid(size=tuple(d.size))
    path = Path(d.path)
    if not path.is_absolute():
        path = Path(sc.base_dir) / path
    try:  # the station goes to the origin O: the hybrid protocol's frame (README deviation 29)
        return MeshDomain.from_file(path, scale=d.scale, offset=np.subtract(d.offset, d.station))
    except (ValueError, OSError) as exc:
        raise ScenarioError(sc.source, "domain.path", d.path, f"must be a readable watertight mesh: {exc}") from None


#: how far below a point of the mesh's floor the station may sit [m]: O is on the ground (§2.1)
STATION_TOLERANCE = 1e-3


def station_ok(domain) -> bool:
    """Whether O, the origin, is inside ``domain`` or on its floor: O itself or the point
    STATION_TOLERANCE above it is inside (a station on the floor lies on the boundary)."""
    probe = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, STATION_TOLERANCE]])
    return bool(np.any(domain.contains(probe)))


def build_grid(sc, domain=None, max_memory: float | None = None) -> Grid:
    """The voxel grid over the scenario's domain, after :func:`check_memory` (refused if it cannot fit)."""
    domain = domain or build_domain(sc)
    check_memory(sc, max_memory, domain)
    return domain.make_grid(sc.spacing)


class MemoryLimitError(TaichiCovError):
    """A run whose estimated peak memory exceeds the limit (available memory or ``--max-memory``)."""


@dataclass(frozen=True)
class MemoryEstimate:
    """Estimated peak bytes of a run, from the grid's bounding box and the mesh's face count."""

    bytes: float
    shape: tuple[float, float, float]  #: voxels along x, y, z of the bounding box (may be huge)
    faces: int = 0

    @property
    def voxels(self) -> float:
        return math.prod(self.shape)

    def describe(self) -> str:
        dims = " x ".join(f"{n:.4g}" for n in self.shape)
        mesh = f" and {self.faces} mesh faces" if self.faces else ""
        size = f"~{format_bytes(self.bytes)}" if math.isfinite(self.bytes) else "more memory than any machine has"
        return f"{size} for a {dims} voxel grid ({self.voxels:.4g} voxels){mesh}"


def format_bytes(n: float) -> str:
    """``n`` bytes in binary units (``1.5 GiB``)."""
    n = float(n) if abs(n) < 1e300 else math.inf
    if not math.isfinite(n):
        return "more bytes than a float holds"
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{n:.0f} B"
        n /= 1024
    return f"{n:.3g} PiB"  # pragma: no cover


def estimate_memory(sc, domain=None) -> MemoryEstimate:
    """Peak bytes of a run of ``sc``, computed before anything grid-sized is allocated."""
    domain = domain or build_domain(sc)
    lo, hi = domain.bounds
    shape = tuple(max(1.0, float(math.ceil((float(hi[d]) - float(lo[d])) / float(sc.spacing[d]) - 1e-9)))
                  if math.isfinite((float(hi[d]) - float(lo[d])) / float(sc.spacing[d])) else math.inf
                  for d in range(3))
    faces = int(len(domain.mesh.faces)) if isinstance(domain, MeshDomain) else 0
    total = BASE_BYTES + BYTES_PER_BOX_VOXEL * math.prod(shape) + BYTES_PER_MESH_FACE * faces  # floats: inf if huge
    return MemoryEstimate(total, shape, faces)  # type: ignore[arg-type]


def available_memory() -> int:
    """Bytes this machine can give a new allocation without swapping (psutil's ``available``)."""
    import psutil

    return int(psutil.virtual_memory().available)


def check_memory(sc, max_memory: float | None = None, domain=None) -> MemoryEstimate:
    """Refuse (:class:`MemoryLimitError`) a run whose estimate exceeds ``max_memory`` or the available memory."""
    est = estimate_memory(sc, domain)
    avail = available_memory()
    limit = avail if max_memory is None else min(float(max_memory), avail)
    if not est.bytes <= limit:
        why = (f"the --max-memory limit {format_bytes(limit)}" if max_memory is not None and limit < avail
               else f"the available memory {format_bytes(limit)}")
        raise MemoryLimitError(f"{sc.source}: grid.spacing = {list(sc.spacing)} needs {est.describe()}, above "
                               f"{why}: use a coarser grid.spacing or a smaller domain")
    return est
