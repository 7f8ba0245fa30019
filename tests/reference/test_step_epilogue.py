"""The footprint kernel's epilogue (issue 22) against its NumPy references, on random teams.

The guards' inputs and the twelve guards against ``HybridProtocol.guard_input`` and ``automaton.EDGES``/
``next_modes``; a_i0..a_i5 against ``Simulation.local_integrals``; the linear law's command against
``GradientLaw.command_batch``. On the CPU the operations are the references' in their order and the
kernel's cos/sin are libm's, as NumPy's are here: the guards, their inputs and the level-flight integrals
are compared bitwise. Under a general attitude LLVM's fast-math reassociates R_1ᵀ's sums of products, so
a_i1..a_i3 there agree to 1e-12 of the agent's largest |a_ik| (measured: ≤ 3e-16).
"""
from types import SimpleNamespace

import numpy as np
import pytest

from controllers.gradient import GradientLaw
from geometry.domains import Cuboid, Hemisphere
from geometry.grid import Grid
from geometry.shells import shell_norm, shell_scale
from taichi_cov import kernels as K
from taichi_cov import load_scenario
from taichi_cov.protocol.automaton import EDGES, Guards, Mode, next_modes
from taichi_cov.control import LinearLocalLaw, LocalViews, linear_local_commands
from taichi_cov.protocol.hybrid import HybridProtocol
from taichi_cov.kernels.epilogue import EDGE_TABLE
from taichi_cov.step.simulation import Simulation
from taichi_cov.protocol.state import AgentState, TeamState

C_STAR = 10.0
N = 24
DOMAINS = {"hemisphere": Hemisphere(2.0), "cuboid": Cuboid((3.0, 2.5, 1.6))}


def _field(rng, domain, dtype):
    shape = (30, 28, 18)
    origin = np.array([-1.5, -1.4, 0.0])
    h = [0.1, 0.1, 0.1]
    grid = Grid(origin, h, np.ones(shape, bool))
    field = K.acquire_field(grid, C_STAR, N, max_range=1.0, dtype=dtype, chunk=64, shell_scale=shell_scale(domain))
    field.load(rng.uniform(0, 1.2 * C_STAR, shape))
    return grid, field


def _team(rng, level: bool):
    """Random poses, shells and protocol memory of N agents: every mode, in and out of the subdomain, at and away
    from the targets, yaw errors around ±π and ±ε3, wp_index around 13, sweeps around their end, one outer agent."""
    st = AgentState.initial([SimpleNamespace(position=(0, 0, 1), yaw=0.0)] * N)
    st.position[:] = rng.uniform([-1.2, -1.2, 0.1], [1.2, 1.2, 1.5], (N, 3))
    st.yaw[:] = rng.choice([np.pi, -np.pi + 1e-15, 0.0, 3.0], N) * (rng.uniform(size=N) < 0.3) + \
        rng.uniform(-np.pi, np.pi, N) * (rng.uniform(size=N) >= 0.3)
    if not level:
        st.pitch[:] = rng.uniform(-0.4, 0.4, N) * (rng.uniform(size=N) < 0.7)
        st.roll[:] = rng.uniform(-0.4, 0.4, N) * (rng.uniform(size=N) < 0.7)
    st.mode[:] = rng.integers(0, 6, N)
    st.airborne[:] = st.mode != int(Mode.GROUND)
    st.airborne[rng.integers(0, N)] = False
    rho = np.linalg.norm(st.position, axis=1)
    st.shell[:, 0] = rho * rng.uniform(0.2, 0.9, N)
    st.shell[:, 1] = rho * rng.choice([0.8, 1.0, 1.2], N)  # outside, on the boundary (Euclidean), inside
    guards = Guards(eps1=1.0, eps2=0.2, eps3=0.3, dpsi=rng.choice([0.0, 0.1]))
    near = rng.uniform(0, 2 * guards.eps2, N)[:, None] * _unit(rng)
    st.target[:] = st.position + near
    st.has_subwaypoints[:] = rng.uniform(size=N) < 0.8
    st.wp_index[:] = rng.integers(1, 16, N)
    st.subwaypoints[:] = rng.uniform(-1, 1, st.subwaypoints.shape)
    k = np.minimum(st.wp_index, 13) - 1
    st.subwaypoints[np.arange(N), k] = st.position + rng.uniform(0, 2 * guards.eps2, N)[:, None] * _unit(rng)
    err = rng.choice([np.pi, -np.pi, guards.eps3, -guards.eps3, 0.0], N) + rng.normal(0, 0.05, N)
    st.target_yaw[:] = st.yaw - err
    sweep = 2 * np.pi - guards.dpsi
    st.yaw_swept[:] = np.maximum(0.0, sweep + rng.choice([-0.1, 0.0, 0.1], N) * rng.uniform(size=N))
    team = TeamState(outer_agent=int(rng.integers(-1, N)))
    return st, team, guards


