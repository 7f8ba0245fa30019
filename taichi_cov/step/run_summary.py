"""Orchestration: what a run reports — the logged time series, the snapshots, summary.json and the result.

Functions of a :class:`~taichi_cov.step.simulation.Simulation`'s state (``sim``): they read it and return
dicts or a :class:`~taichi_cov.files.results.RunResult`; :func:`log` and :func:`snapshot` append this step's
sample. This module is imported by the simulation, never the other way round.
"""
from __future__ import annotations

import math

import numpy as np

from ..protocol import disturbances as DIST
from ..kernels import BLOCK
from ..files.results import CoverageBlocks, RunResult, StreamedBlocks
from geometry import portable as pm
from .run_state import load_host_state


# ------------------------------------------------------------------ logging
def log(sim: "Simulation") -> None:
    """Append this step's sample to the time series (after a full pass, with decay)."""
    st = sim.state
    if sim.decay:
        sim._full_pass()
    sim.series.append(sim.time, sim.E, sim.covered_fraction, sim.error_reduction,
                      st.position, st.yaw, st.mode, st.voltage, sim.sensed_fraction)
    if sim.decay:
        log_persistent(sim)
    sim._next_log = sim.time + sim.scenario.log_every - 1e-9


def log_persistent(sim: "Simulation") -> None:
    """The persistent columns of this log sample (:data:`taichi_cov.protocol.persistent.COLUMNS`)."""
    from ..protocol.persistent import trailing_mean

    ser, p = sim.series, sim.persistent
    ex = ser.extra
    w = sim.scenario.window
    row = {"q_mean": p["q_mean"], "age_mean": p["age"][0], "age_p95": p["age"][1], "age_max": p["age"][2],
           "error_reduction_avg": float(trailing_mean(ser.t, ser.error_reduction, w)[-1]),
           "covered_fraction_avg": float(trailing_mean(ser.t, ser.covered_fraction, w)[-1])}
    for key, val in row.items():
        ex.setdefault(key, []).append(float(val))


def snapshot(sim: "Simulation") -> None:
    """Keep the y = 0 cross-section of Q (for Fig. 20 and the animation), gathered by a kernel."""
    sim.snapshots.append((sim.time, sim.field.plane(sim._slice_j).astype(np.float32)))
    sim._next_snapshot = sim.time + sim.scenario.snapshot_every - 1e-9


# ------------------------------------------------------------------ summary.json
def summary(sim: "Simulation") -> dict:
    """summary.json's content for the state ``sim`` is in now."""
    return {
        "scenario": sim.scenario.name,
        "covered_fraction": sim.covered_fraction,
        "error_reduction": sim.error_reduction,
        "sensed_fraction": sim.sensed_fraction,
        "coverage_error": sim.E,
        "coverage_error_initial": sim.E0,
        "time_to": {k: dict(v) for k, v in sim._time_to.items()},
        "min_pair_distance": None if math.isinf(sim.min_pair_distance) else sim.min_pair_distance,
        "safe_distance": sim.safe_distance,
        "collisions": sim.collisions,
        "safety_interventions": sim.safety_interventions,
        "energy_used": float(sim.energy.sum()),
        "energy_used_per_agent": [float(e) for e in sim.energy],
        "steps": sim.steps,
        "dt": sim.dt,
        "sim_seconds": sim.time,
        "wall_seconds": sim.wall_seconds,
        "real_time_factor": sim.time / sim.wall_seconds if sim.wall_seconds > 0 else None,
        "wall_breakdown": wall_breakdown(sim),
        "footprint_voxels": sim.footprint_voxels,
        "arch": sim.arch,
        "n_agents": sim.scenario.n_agents,
        "domain_voxels": sim.n_domain,
        "grid_shape": list(sim.grid.shape),
        "seed": sim.scenario.seed,
        "protocol": sim.scenario.protocol,
        "controllers": controller_summary(sim),
    } | hybrid_summary(sim) | persistent_summary(sim) | disturbance_summary(sim)


