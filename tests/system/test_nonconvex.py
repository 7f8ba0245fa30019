"""Issue 23: non-convex domains. The TARDIS case rebuilt from boxes (a part of the domain behind a
one-voxel wall from the station), the star-shape check of ``distance = "norm"``, and the bad stations."""
from __future__ import annotations

import re

import pytest

from geometry.geodesic import hidden_voxels
from taichi_cov.cli import main
from taichi_cov.domain import build_domain
from taichi_cov.errors import ScenarioError
from taichi_cov.scenario import load_scenario, scenario_from_dict, to_toml
from taichi_cov.step.simulation import Simulation

TARDIS = [[-3, -3, 0, 4, 4, 3], [4, 2.5, 0, 4.5, 4, 3], [4.5, -3, 0, 9, 4, 3]]


def tardis(distance: str | None = "geodesic", boxes=TARDIS, t_final: float = 240.0, **domain):
    dom = {"kind": "boxes", "boxes": boxes, **domain}
    if distance is not None:
        dom["distance"] = distance
    return {
        "name": "tardis-boxes", "protocol": "hybrid", "seed": 1, "domain": dom,
        "grid": {"spacing": 0.5},
        "time": {"dt": 0.2, "t_final": t_final, "log_every": 1.0},
        "coverage": {"c_star": 3.0},
        "battery": {"t_star": 60.0, "lifespans": [55.0, 60.0], "schedule": "theorem3"},
        "automaton": {"eps1": 50.0, "eps2": 0.5, "eps3": 0.3, "kappa": 1.5, "scan_yaw_rate": 1.0},
        "defaults": {"sensing_range": 2.5, "body_radius": 0.3, "mu": 20.0, "u_max": 1.0, "yaw_rate_max": 1.0,
                     "k_u": 0.05, "k_v": 0.05, "k_w": 0.05, "k_s": 0.05},
        "agents": [{}, {}, {}],
    }