def _unit(rng):
    v = rng.normal(size=(N, 3))
    return v / np.linalg.norm(v, axis=1)[:, None]


def _step(field, st, team, guards, domain, law=None):
    """One footprint step with the epilogue's inputs written as the simulation writes them."""
    proto = SimpleNamespace(geodesic=None, guards=guards, _ids=np.arange(N))
    assert HybridProtocol.stage_guard_inputs(proto, st, team, field.stage_inputs)
    field.stage_inputs["roll"] = st.roll
    if law is not None:
        field.stage_inputs["gains"] = law.gains
        field.stage_inputs["a_columns"] = law.a_columns
    agents = np.zeros(N, dtype=K.AGENT_DTYPE)
    agents["position"], agents["yaw"], agents["pitch"] = st.position, st.yaw, st.pitch
    agents["sensing_range"], agents["half_angle"], agents["mu"], agents["body_radius"] = 0.8, 0.9, 50.0, 0.1
    agents["shell_inner"], agents["shell_outer"] = st.shell[:, 0], st.shell[:, 1]
    active = st.airborne & (np.arange(N) % 5 != 0)  # a dropout: airborne, not sensing (ê_i = 0)
    out = field.footprint_step(agents, active, np.zeros((N, N), bool), dt=0.0)
    return out, field.stage_outputs()


def _guard_reference(st, team, guards, domain, out, vol):
    air = st.airborne.nonzero()[0]
    proto = SimpleNamespace(_rho=lambda p: shell_norm(domain, p))
    x = HybridProtocol.guard_input(proto, st, team, out["e_hat_aug"][air] * vol, air)
    return air, x


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("where", sorted(DOMAINS))
def test_the_kernels_guards_are_the_automatons_on_random_teams(arch, dtypes, seed, where):
    rng = np.random.default_rng(seed)
    domain = DOMAINS[where]
    grid, field = _field(rng, domain, dtypes[seed % len(dtypes)])
    try:
        if not field.epilogue:
            pytest.skip(f"arch {arch}: no epilogue (the host computes the trigonometry; the NumPy guards run)")
        st, team, guards = _team(rng, level=seed % 3 != 0)
        out, _ = _step(field, st, team, guards, domain)
        e = np.abs(out["e_hat_aug"][st.airborne] * grid.voxel_volume)
        guards = Guards(eps1=float(np.median(e[e > 0])), eps2=guards.eps2, eps3=guards.eps3, dpsi=guards.dpsi)
        out, so = _step(field, st, team, guards, domain)  # dt = 0: Q, hence ê_i, as before; ε1 splits the team
    finally:
        K.release_field(field)
    air, x = _guard_reference(st, team, guards, domain, out, grid.voxel_volume)
    s = so[air]
    assert np.array_equal(s["in_subdomain"] == 1, x.in_subdomain)
    assert 0 < x.in_subdomain.sum() < len(air)
    assert np.array_equal(np.where(s["dist_to_target"] < 0, np.inf, s["dist_to_target"]), x.dist_to_target)
    assert np.array_equal(s["yaw_error"], x.yaw_error)
    bits = s["guards"].astype(np.int64)
    for k, (src, edges) in enumerate((src, dst_guard) for src, e in EDGES.items() for dst_guard in e):
        dst, guard = edges
        assert EDGE_TABLE[k][:2] == (int(src), int(dst))
        want = np.broadcast_to(guard(x, guards), len(air))
        assert np.array_equal((bits >> k) & 1 == 1, want), guard.__name__
    want = next_modes(st.mode[air], x, guards)
    assert np.array_equal(s["next_mode"], want)
    assert (want != st.mode[air]).any()


def test_the_kernel_refuses_guard_inputs_guard_input_refuses(arch):
    rng = np.random.default_rng(3)
    domain = DOMAINS["hemisphere"]
    grid, field = _field(rng, domain, "f32")
    try:
        if not field.epilogue:
            pytest.skip(f"arch {arch}: no epilogue")
        st, team, guards = _team(rng, level=True)
        st.airborne[:2] = True
        st.wp_index[0] = 0
        st.yaw_swept[1] = -1.0
        _, so = _step(field, st, team, guards, domain)
    finally:
        K.release_field(field)
    assert so["next_mode"][0] == -1 and so["next_mode"][1] == -1 and so["next_mode"][2:].min() >= 0


