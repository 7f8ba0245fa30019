"""Controller comparison: the same scenario and seed once per controller, one table and one plot.

Every controller's run is a fresh process of its own (:mod:`.runner`): fair timing, a clean Taichi.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..scenario import Scenario, load_scenario
from .runner import run_all
from .tables import columns, write_table


def controller_role(name: str) -> str:
    """``"local"`` or ``"tracker"``: the role of the installed controller ``name`` (PluginError if none)."""
    from ..control.registry import find

    for role in ("local", "tracker"):
        try:
            find(name, role)
        except Exception:  # noqa: BLE001 - try the other role; report below
            continue
        return role
    find(name, "local")  # raises the informative PluginError
    raise AssertionError("unreachable")


def controller_variant(base: Scenario, name: str) -> Scenario:
    """The scenario with every agent's controller of ``name``'s role replaced by ``name``."""
    for role in (controller_role(name),):
        if role == "local":
            agents = tuple(replace(a, controller="") for a in base.agents)
            return replace(base, local_controller=name, agents=agents, name=f"{base.name}-{name}")
        agents = tuple(replace(a, tracker="") for a in base.agents)
        return replace(base, tracker=name, agents=agents, name=f"{base.name}-{name}")
    raise AssertionError("unreachable")


def _variant(base: Scenario, name: str, t_final: float | None, seed: int | None) -> Scenario:
    sc = controller_variant(base, name)
    changes = {k: v for k, v in (("t_final", t_final), ("seed", seed)) if v is not None}
    return sc.with_overrides(**changes) if changes else sc


def same_setups(base: Scenario, names: list[str]) -> list[tuple[str, str]]:
    """Pairs of ``names`` whose runs would be the same set-up (e.g. the scenario's own local law and its own
    tracker: each replaces its role's law by the one already there)."""
    from ..scenario import to_toml

    from ..control.registry import available

    target = {i.name: i.target for i in available(load=False)}  # aliases (paper = lyapunov_barrier) are one law

    def key(n: str) -> str:
        v = controller_variant(base, n)
        same = {k: target.get(k, k) for k in {v.local_controller, v.tracker, *v.plugin_settings}}
        v = replace(v, name=base.name, local_controller=same[v.local_controller], tracker=same[v.tracker],
                    plugin_settings={same[k]: t for k, t in v.plugin_settings.items()})
        return to_toml(v)

    keys = {n: key(n) for n in names}
    return [(a, b) for k, a in enumerate(names) for b in names[k + 1:] if keys[a] == keys[b]]


def compare_one(scenario_path: str, name: str, t_final: float | None, out_dir: str, seed: int | None = None,
                arch: str = "cpu", progress: bool = False) -> dict:
    """Run ``scenario_path`` with controller ``name`` in this process, save it to ``out_dir/name``; its table row.

    ``progress``: a bar of this run's simulated time on stderr (the command's runs come one at a time)."""
    from ..step.simulation import Simulation

    sc = _variant(load_scenario(scenario_path), name, t_final, seed)
    sim = Simulation(sc, arch=arch)
    bar, callback = (None, None)
    if progress:
        from ..step.progress import sim_bar

        bar, callback = sim_bar(sc.t_final, sim.time, desc=name)
    try:
        res = sim.run(sc.t_final, progress=callback)
    finally:
        if bar is not None:
            bar.close()
    res.save(Path(out_dir) / name, force=True)
    s = res.summary
    role = "local" if sc.local_controller == name else "tracker"
    ts = res.series.arrays()
    return {"controller": name, "role": role,
            **{f"t_error_reduction_{k}": v for k, v in s["time_to"]["error_reduction"].items()},
            **{f"t_covered_{k}": v for k, v in s["time_to"]["covered_fraction"].items()},
            **{f"t_sensed_{k}": v for k, v in s["time_to"]["sensed_fraction"].items()},
            "error_reduction": s["error_reduction"], "covered_fraction": s["covered_fraction"],
            "sensed_fraction": s["sensed_fraction"],
            "min_pair_distance": s["min_pair_distance"], "collisions": s["collisions"],
            "strandings": len(s.get("strandings", [])), "energy_used": s["energy_used"],
            "mean_controller_ms": s["controllers"][f"{role}_mean_ms"],
            "mpc_fallbacks": s["controllers"].get("mpc_fallbacks"),
            "_t": ts["t"].tolist(), "_er": ts["error_reduction"].tolist(), "_cf": ts["covered_fraction"].tolist()}


def format_compare_table(rows: list[dict]) -> str:
    """``compare``'s rows as a Markdown table with readable headers, times in s and percentages
    (compare.csv keeps the raw keys and fractions)."""
    def sec(v):
        return "—" if v is None else f"{v:.0f} s"

    def pct(v):
        return "—" if v is None else f"{100 * v:.1f} %"

    def num(v, f="{:.3f}"):
        return "—" if v is None else f.format(v)

    role = rows[0]["role"] if len({r["role"] for r in rows}) == 1 else "controller"
    cols = [("controller", lambda r: r["controller"])]
    cols += [(f"{k} % error reduction", lambda r, k=k: sec(r[f"t_error_reduction_{k / 100:g}"]))
             for k in (50, 80, 90, 95)]
    cols += [("final error reduction", lambda r: pct(r["error_reduction"])),
             ("covered fraction", lambda r: pct(r["covered_fraction"])),
             ("sensed fraction", lambda r: pct(r.get("sensed_fraction"))),
             ("min pair distance [m]", lambda r: num(r["min_pair_distance"])),
             ("collisions", lambda r: str(r["collisions"])), ("strandings", lambda r: str(r["strandings"])),
             ("energy Γ", lambda r: num(r["energy_used"], "{:.2f}")),
             (f"{role} ms/call", lambda r: num(r["mean_controller_ms"], "{:.2f}")),
             ("MPC fallbacks", lambda r: "—" if r.get("mpc_fallbacks") is None else str(r["mpc_fallbacks"]))]
    lines = ["| " + " | ".join(h for h, _ in cols) + " |", "|" + " --- |" * len(cols)]
    lines += ["| " + " | ".join(f(r) for _, f in cols) + " |" for r in rows]
    return "\n".join(lines)


#: most controllers one comparison runs (docs/deviations.md 92): each is a whole run in a process of its own
MAX_CONTROLLERS = 64


def compare_controllers(scenario: str, names: list[str], out_dir: str | Path, t_final: float | None = None,
                        force: bool = False, seed: int | None = None, arch: str = "cpu", progress: bool = False,
                        log=None) -> list[dict]:
    """Run the same scenario (same seed) once per controller; write compare.csv, compare.md, compare.png.

    Refused before any work: an unknown name, a name given twice, and two names that give the same set-up
    (``same_setups``: a comparison of a run with itself)."""
    from ..errors import TaichiCovError
    from ..files.results import atomic_write_bytes, prepare_out_dir

    from collections import Counter

    if len(names) > MAX_CONTROLLERS:  # counted before any name is looked up (docs/deviations.md 92)
        raise TaichiCovError(f"--controllers: {len(names)} names; at most {MAX_CONTROLLERS} controllers are compared "
                             "at once")
    base = load_scenario(scenario)
    for name in names:  # fail before any work on an unknown name
        controller_variant(base, name)
    twice = sorted(n for n, c in Counter(names).items() if c > 1)
    if twice:
        raise TaichiCovError(f"--controllers: {', '.join(twice)} given twice")
    same = same_setups(base, names)
    if same:
        a, b = same[0]
        raise TaichiCovError(f"--controllers: {a!r} and {b!r} give the same set-up on {base.name} (the same law "
                             f"in the same place), so the comparison would run it twice; compare laws "
                             f"of one role, e.g. --controllers {_role_peers(base, a, b)}")
    roles = {n: controller_role(n) for n in names}
    if len(set(roles.values())) > 1:  # deviation 97: each run swaps its own role's law, so mixed roles compare nothing
        local = [n for n in names if roles[n] == "local"]
        tracker = [n for n in names if roles[n] == "tracker"]
        raise TaichiCovError(f"--controllers: {', '.join(map(repr, tracker))} {'is a tracker' if len(tracker) == 1 else 'are trackers'} "
                             f"and {', '.join(map(repr, local))} {'a local law' if len(local) == 1 else 'local laws'}: "
                             "compare laws of one role (the paper's local law is 'gradient', its tracker 'paper'; "
                             "`taichi-cov controllers` lists each law's role)")
    variants = [_variant(base, name, t_final, seed) for name in names]  # each run's scenario, validated
    first = variants[0]
    from ..domain import check_memory
    from ..scenario import check_team_bound

    check_team_bound(first, how="compare has no --allow-unsafe; use `taichi-cov run --allow-unsafe` per controller")
    check_memory(first)  # the controllers change neither the team nor the grid: one check for every run
    out = prepare_out_dir(out_dir, force)
    if log is not None:
        log(f"compare {base.name}: {len(names)} controllers ({', '.join(names)}), seed {first.seed}, arch = {arch}, "
            f"t = 0 -> {first.t_final:g} s each, one fresh process after another")
    done: dict[int, dict] = {}

    def lost(k: int, exc: BaseException) -> None:  # deviation 94: keep the controllers that finished
        rows = [done[i] for i in sorted(done)]
        if rows:
            write_table(out / "compare.csv", rows, cols=columns(rows))
            atomic_write_bytes(out / "compare.md", (format_compare_table(rows) + "\n").encode())
        if log is not None:
            log(f"controller {names[k]!r} ({k + 1} of {len(names)}) failed; "
                + (f"the {len(rows)} finished run(s) are in {out / 'compare.csv'}" if rows else "none had finished"))

    rows = run_all(compare_one, [(str(scenario), name, t_final, str(out), seed, arch, progress) for name in names],
                   "local", workers=1, on_done=done.__setitem__, on_fail=lost)
    cols = columns(rows)  # the "_t", "_er" series are for the plot only
    write_table(out / "compare.csv", rows, cols=cols)
    atomic_write_bytes(out / "compare.md", (format_compare_table(rows) + "\n").encode())
    _plot(rows, base if seed is None else base.with_overrides(seed=seed), out / "compare.png")
    return rows


def _role_peers(base: Scenario, a: str, b: str) -> str:
    """An example: ``a`` against another installed law of its role."""
    from ..control.registry import available

    role = "local" if base.local_controller == a else "tracker"
    others = [i.name for i in available() if str(i.role) == role and i.name not in (a, b)]
    return f"{a},{others[0]}" if others else a


def _plot(rows: list[dict], base: Scenario, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, cov) = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    for r in rows:
        ax.plot(r["_t"], 100 * np.asarray(r["_er"]), label=f"{r['controller']} ({r['role']})")
        cov.plot(r["_t"], 100 * np.asarray(r["_cf"]), label=f"{r['controller']} ({r['role']})")
    ax.set_ylabel("error reduction 1 − E/E(0) [%]")
    cov.set_ylabel("covered fraction (Q ≥ C*) [%]")
    for a in (ax, cov):
        a.set_xlabel("time [s]")
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle(f"{base.name}: controllers compared (seed {base.seed})")
    fig.savefig(path, dpi=110)
    plt.close(fig)