def _safe_run(t_final: float):
    sim = Simulation(scenario_from_dict(tardis(t_final=t_final), source="tardis"))
    sim.run(t_final)
    s = sim.summary()
    assert s["strandings"] == [] and s["collisions"] == 0
    assert len(s["landings"]) >= 3 * int(t_final // 60) - 3  # every sortie but the last ones lands
    assert all(r["distance_from_O"] <= sim.scenario.automaton.eps2 for r in s["landings"])
    assert s["geodesic"]["unreachable_voxels"] == 0
    return s


def test_the_part_behind_the_wall_is_covered_and_every_agent_gets_home():
    s = _safe_run(240.0)
    assert s["error_reduction"] > 0.5


@pytest.mark.slow
def test_the_tardis_case_flies_600_s_without_strandings_or_collisions():
    s = _safe_run(600.0)
    assert s["error_reduction"] > 0.9


def test_norm_is_refused_at_load_with_the_hidden_voxel_count():
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(tardis("norm"), source="tardis")
    sc = scenario_from_dict(tardis("geodesic"), source="tardis")
    dom = build_domain(sc)
    hidden = hidden_voxels(dom, dom.make_grid(sc.spacing))
    assert hidden > 0
    msg = str(exc.value)
    assert exc.value.field == "domain.distance"
    assert f"{hidden} of {dom.make_grid(sc.spacing).n_domain} domain voxels" in msg and 'geodesic' in msg


def test_norm_is_accepted_for_a_star_shaped_union():
    sc = scenario_from_dict(tardis("norm", boxes=[[-3, -3, 0, 4, 4, 3], [4, -3, 0, 9, 4, 3]]), source="l")
    assert sc.domain.distance == "norm"


def test_the_distance_defaults_by_kind_and_round_trips():
    assert scenario_from_dict(tardis(None), source="t").domain.distance == "geodesic"
    assert load_scenario("experiment").domain.distance == "norm"
    sc = scenario_from_dict(tardis(None), source="t")
    assert "distance" not in to_toml(sc)  # the default is not written: paper scenarios' TOML is unchanged
    d = tardis()
    d["domain"] = {"kind": "hemisphere", "radius": 6.0, "distance": "geodesic"}
    text = to_toml(scenario_from_dict(d, source="h"))
    assert 'distance = "geodesic"' in text
    assert scenario_from_dict(__import__("tomllib").loads(text), source="h").domain.distance == "geodesic"


@pytest.mark.parametrize("field, value, fragment", [
    ("distance", "euclid", 'must be "norm"'),
    ("boxes", [[0, 0, 0, 1, 1]], "must be a list of 6 numbers"),
    ("boxes", [[0, 0, 0, 1, 0, 1]], "x1 > x0, y1 > y0, z1 > z0"),
    ("boxes", [], "non-empty array"),
])
def test_bad_box_fields_are_named(field, value, fragment):
    d = tardis()
    d["domain"][field] = value
    with pytest.raises(ScenarioError, match=re.escape(fragment)):
        scenario_from_dict(d, source="bad")


def _cli(tmp_path, capsys, d):
    from taichi_cov.scenario import toml_dumps

    p = tmp_path / "sc.toml"
    p.write_text(toml_dumps(d))
    code = main(["run", str(p), "--out", str(tmp_path / "out"), "--no-plots", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    return code, err


def test_a_station_outside_the_boxes_is_one_line_and_exit_2(tmp_path, capsys):
    code, err = _cli(tmp_path, capsys, tardis(station=[20.0, 0.0, 0.0]))
    assert code == 2 and len(err.splitlines()) == 1
    assert "domain.station" in err and "must lie inside the boxes" in err


def test_an_enclosed_station_is_one_line_and_exit_2(tmp_path, capsys):
    rooms = [[-1, -1, 0, 1, 1, 2], [2, -3, 0, 9, 4, 3]]  # the station's closet has no door
    code, err = _cli(tmp_path, capsys, tardis(boxes=rooms))
    assert code == 2 and len(err.splitlines()) == 1
    closet = int((2 / 0.5) ** 3)  # the 2 m cube's voxels
    assert "domain.station" in err and f"reaches only {closet} of" in err and "% are unreachable" in err
    assert (tmp_path / "out").exists() is False


def test_a_station_that_reaches_nothing_is_one_line_and_exit_2(tmp_path, capsys):
    rooms = [[-0.1, -0.1, 0, 0.1, 0.1, 0.2], [2, -3, 0, 9, 4, 3]]  # O's box holds no voxel centre
    code, err = _cli(tmp_path, capsys, tardis(boxes=rooms))
    assert code == 2 and len(err.splitlines()) == 1
    assert "reaches nothing: no domain voxel centre lies within 0.866 m of the station O" in err


def test_the_building_is_within_the_bound_and_reaches_everything():
    from taichi_cov.domain import geodesic_for
    from taichi_cov.scenario import team_size_check

    sc = load_scenario("building")
    f = geodesic_for(sc)
    b = team_size_check(sc, f.R_D)
    assert b.feasible and f.unreachable == 0
    from geometry.shells import domain_radius

    assert f.R_D > 1.3 * domain_radius(build_domain(sc))  # the way up the stairwell is far longer than |p|


def test_planning_by_block_reads_the_geodesic_shells():
    """Under ``geodesic`` the planner's shell voxels (NumPy by block, blocks chosen by g's range over them) are
    exactly the reachable voxels with inner < g <= outer, eq. 51's arrival voxels come in g order, and the
    planning kernel (ρ from the position) is not attached."""
    import numpy as np

    from geometry.cubes import CubeGrid
    from geometry.shells import shell_norm
    from taichi_cov.protocol.planning import ShellBlocks, arrival_points, cube_sums

    sim = Simulation(scenario_from_dict(tardis(), source="tardis"))
    try:
        f, grid, dom = sim.geodesic, sim.grid, sim.domain
        assert sim.protocol._kernel is None
        blocks = ShellBlocks(grid, dom, block=4, geodesic=f)
        cubes = CubeGrid.build(grid, 2.0)
        rng = np.random.default_rng(5)
        q = rng.uniform(0.0, 6.0, grid.shape)
        read_q = lambda ijk: q[ijk[:, 0], ijk[:, 1], ijk[:, 2]]  # noqa: E731
        differs = False
        for inner, outer in [(0.0, 3.0), (3.0, 7.5), (7.5, 11.0), (9.0, f.R_D)]:
            ijk, cen = blocks.shell_voxels(inner, outer)
            want = np.argwhere(grid.mask & (f.g > inner) & (f.g <= outer))
            assert sorted(map(tuple, ijk.tolist())) == sorted(map(tuple, want.tolist())), (inner, outer)
            rho = shell_norm(dom, grid.origin + (want + 0.5) * grid.spacing)
            differs |= not np.all((rho > inner) & (rho <= outer))  # a Euclidean shell would be another set
            s = cube_sums(blocks, cubes, inner, outer, np.zeros((0, 3)), np.zeros(0), 3.0, read_q)
            lab = cubes.cube_of(want)
            assert np.array_equal(s.counts, np.bincount(lab, minlength=cubes.n_cubes))
            np.testing.assert_allclose(s.capped, np.bincount(lab, weights=np.minimum(3.0, read_q(want)),
                                                             minlength=cubes.n_cubes), rtol=1e-12)
        assert differs
        p = np.array([6.0, 0.0, 1.5])  # behind the wall: g ~ 8.7 m, |p| ~ 6.2 m
        pts, _ = arrival_points(grid, dom, p, 2.5, 7.5, 11.0, np.zeros((0, 3)), np.zeros(0), 3.0, read_q, geodesic=f)
        ijk = grid.index_of(pts)
        g = f.g[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        assert len(g) > 0 and np.all((g > 7.5) & (g <= 11.0)) and np.all(np.diff(g) >= 0)
    finally:
        sim.close()
