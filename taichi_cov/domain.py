"""Build the geometry objects a scenario describes (domain, grid)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from geometry.domains import Cuboid, Hemisphere, MeshDomain
from geometry.grid import Grid

from .errors import ScenarioError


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
    try:  # the station goes to the origin O: the hybrid protocol's frame (README deviation 23)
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


def build_grid(sc, domain=None) -> Grid:
    """The voxel grid over the scenario's domain."""
    domain = domain or build_domain(sc)
    return domain.make_grid(sc.spacing)
