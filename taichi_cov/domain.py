"""Build the geometry objects a scenario describes (domain, grid)."""
from __future__ import annotations

from pathlib import Path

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
    try:
        return MeshDomain.from_file(path)
    except (ValueError, OSError) as exc:
        raise ScenarioError(sc.source, "domain.path", d.path, f"must be a readable watertight mesh: {exc}") from None


def build_grid(sc, domain=None) -> Grid:
    """The voxel grid over the scenario's domain."""
    domain = domain or build_domain(sc)
    return domain.make_grid(sc.spacing)
