"""Build the geometry objects a scenario describes (domain, grid)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry.boxes import BoxUnion
from geometry.domains import Cuboid, Hemisphere, MeshDomain
from geometry.grid import Grid

from .errors import ScenarioError, TaichiCovError

#: The peak-memory model of a run (`estimate_memory`; README deviation 115): what the streamed build allocates,
#: counted part by part (docs/deviations.md 113: the build makes no float or int temporary of the box's size),
#: and two constants fitted on measured whole `taichi-cov run`s (`benchmarks/memory.py`, one fresh process per size).
#: BASE_BYTES: the modules and the Taichi runtime; RUN_BYTES: whatever the grid (kernel compilation, plotting).
BASE_BYTES = 128 * 2 ** 20
RUN_BYTES = 154 * 2 ** 20
#: per box voxel: the mask (1 B) and, at block resolution (one entry per 4³ voxels), the block table (int32),
#: its occupancy (bool) and the planner's blocks (geometry.blocks, protocol.planning)
BYTES_PER_BOX_VOXEL = 1.0 + 6.0 / 64
#: per stored voxel (the domain's blocks, voxels of the blocks at its boundary included), besides the payload's
#: words: the layout's cell bits (1/8 B) and block coordinates (12 B a block)
LAYOUT_BYTES_PER_STORED_VOXEL = 1.0 / 8 + 12.0 / 64
#: per stored voxel, fitted (benchmarks/memory.py, --no-plots, 0.25 and 0.125 m): what a run holds beside the field
#: and its last consistent state (Q's word and, with decay, the update time per domain voxel: HostIO.raw_state,
#: deviation 127, counted from the dtype in estimate_memory) while it steps and ends: the streamed result's cell
#: mask, the chunks, the allocator's slack. The end reads Q by block-chunk (deviation 126): no float64 Q whole
RESULT_BYTES_PER_STORED_VOXEL = 2.0
#: per stored voxel, fitted, only for a run that draws its figures and writes its exports (not ``--no-plots``): the
#: cross-sections, the 3-D view, the PLY of the covered voxels (taichi_cov.pictures, taichi_cov.files), which read
#: coverage.npz back (benchmarks/memory.py at 0.5-0.2 m, after deviation 126)
PLOT_BYTES_PER_STORED_VOXEL = 16.0
#: stored voxels ≈ domain voxels + this × the domain's surface in voxel faces (A / h²): a block the boundary cuts
#: stores its outside voxels too (measured 1.27-1.72 on hemispheres and boxes of 1e4..4e6 voxels)
STORED_PER_SURFACE_FACE = 2.0
#: the footprint kernel's scratch (CoverageField: cidx int32 and cs at Q's precision per listed voxel; per chunk
#: its partial sums, FOOTPRINT_WORDS float64, and its row of the chunk table, 5 int32)
SCRATCH_BYTES_PER_CHUNK = 12 * 8 + 5 * 4
BYTES_PER_MESH_FACE = 2048  #: trimesh's caches and ray-test structures per mesh face (rough)
#: domain.distance = "geodesic" only, added to the fitted model: g, the parent tree, the clearance and the
#: marching's work arrays per box voxel (measured 42-63 B by benchmarks/geodesic.py, README "Performance")
GEODESIC_BYTES_PER_BOX_VOXEL = 64
#: coverage.decay_map only: the box-sized float64 rate map and its making (scenario.decay_rates: the rates, the
#: voxel centres and the box tests; rough)
DECAY_MAP_BYTES_PER_BOX_VOXEL = 48


def build_domain(sc) -> Hemisphere | Cuboid | MeshDomain | BoxUnion:
    """The scenario's domain as a geometry object."""
    d = sc.domain
    if d.kind == "hemisphere":
        return Hemisphere(radius=d.radius)
    if d.kind == "cuboid":
        return Cuboid(size=tuple(d.size))
    if d.kind == "boxes":  # the station goes to the origin O, as for a mesh
        try:
            return BoxUnion.from_rows(d.boxes, offset=np.negative(d.station), name=sc.name)
        except ValueError as exc:
            shown = [list(r) for r in d.boxes] if len(d.boxes) <= 4 else f"<{len(d.boxes)} rows>"  # one readable line
            raise ScenarioError(sc.source, "domain.boxes", shown, str(exc)) from None
    path = Path(d.path)
    if not path.is_absolute():
        path = Path(sc.base_dir) / path
    # a regular file whose size (from its header) fits the process's memory limit, before trimesh parses it:
    # here, after `base =` resolution, so a mesh named by any base passes the same guard (issue 31)
    check_mesh_file(path, None, sc.source, d.path)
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
    """The voxel grid over the scenario's domain, after :func:`check_memory` of the start-up and the steps (refused if
    they cannot fit: the CLI has held the whole run, its end included, to its limit before)."""
    domain = domain or build_domain(sc)
    check_memory(sc, max_memory, domain, build_only=True)  # the start-up and the steps (deviation 115)
    return domain.make_grid(sc.spacing)


