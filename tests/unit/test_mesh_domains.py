"""Mesh domains as users have them: CAD units, an offset, the charging station on the floor."""
import numpy as np
import pytest
import trimesh

from taichi_cov.domain import build_domain, build_grid
from taichi_cov.errors import ScenarioError
from taichi_cov.scenario import scenario_from_dict, to_toml


def pocket_part_mm() -> trimesh.Trimesh:
    """A 5000 x 2500 x 1400 mm block with a 1000 mm wide, 600 mm deep pocket cut across its top
    (x in 2000..3000 mm, z above 800 mm), its corner at (100, 200, 50) mm: a CAD part in millimetres."""
    xz = np.array([[0, 0], [2000, 0], [3000, 0], [5000, 0], [5000, 1400], [3000, 1400], [3000, 800],
                   [2000, 800], [2000, 1400], [0, 1400]], dtype=float)
    tris = np.array([[0, 1, 7], [0, 7, 8], [0, 8, 9], [1, 2, 6], [1, 6, 7], [2, 3, 4], [2, 4, 6], [6, 4, 5]])
    prism = trimesh.creation.extrude_triangulation(xz, tris, height=2500.0)
    v = np.asarray(prism.vertices)[:, [0, 2, 1]] + [100.0, 200.0, 50.0]  # extruded along y
    mesh = trimesh.Trimesh(v, prism.faces, process=True)
    mesh.fix_normals()
    assert mesh.is_watertight
    return mesh