def disturbance_summary(sim: "Simulation") -> dict:
    """Issue 17: what the disturbances did (only when the scenario has any: undisturbed summaries are as before)."""
    d = sim.scenario.disturbances
    if not d.on:
        return {}
    log = sim.disturbance_log
    drops = log["dropouts"]
    deps = sim.team.deployments
    lifes = [r["lifespan"] for r in deps]
    return {"disturbances": {
        "sources": [name for name in DIST.SUBSECTIONS if getattr(d, name).on],
        "losses": sim.team.losses,
        "agents_lost": len(sim.team.losses),
        "repartitions": log["repartitions"],
        "dropout_intervals": len(drops),
        "dropout_seconds": float(sum(min(r["end"], sim.time) - r["start"] for r in drops)),
        "dropouts": drops,
        "lifespans": lifes,
        "strandings": len(sim.team.strandings),
        "collisions": sim.collisions,
        "safety_interventions": sim.safety_interventions,
        "min_pair_distance": None if math.isinf(sim.min_pair_distance) else sim.min_pair_distance,
    }}


def wall_breakdown(sim: "Simulation") -> dict:
    """Where the stepping time went: the footprint kernel, the plug-ins, and the rest (Python)."""
    ctl = sum(total for total, _ in sim.controller_time.values())
    wall = sim.wall_seconds
    rest = max(0.0, wall - sim.kernel_seconds - ctl)
    return {"kernel_seconds": sim.kernel_seconds, "controller_seconds": ctl, "other_seconds": rest,
            "planning_seconds": sim.team.plan_seconds,  # part of other_seconds: waypoint plans (eq. 48–51)
            "python_share": (wall - sim.kernel_seconds) / wall if wall > 0 else None,
            "ms_per_step": 1e3 * wall / sim.steps if sim.steps else None}


def controller_summary(sim: "Simulation") -> dict:
    """Names, call counts and mean times per role, plus the counters plug-ins report (``counters()``)."""
    out = {"local": sorted(set(sim._law_names))}
    for role, (total, calls) in sim.controller_time.items():
        out[f"{role}_mean_ms"] = 1e3 * total / calls if calls else None
        out[f"{role}_calls"] = calls
    if sim.protocol is not None:
        out["tracker"] = sorted(set(sim._tracker_names))
    for plug in () if sim.plugins.abandoned else (*sim.local_laws, *sim.trackers):  # no call into a hung plug-in
        counters = getattr(plug, "counters", None)
        for key, val in (counters() if callable(counters) else {}).items():
            out[key] = out.get(key, 0) + val
    return out


def hybrid_summary(sim: "Simulation") -> dict:
    """The hybrid protocol's part: its events, the geodesic field (issue 23) and Theorem 4's bound (eq. 40)."""
    if sim.protocol is None:
        return {}
    out = sim.protocol.summary(sim.state, sim.team)
    if sim.geodesic is not None:  # issue 23: what E and the fractions leave out, and R_D in g
        gf = sim.geodesic
        out["geodesic"] = {"R_D": gf.R_D, "domain_voxels": gf.n_domain, "unreachable_voxels": gf.unreachable,
                           "reachable_fraction": 1.0 - gf.unreachable / max(gf.n_domain, 1),
                           "seconds": gf.seconds}
    b = sim.bound
    out["team_size_bound"] = {"n_max": b.n_max, "f": b.f, "feasible": b.feasible, "message": b.message}
    out["allow_unsafe"] = sim.allow_unsafe
    if not b.feasible:
        out["unsafe"] = f"run with --allow-unsafe: {b.message}"
    return out


def persistent_summary(sim: "Simulation") -> dict:
    """summary.json's ``persistent`` block: trailing averages, ages, the steady state, the bound, the cost."""
    if not sim.decay:
        return {}
    from ..protocol.persistent import steady_state
    from ..scenario.sizing import scenario_bound

    ser, p, sc = sim.series, sim.persistent, sim.scenario
    ex = ser.extra
    t = np.asarray(ser.t)
    steady = {key: steady_state(t, np.asarray(getattr(ser, key)), sc.window)
              for key in ("covered_fraction", "error_reduction")}
    try:
        if sim._persistent_bound is None:  # ∫S dV costs about a second: once per simulation
            sim._persistent_bound = scenario_bound(sc, grid=sim.grid)
        b = sim._persistent_bound
        bound = {"n_min": b.n_min, "n_airborne_min": b.n_airborne_min, "duty_cycle": b.duty_cycle,
                 "sensing_integral": b.sensing_integral, "volume": b.volume, "level": b.level,
                 "decay_rate": b.decay_rate, "n_agents": sc.n_agents, "held_possible": sc.n_agents >= b.n_min,
                 "message": b.message}
    except ValueError as exc:  # a decay map of zero rates only
        bound = {"message": str(exc)}
    n = p["full_passes"]
    return {"persistent": {
        "decay_rate": sc.decay_rate, "decay_map": bool(sc.decay_map), "window": sc.window,
        "error_reduction_avg": ex["error_reduction_avg"][-1], "covered_fraction_avg": ex["covered_fraction_avg"][-1],
        "q_mean": p["q_mean"], "age_mean": p["age"][0], "age_p95": p["age"][1], "age_max": p["age"][2],
        "age_mean_avg": float(np.mean(ex["age_mean"][-max(1, int(sc.window / sc.log_every)):])),
        "steady_state": steady, "bound": bound,
        "full_passes": n, "full_pass_ms": 1e3 * p["full_pass_seconds"] / n if n else None}}