class MemoryLimitError(TaichiCovError):
    """A run whose estimated peak memory exceeds the limit (available memory or ``--max-memory``)."""


@dataclass(frozen=True)
class MemoryEstimate:
    """Estimated peak bytes of a run, from the grid's bounding box, the domain's volume and surface, the team's
    footprint scratch and the mesh's face count."""

    bytes: float
    shape: tuple[float, float, float]  #: voxels along x, y, z of the bounding box (may be huge)
    faces: int = 0
    domain_voxels: float = 0.0  #: the domain's volume in voxels
    stored_voxels: float = 0.0  #: what the field stores: the domain's voxels rounded up to whole blocks (estimated)
    scratch_bytes: float = 0.0  #: the footprint kernel's scratch (the team's footprint boxes, not the domain)
    end_bytes: float = 0.0  #: of ``bytes``, what the run's end adds (results, checkpoints, figures and exports)

    @property
    def build_bytes(self) -> float:
        """Peak bytes of the start-up and the steps: ``bytes`` without what the run's end adds."""
        return self.bytes - self.end_bytes

    @property
    def voxels(self) -> float:
        return math.prod(self.shape)

    @property
    def grid_bytes(self) -> float:
        """The part above :data:`BASE_BYTES`: what the run adds to a process that has imported it and started Taichi."""
        return self.bytes - BASE_BYTES

    def describe(self) -> str:
        dims = " x ".join(f"{n:.4g}" for n in self.shape)
        mesh = f" and {self.faces} mesh faces" if self.faces else ""
        size = f"~{format_bytes(self.bytes)}" if math.isfinite(self.bytes) else "more memory than any machine has"
        return (f"{size} for a {dims} voxel grid ({self.voxels:.4g} voxels, "
                f"~{self.domain_voxels:.3g} in the domain){mesh}")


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


