"""One point of a scale study: a whole run of a scenario with the protocol, timed and measured in this process.

Imports are absolute and touch only the long-standing API (``load_scenario``, ``Simulation``,
``check_memory``, ``Simulation.checkpoint``), so ``benchmarks/scaling.py`` can load this file by
path under an older checkout and measure before and after with the same code.
"""
from __future__ import annotations

import dataclasses
import os
import resource
import tempfile
import time


def _rss() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def peak_rss() -> int:
    """Peak resident set size of this process so far, bytes: VmHWM of its address space (ru_maxrss, where
    there is no /proc, also counts the parent's RSS when the process was vforked from it)."""
    try:
        with open("/proc/self/status") as fh:
            return next(int(ln.split()[1]) * 1024 for ln in fh if ln.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def variant(base, radius: float | None = None, spacing: float | None = None):
    """The base scenario (a built-in name, a path or a Scenario) with a new hemisphere radius and grid spacing."""
    from taichi_cov.scenario import DomainSpec, load_scenario

    sc = load_scenario(base) if isinstance(base, (str, os.PathLike)) else base
    changes = {}
    if radius is not None:
        changes["domain"] = DomainSpec(kind="hemisphere", radius=float(radius))
    if spacing is not None:
        changes["spacing"] = (float(spacing),) * 3
    if changes:
        R = radius if radius is not None else sc.domain.radius
        h = spacing if spacing is not None else sc.spacing[0]
        changes["name"] = f"{sc.name}-R{R:g}-h{h:g}"
        sc = dataclasses.replace(sc, **changes)
    return sc


def measure_run(base: str, radius: float | None, spacing: float | None, t_final: float, arch: str = "cpu",
                allow_unsafe: bool = False, max_memory: float | None = None, checkpoint: bool = True) -> dict:
    """Run ``t_final`` simulated seconds from t = 0 and report where the time and the memory went.

    Start-up: building the simulation (domain, mask, field, protocol) and its first step (kernel
    compilation), which the per-step times leave out. Per step: the whole step, the footprint kernel,
    waypoint planning, and the rest. Memory: the peak RSS of this process (a fresh one per point),
    and its RSS before the grid was built. Checkpoint: one write of the state at the end.
    """
    import taichi as ti  # noqa: F401 - imported before the baseline RSS is read

    from taichi_cov.domain import check_memory
    from taichi_cov.step.simulation import Simulation

    sc = variant(base, radius, spacing)
    if max_memory is not None:
        check_memory(sc, max_memory)
    rss_before = _rss()
    t0 = time.perf_counter()
    sim = Simulation(sc, arch=arch, allow_unsafe=allow_unsafe)
    t_build = time.perf_counter() - t0
    sim.step(1)  # compiles the kernels
    t_start = time.perf_counter() - t0
    k0, p0 = sim.kernel_seconds, sim.team.plan_seconds
    n = max(1, int(round(t_final / sim.dt)) - 1)
    t1 = time.perf_counter()
    sim.step(n)
    wall = time.perf_counter() - t1
    kernel = sim.kernel_seconds - k0
    plan = sim.team.plan_seconds - p0
    row = {"radius": float(sc.domain.radius), "spacing": float(sc.spacing[0]), "agents": sc.n_agents,
           "domain_voxels": int(sim.n_domain), "box_voxels": int(sim.grid.mask.size), "steps": n,
           "step_ms": 1e3 * wall / n, "kernel_ms": 1e3 * kernel / n, "planning_ms": 1e3 * plan / n,
           "other_ms": 1e3 * (wall - kernel - plan) / n, "plans": int(sim.team.plans),
           "ms_per_plan": 1e3 * plan / max(1, sim.team.plans), "build_s": t_build, "startup_s": t_start,
           "rss_before_grid": rss_before}
    if checkpoint:
        with tempfile.TemporaryDirectory() as d:
            t2 = time.perf_counter()
            path = sim.checkpoint(os.path.join(d, "checkpoint.npz"))
            row["checkpoint_s"] = time.perf_counter() - t2
            from taichi_cov.files.field_chain import field_files

            # with a big field's chain beside it (deviation 117): the first checkpoint's full file
            row["checkpoint_bytes"] = os.path.getsize(path) + sum(f.stat().st_size for f in field_files(path))
    row["memory_bytes"] = int(sim.field.memory_bytes())
    row["arch"] = sim.arch
    row["peak_rss"] = peak_rss()
    sim.close()
    return row