# ------------------------------------------------------------------ results
def result(sim: "Simulation", complete: bool = True, streamed: bool = False) -> RunResult:
    """The run's result now (a last log sample first, unless this step was logged). ``streamed``: its blocks
    read Q from the field chunk by chunk when saved (:func:`streamed_blocks`), for a result saved at once."""
    if sim.series.t[-1] < sim.time - 1e-9:
        log(sim)
    out = summary(sim)
    out["complete"] = complete
    blocks = streamed_blocks(sim) if streamed else coverage_blocks(sim.field)
    return RunResult(sim.scenario, out, sim.series, blocks, sim.grid, sim.snapshots, sim._slice_j)


def streamed_blocks(sim: "Simulation") -> StreamedBlocks:
    """The field's Q by block, read from the field only when written or asked for (deviation 126): the end of a
    run then holds no whole-domain float64 array. Reading after the simulation has stepped or been reset on is
    refused, as the field no longer holds this result's Q."""
    f = sim.field
    B = BLOCK
    lay = f.layout
    mark = (sim.steps, sim.time, f.now)

    def read(a: int, b: int) -> np.ndarray:
        if (sim.steps, sim.time, f.now) != mark:
            raise RuntimeError(f"this result's coverage was at t = {mark[1]:g} s (step {mark[0]}); the "
                               f"simulation is now at t = {sim.time:g} s: take a result after each run")
        return f.read_blocks(a, b).reshape(-1, B, B, B)

    return StreamedBlocks(lay.coords.copy(), lay.cells.reshape(-1, B, B, B), lay.shape, B, read)


def result_from_state(sim: "Simulation", st: dict, error: str) -> RunResult:
    """The partial result of state ``st`` (from :meth:`Simulation.state_dict`) without touching the Taichi
    field: for the watchdog thread while the main thread is stuck in a plug-in."""
    load_host_state(sim, st)
    out = summary(sim)
    out["complete"] = False
    out["error"] = error
    return RunResult(sim.scenario, out, sim.series, blocks_of_state(sim.field, st["field"]), sim.grid,
                     sim.snapshots, sim._slice_j)


def blocks_of_state(field, raw: dict) -> CoverageBlocks:
    """Q by block from a state's field part (:meth:`CoverageField.raw_state`), decayed to its time, on the host:
    the watchdog thread must not wait for Taichi. A per-voxel decay map is read from the field."""
    f = field
    if f.decay and f.use_rate_map:
        return coverage_blocks(f)
    lay = f.layout
    q = np.asarray(raw["q"], dtype=np.float64)
    if f.decay:  # eq. of the lazy decay: Q(now) = Q(t_q) e^{-δ (now - t_q)}
        q = q * pm.exp(-f.decay_rate * (float(raw["now"]) - np.asarray(raw["updated"], dtype=np.float64)))
    values = np.zeros(lay.cells.shape, dtype=np.float64)
    values[lay.cells] = q
    return blocks_of(f, np.asarray(raw["coords"]).copy(), values)


def coverage_blocks(field) -> CoverageBlocks:
    """Q (at the field's time) by block: what coverage.npz holds."""
    return blocks_of(field, *field.blocks())


def blocks_of(field, coords: np.ndarray, values: np.ndarray) -> CoverageBlocks:
    """Block coordinates and the payload's values (block after block) as :class:`CoverageBlocks`."""
    B = BLOCK
    lay = field.layout
    return CoverageBlocks(coords, values.reshape(-1, B, B, B), lay.cells.reshape(-1, B, B, B), lay.shape, B)