@pytest.mark.parametrize("seed", range(6))
def test_the_kernels_body_integrals_and_linear_law_are_the_references(arch, dtypes, seed):
    rng = np.random.default_rng(100 + seed)
    domain = DOMAINS["hemisphere"]
    grid, field = _field(rng, domain, dtypes[seed % len(dtypes)])
    level = seed < 2
    law = LinearLocalLaw(tuple(rng.uniform(-2, 2, 4)), (1, 2, 3, 5))
    try:
        if not field.epilogue:
            pytest.skip(f"arch {arch}: no epilogue")
        st, team, guards = _team(rng, level=level)
        out, so = _step(field, st, team, guards, domain, law)
    finally:
        K.release_field(field)
    sim = SimpleNamespace(state=st, vol=grid.voxel_volume)
    want = Simulation.local_integrals(sim, out)
    assert np.abs(want[:, 1:]).max() > 0
    exact = arch == "cpu" and level  # libm's cos/sin, as NumPy's here; R_1ᵀ reassociated under a general attitude
    scale = np.abs(want).max(axis=1, keepdims=True)
    if exact:
        assert np.array_equal(so["a"], want)
    else:
        assert np.all(np.abs(so["a"] - want) <= 1e-12 * scale)
    spec = SimpleNamespace(k_u=law.gains[0], k_v=law.gains[1], k_w=law.gains[2], k_s=law.gains[3])
    z = np.zeros(N)
    views = LocalViews(agent=np.arange(N), time=0.0, position=st.position, yaw=st.yaw, a=want, e_hat=z, e_hat_aug=z,
                       positions=st.position, voltages=z, specs=())
    cmd = GradientLaw(spec).command_batch(views)
    if exact:
        assert np.array_equal(so["command"], cmd)
    else:
        assert np.all(np.abs(so["command"] - cmd) <= 1e-12 * scale * np.abs(law.gains).max())


def test_a_linear_law_picks_its_a_columns(arch):
    rng = np.random.default_rng(7)
    grid, field = _field(rng, DOMAINS["hemisphere"], "f32")
    law = LinearLocalLaw((1.0, -2.0, 3.0, 0.5), (0, 4, 4, 2))
    try:
        if not field.epilogue:
            pytest.skip(f"arch {arch}: no epilogue")
        st, team, guards = _team(rng, level=False)
        _, so = _step(field, st, team, guards, DOMAINS["hemisphere"], law)
    finally:
        K.release_field(field)
    assert np.array_equal(so["command"], linear_local_commands(so["a"], law.gains, law.a_columns))


@pytest.mark.parametrize("name", ["hemisphere-10", "experiment"])
def test_a_run_with_the_kernels_guards_and_compiled_law_is_bitwise_the_numpy_run(arch, monkeypatch, name):
    """The same run three ways: NumPy guards and plug-in calls, the kernel's guards and plug-in calls on the
    kernel's a_ik, the kernel's guards and the compiled gradient law. Every state array bitwise equal."""
    if arch not in ("cpu", "cuda"):
        pytest.skip(f"arch {arch}: no epilogue (the host computes the trigonometry): the NumPy path runs")
    sc = load_scenario(name).with_overrides(t_final=60.0, snapshot_every=0.0)
    steps = int(round(60.0 / sc.dt))
    runs = []
    for how in ("numpy", "kernel", "compiled"):
        if how == "compiled":
            monkeypatch.undo()  # GradientLaw's own compiled form
        else:
            monkeypatch.setattr(GradientLaw, "compiled_form", lambda self: None)
        with Simulation(sc, arch=arch) as sim:
            sim._use_epilogue = how != "numpy"
            sim.step(steps)
            assert (sim._proposed is not None) == (how != "numpy")  # the path under test ran
            assert (sim._compiled is not None and sim._compiled[1] is not None) == (how == "compiled")
            runs.append((sim.state.arrays(), sim.field.to_numpy(), sim.controller_time["local"][1],
                         sim.team.plans, sim.summary()["controllers"]["local_calls"]))
    (a0, q0, c0, p0, l0) = runs[0]
    assert p0 > 0 and c0 > 0
    for arrays, q, calls, plans, local_calls in runs[1:]:
        assert np.array_equal(q, q0)
        for key, v in a0.items():
            assert np.array_equal(arrays[key], v, equal_nan=True), key
        assert (calls, plans, local_calls) == (c0, p0, l0)