@pytest.fixture(scope="module")
def part(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "part_mm.stl"
    pocket_part_mm().export(path)
    return path


def scenario(part, protocol="hybrid", agents=None, **domain):
    data = {"name": "part", "protocol": protocol, "domain": {"kind": "mesh", "path": str(part), **domain},
            "grid": {"spacing": 0.1}, "defaults": {"sensing_range": 0.6, "body_radius": 0.15, "u_max": 0.3,
                                                   "k_u": 0.05, "k_v": 0.05, "k_w": 0.05, "k_s": 0.1},
            "battery": {"t_star": 300.0, "lifespans": [300.0]}, "automaton": {"kappa": 0.5},
            "agents": agents or [{}, {}]}
    return scenario_from_dict(data, source="part.toml")


# after units = "mm" the part spans (0.1, 0.2, 0.05) .. (5.1, 2.7, 1.45) m; a floor point under the left block:
FLOOR = [1.0, 1.45, 0.05]


def test_units_and_scale_put_the_part_in_metres_with_the_station_at_O(part):
    for kw in ({"units": "mm"}, {"scale": 0.001}, {"scale": [0.001, 0.001, 0.001]}):
        sc = scenario(part, station=FLOOR, **kw)
        lo, hi = build_domain(sc).bounds
        assert np.allclose(lo, [0.1 - 1.0, 0.2 - 1.45, 0.0]) and np.allclose(hi, [5.1 - 1.0, 2.7 - 1.45, 1.4])
    dom = build_domain(sc)
    assert dom.volume == pytest.approx(5.0 * 2.5 * 1.4 - 1.0 * 2.5 * 0.6, rel=1e-9)
    # the pocket (x 2..3 m in the part, 1.0..2.0 m from the station) is outside above z = 0.75 m
    assert not dom.contains(np.array([[1.6, 0.0, 1.2]]))[0] and dom.contains(np.array([[1.6, 0.0, 0.5]]))[0]
    assert build_grid(sc, dom).n_domain > 0


def test_offset_is_applied_after_the_scale(part):
    sc = scenario(part, units="mm", offset=[-0.1, -0.2, -0.05], station=[1.0, 1.0, 0.0])
    lo, hi = build_domain(sc).bounds
    assert np.allclose(lo, [-1.0, -1.0, 0.0]) and np.allclose(hi, [4.0, 1.5, 1.4])


def test_a_station_off_the_part_is_refused_with_the_parts_extent(part):
    with pytest.raises(ScenarioError, match=r"domain\.station.*inside the mesh or on its floor.*0\.1, 0\.2, 0\.05"):
        scenario(part, units="mm")  # O = (0, 0, 0) is outside the part's corner at (0.1, 0.2, 0.05) m
    with pytest.raises(ScenarioError, match=r"domain\.station"):
        scenario(part, units="mm", station=[2.5, 1.45, 1.2])  # in the pocket: outside the solid
    with pytest.raises(ScenarioError, match=r"domain\.station"):
        scenario(part, units="mm", station=[1.0, 1.45, 0.04])  # 1 cm below the floor
    scenario(part, units="mm", station=[1.0, 1.45, 0.0505])  # within the tolerance above the floor
    scenario(part, units="mm", station=[1.0, 1.45, 0.7])  # inside


def test_bad_scale_and_units_are_refused_naming_the_field(part):
    with pytest.raises(ScenarioError, match=r"domain\.scale.*> 0"):
        scenario(part, scale=-0.001, station=FLOOR)
    with pytest.raises(ScenarioError, match=r"domain\.scale\[1\].*> 0"):
        scenario(part, scale=[0.001, 0.0, 0.001], station=FLOOR)
    with pytest.raises(ScenarioError, match=r"domain\.scale.*list of 3"):
        scenario(part, scale=[0.001, 0.001], station=FLOOR)
    with pytest.raises(ScenarioError, match=r"domain\.units.*'mm', 'cm', 'm'"):
        scenario(part, units="inch", station=FLOOR)
    with pytest.raises(ScenarioError, match=r"domain\.units.*not both"):
        scenario(part, units="mm", scale=0.001, station=FLOOR)
    with pytest.raises(ScenarioError, match=r"domain\.offset.*list of 3"):
        scenario(part, units="mm", offset=[1.0], station=FLOOR)


def test_hybrid_does_not_check_the_agents_unused_default_position(part):
    # every hybrid agent starts at O on the floor, which is on the mesh's boundary: not refused
    sc = scenario(part, units="mm", station=FLOOR)
    assert all(a.position == (0.0, 0.0, 0.0) for a in sc.agents)
    # the local protocol starts agents where they are: [0, 0, 0] on the boundary is refused
    with pytest.raises(ScenarioError, match=r"agents\[0\]\.position.*inside the domain"):
        scenario(part, protocol="local", units="mm", station=FLOOR)
    scenario(part, protocol="local", units="mm", station=FLOOR,
             agents=[{"position": [0.5, 0.0, 0.5]}, {"position": [-0.5, 0.0, 0.5]}])


def test_fields_of_other_domain_kinds_are_not_validated(part):
    cub = scenario_from_dict({"domain": {"kind": "cuboid", "size": [2.0, 2.0, 2.0], "radius": -1.0, "path": "",
                                         "scale": -3.0, "station": [9.0, 9.0, 9.0]},
                              "agents": [{"position": [0.0, 0.0, 1.0]}], "defaults": {"sensing_range": 1.0},
                              "grid": {"spacing": 0.2}})
    assert build_domain(cub).bounds[1][2] == 2.0
    mesh = scenario(part, units="mm", station=FLOOR, radius=-1.0, size=[0.0, 0.0, 0.0])
    assert build_domain(mesh).volume > 0


def test_a_resolved_mesh_scenario_loads_again(part, tmp_path):
    sc = scenario(part, units="mm", offset=[0.0, 0.0, -0.05], station=[1.0, 1.45, 0.0])
    (tmp_path / "s.toml").write_text(to_toml(sc))
    from taichi_cov.scenario import load_scenario

    again = load_scenario(tmp_path / "s.toml")
    assert again.domain.scale == sc.domain.scale and again.domain.station == sc.domain.station
    assert np.allclose(build_domain(again).bounds[0], build_domain(sc).bounds[0])
