"""Shared set-up for the footprint benchmarks: grids, agents' params and neighbour lists built directly.

The work does not go through :class:`taichi_cov.step.simulation.Simulation`: positions and headings
come from the scenario file (or a ring layout), so the measured workload stays fixed.
"""
from __future__ import annotations

import math
import os
import platform
import time

import numpy as np

from geometry.domains import Hemisphere
from taichi_cov import kernels as K


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(arch: str) -> dict:
    import taichi as ti

    threads = ti.lang.impl.current_cfg().cpu_max_num_threads if arch == "cpu" else None
    return {"arch": arch, "cpu": cpu_name(), "cpu_threads": threads, "os_cpus": os.cpu_count(),
            "taichi": ".".join(map(str, ti.__version__))}


def params_from_specs(specs) -> np.ndarray:
    """(N,) AGENT_DTYPE from a scenario's agent specs (initial pose, whole shell)."""
    p = np.zeros(len(specs), dtype=K.AGENT_DTYPE)
    for i, a in enumerate(specs):
        p["position"][i] = a.position
        p["yaw"][i] = a.yaw
        p["sensing_range"][i], p["half_angle"][i], p["mu"][i] = a.sensing_range, a.half_angle, a.mu
        p["body_radius"][i] = a.body_radius
    p["shell_inner"], p["shell_outer"] = -1.0, 1e30
    return p


def ring_params(n: int, R: float = 10.0, alpha: float = math.pi / 3, mu: float = 100.0, body: float = 0.5) -> np.ndarray:
    """n agents on rings of 10 per ring (radii 10, 20, 30, ... m; heights 5, 12, 19, ... m), looking outwards."""
    p = np.zeros(n, dtype=K.AGENT_DTYPE)
    for i in range(n):
        ring, slot = divmod(i, 10)
        per = min(10, n - 10 * ring)
        yaw = 2 * math.pi * slot / per + 0.3 * ring
        rad, z = 10.0 * (ring + 1), 5.0 + 7.0 * ring
        p["position"][i] = rad * math.cos(yaw), rad * math.sin(yaw), z
        p["yaw"][i] = yaw
    p["sensing_range"], p["half_angle"], p["mu"], p["body_radius"] = R, alpha, mu, body
    p["shell_inner"], p["shell_outer"] = -1.0, 1e30
    return p


def hemisphere_grid(radius: float, spacing: float = 1.0):
    return Hemisphere(radius=radius).make_grid(spacing)


def neighbours(params: np.ndarray, active: np.ndarray) -> np.ndarray:
    """As Simulation._neighbours: (N, N) bool, row i the active agents whose avoidance ball can reach i's footprint."""
    pos, R, body = params["position"], params["sensing_range"], params["body_radius"]
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
    reach = 2 * R[:, None] + body[:, None] + body[None, :]
    adj = (d <= reach) & np.asarray(active, bool)[None, :]
    np.fill_diagonal(adj, False)
    return adj


def make_field(grid, c_star: float, params: np.ndarray, dtype: str = "f32", seed: int = 0, **kw) -> K.CoverageField:
    field = K.CoverageField(grid, c_star, len(params), max_range=float(params["sensing_range"].max()), dtype=dtype, **kw)
    rng = np.random.default_rng(seed)
    field.load(np.where(grid.mask, rng.uniform(0, c_star, grid.shape), 0.0))
    return field


def time_taichi(field, params, active, nbrs, steps: int, dt: float = 1e-6, repeats: int = 3):
    """Best of ``repeats`` mean step times [s] (dt tiny so every step does the same work) and the last output."""
    out = field.footprint_step(params, active, nbrs, dt)  # compile
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            out = field.footprint_step(params, active, nbrs, dt)
        best = min(best, (time.perf_counter() - t0) / steps)
    return best, out


def time_many(cases, steps: int, rounds: int = 7, dt: float = 1e-6):
    """Interleaved timing of several (field, params, active, nbrs) cases on a shared, noisy machine:
    ``rounds`` bursts of ``steps`` steps per case, round-robin; the best mean step time [s] per case
    and each case's last output."""
    outs = [f.footprint_step(p, a, nb, dt) for f, p, a, nb in cases]  # compile
    best = [math.inf] * len(cases)
    for _ in range(rounds):
        for c, (f, p, a, nb) in enumerate(cases):
            t0 = time.perf_counter()
            for _ in range(steps):
                outs[c] = f.footprint_step(p, a, nb, dt)
            best[c] = min(best[c], (time.perf_counter() - t0) / steps)
    return best, outs


def time_numpy(grid, Q, params, active, c_star: float, steps: int, dt: float = 1e-6):
    """The NumPy reference on the same boxes: mean step time [s] and footprint voxels per step."""
    from taichi_cov.model import reference as ref

    n = len(params)
    lo, dims = K.footprint_boxes(grid, params, active)
    centres = grid.centres()
    Q = Q.copy()
    boxes = []
    for i in range(n):
        sl = tuple(slice(lo[i, d], lo[i, d] + dims[i, d]) for d in range(3))
        m = grid.mask[sl]
        boxes.append((sl, centres[sl][m], m))
    foot = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        foot = 0
        for i in range(n):
            sl, pts, m = boxes[i]
            if not len(pts):
                continue
            qv = Q[sl][m]
            w = ref.augmentation_weight(pts, i, params["position"], params["sensing_range"], params["body_radius"],
                                        (-1.0, 1e30))
            pose = ref.Pose(params["position"][i], params["yaw"][i], params["pitch"][i])
            sensor = ref.Sensor(params["sensing_range"][i], params["half_angle"][i], params["mu"][i])
            sensed = ref.sensing_with_gradient(pts, pose, sensor)  # S_i once, for the integrals and the update
            r = ref.footprint_integrals(pts, qv, w, pose, sensor, c_star, grid.voxel_volume, sensed=sensed)
            Q[sl][m] = qv + sensed[0] * dt
            foot += r["footprint_voxels"]
    return (time.perf_counter() - t0) / steps, foot