def footprint_scratch_bytes(n_agents: int, max_range: float, spacing, dtype: str = "f32", chunk: int = 256) -> float:
    """Bytes of the footprint kernel's scratch for ``n_agents`` of sensing range ``max_range`` on a grid of
    ``spacing``: :class:`~taichi_cov.kernels.footprint.CoverageField`'s sizing, without importing Taichi."""
    per_axis = [math.ceil(2 * float(max_range) * (1 + 1e-9) / float(h)) + 3 for h in spacing]
    px, py, pz = per_axis
    rows = max(1, min(py, int(chunk) // pz))
    max_chunks = int(n_agents) * px * -(-py // rows)
    return float(max_chunks * rows * pz * (4 + (4 if dtype == "f32" else 8)) + max_chunks * SCRATCH_BYTES_PER_CHUNK)


def domain_surface(domain) -> float:
    """The domain's surface area [m²] (its mesh's for a mesh or a box union), for the stored-voxel estimate."""
    if isinstance(domain, Hemisphere):
        return 3.0 * math.pi * domain.radius ** 2  # the dome 2πR² and the floor πR²
    if isinstance(domain, Cuboid):
        lx, ly, lz = domain.size
        return 2.0 * (lx * ly + ly * lz + lx * lz)
    if isinstance(domain, MeshDomain):
        return float(domain.mesh.area)
    return float(domain.to_trimesh().area)


def estimate_memory(sc, domain=None, plots: bool = True) -> MemoryEstimate:
    """Peak bytes of a run of ``sc``, computed before anything grid-sized is allocated (deviation 115): the mask and
    the block-resolution tables per box voxel; the field's payload, layout and end-of-run copies per stored voxel
    (with ``plots``, the figures' and exports' too); the footprint kernel's scratch; a mesh's faces; the geodesic
    field and a decay map per box voxel."""
    domain = domain or build_domain(sc)
    lo, hi = domain.bounds
    h = [float(v) for v in sc.spacing]
    shape = tuple(max(1.0, float(math.ceil((float(hi[d]) - float(lo[d])) / h[d] - 1e-9)))
                  if math.isfinite((float(hi[d]) - float(lo[d])) / h[d]) else math.inf
                  for d in range(3))
    faces = int(len(domain.mesh.faces)) if isinstance(domain, MeshDomain) else 0
    box = math.prod(shape)
    if not math.isfinite(box):
        return MemoryEstimate(math.inf, shape, faces, box, box, 0.0)  # type: ignore[arg-type]
    inside = min(box, float(domain.volume) / math.prod(h))
    face = math.prod(h) ** (2.0 / 3.0)  # a voxel face's area (the geometric mean for an anisotropic grid)
    blocks_box = math.prod(-(-int(n) // 4) for n in shape) * 64.0
    stored = min(blocks_box, inside + STORED_PER_SURFACE_FACE * domain_surface(domain) / face)
    word = (4 if sc.dtype == "f32" else 8) + (8 if (sc.decay_rate or sc.decay_map) else 0) + (8 if sc.decay_map else 0)
    per_box = (BYTES_PER_BOX_VOXEL + (GEODESIC_BYTES_PER_BOX_VOXEL if sc.domain.distance == "geodesic" else 0)
               + (DECAY_MAP_BYTES_PER_BOX_VOXEL if sc.decay_map else 0))
    per_stored = word + LAYOUT_BYTES_PER_STORED_VOXEL
    state = (4 if sc.dtype == "f32" else 8) + (8 if (sc.decay_rate or sc.decay_map) else 0)  # deviation 127's copy
    end = state * inside + (RESULT_BYTES_PER_STORED_VOXEL + (PLOT_BYTES_PER_STORED_VOXEL if plots else 0.0)) * stored
    R = max((a.sensing_range for a in sc.agents), default=0.0)
    scratch = footprint_scratch_bytes(sc.n_agents, R, h, sc.dtype) if sc.n_agents else 0.0
    total = (BASE_BYTES + RUN_BYTES + per_box * box + per_stored * stored + scratch + BYTES_PER_MESH_FACE * faces
             + end)
    return MemoryEstimate(total, shape, faces, inside, stored, scratch, end)  # type: ignore[arg-type]


def available_memory() -> int:
    """Bytes this machine can give a new allocation without swapping (psutil's ``available``)."""
    from .files.guards import available_memory as avail

    return avail()


def check_memory(sc, max_memory: float | None = None, domain=None, plots: bool = True,
                 build_only: bool = False) -> MemoryEstimate:
    """Refuse (:class:`MemoryLimitError`) a run whose grid passes the field's 32-bit index range, or whose
    estimate exceeds ``max_memory`` or the available memory: before anything grid-sized is allocated.
    ``plots``: the run draws its figures and writes its exports (the CLI's default; ``--no-plots`` turns it off);
    ``build_only``: hold only the start-up and the steps to the limit (:func:`build_grid`: a simulation's own check;
    the CLI checks the whole run first)."""
    est = estimate_memory(sc, domain, plots)
    avail = available_memory()
    limit = avail if max_memory is None else min(float(max_memory), avail)
    need = est.build_bytes if build_only else est.bytes
    if not need <= limit:
        why = (f"the --max-memory limit {format_bytes(limit)}" if max_memory is not None and limit < avail
               else f"the available memory {format_bytes(limit)}")
        raise MemoryLimitError(f"{sc.source}: grid.spacing = {list(sc.spacing)} needs {est.describe()}, above "
                               f"{why}: use a coarser grid.spacing or a smaller domain")
    from geometry.blocks import check_index_limit

    try:  # the field's block table over the box, in Taichi's 32-bit index range
        check_index_limit(est.shape)
    except ValueError as exc:
        raise MemoryLimitError(f"{sc.source}: grid.spacing = {list(sc.spacing)} needs {est.describe()}: {exc}") from None
    return est


#: the largest fraction of the domain's voxels the station may fail to reach under ``distance = "geodesic"``
#: (README deviation 79): beyond it the station is enclosed or the domain falls apart, and the run is refused
MAX_UNREACHABLE_FRACTION = 0.2


def geodesic_for(sc, domain=None, grid=None):
    """The scenario's :class:`geometry.geodesic.GeodesicField` (g from O through the domain's voxels),
    or a :class:`ScenarioError` on ``domain.station`` naming the numbers when O reaches nothing or too little."""
    from geometry.geodesic import GeodesicInputError, geodesic_field

    domain = domain or build_domain(sc)
    grid = grid if grid is not None else build_grid(sc, domain)
    st = list(sc.domain.station)
    try:
        field = geodesic_field(grid)
    except GeodesicInputError as exc:
        raise ScenarioError(sc.source, "domain.station", st, f"reaches nothing: {exc}") from None
    frac = field.unreachable / max(field.n_domain, 1)
    if frac > MAX_UNREACHABLE_FRACTION:
        raise ScenarioError(
            sc.source, "domain.station", st,
            f"reaches only {field.n_domain - field.unreachable} of {field.n_domain} domain voxels: "
            f"{100 * frac:.3g} % are unreachable from O, above the allowed {100 * MAX_UNREACHABLE_FRACTION:g} % "
            "(an enclosed station or a domain in pieces: move the station or join the parts)")
    return field


# ----------------------------------------------------------------------------- mesh size before parsing

#: fewest bytes an ASCII STL facet takes ("facet normal 0 0 0 outer loop vertex 0 0 0 x3 endloop endfacet")
ASCII_STL_FACET_BYTES = 80
#: fewest bytes per triangle of a format whose header states no count (three 4-byte indices)
MIN_FACE_BYTES = 12


def mesh_face_count(path: str | Path) -> tuple[int, str]:
    """Faces of the mesh file at ``path`` without parsing it, and how they were found.

    Binary STL: the uint32 after the 80-byte header (checked against the file size); PLY: its
    ``element face N`` header line; OFF: the counts line; OBJ: the ``f`` lines (a byte scan);
    ASCII STL and other formats: an upper bound from the file size.
    """
    import struct

    p = Path(path)
    size = p.stat().st_size
    suffix = p.suffix.lower()
    with open(p, "rb") as fh:
        head = fh.read(4096)
    if suffix == ".stl":
        if size >= 84:
            n = struct.unpack("<I", head[80:84])[0]
            if 84 + 50 * n == size:
                return n, "binary STL header"
        return size // ASCII_STL_FACET_BYTES, "ASCII STL size bound"
    if suffix == ".ply":
        text = head.split(b"end_header", 1)[0].decode("latin-1")
        for line in text.splitlines():
            parts = line.split()
            if len(parts) == 3 and parts[0] == "element" and parts[1] == "face" and parts[2].isdigit():
                return int(parts[2]), "PLY header"
        return size // MIN_FACE_BYTES, "size bound"
    if suffix == ".off":
        lines = [ln.split(b"#", 1)[0].strip() for ln in head.splitlines()]
        lines = [ln for ln in lines if ln]
        if lines and lines[0].upper().endswith(b"OFF"):
            counts = (lines[0][3:].split() or (lines[1].split() if len(lines) > 1 else []))
            if len(counts) >= 2 and counts[1].isdigit():
                return int(counts[1]), "OFF header"
        return size // MIN_FACE_BYTES, "size bound"
    if suffix == ".obj":
        n, tail = 0, b"\n"
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 22), b""):
                n += (tail + block).count(b"\nf ")
                tail = block[-2:]
        return n, "OBJ face lines"
    return size // MIN_FACE_BYTES, "size bound"


def check_mesh_file(path: str | Path, max_memory: float | None, source: str, value: str) -> None:
    """Refuse a mesh path that is no regular file (a FIFO, a device, a folder: before anything opens it),
    or whose faces alone (from its header: :func:`mesh_face_count`) would exceed the memory limit
    (``max_memory``, else the process's limit: ``--max-memory`` or the available memory), before trimesh
    parses it (a 1.3 M-face mesh takes ~1.2 GiB and seconds to parse)."""
    from .files.guards import FileGuardError, memory_limit, regular_file

    try:
        regular_file(path, "mesh file")
    except FileGuardError as exc:
        raise ScenarioError(source, "domain.path", value, str(exc)) from None
    try:
        faces, how = mesh_face_count(path)
    except OSError as exc:
        raise ScenarioError(source, "domain.path", value, f"cannot be read ({exc.strerror or exc})") from None
    need = BASE_BYTES + BYTES_PER_MESH_FACE * faces
    avail = available_memory()
    limit = memory_limit() if max_memory is None else min(float(max_memory), avail)
    if need > limit:
        why = (f"the --max-memory limit {format_bytes(limit)}" if limit < avail
               else f"the available memory {format_bytes(limit)}")
        raise MemoryLimitError(f"{source}: domain.path = {value!r}: the mesh has {faces} faces ({how}, not parsed), "
                               f"needing ~{format_bytes(need)}, above {why}: simplify the mesh")


def check_scenario_mesh(scenario: str | Path, max_memory: float | None) -> None:
    """Before ``load_scenario`` (which parses a mesh to check the station): the process's memory limit is
    ``max_memory``, so that the mesh of the scenario — named by the file or by any of its bases — is held
    to it by :func:`build_domain`, from its header, once ``base =`` is resolved (issue 31)."""
    from .files.guards import set_memory_limit

    if max_memory is not None:
        set_memory_limit(max_memory)
