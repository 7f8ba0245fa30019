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


def controller_variant(base: Scenario, name: str) -> Scenario:
    """The scenario with every agent's controller of ``name``'s role replaced by ``name``."""
    from ..plugins import find

    for role in ("local", "tracker"):
        try:
            find(name, role)
        except Exception:  # noqa: BLE001 - try the other role; report below
            continue
        if role == "local":
            agents = tuple(replace(a, controller="") for a in base.agents)
            return replace(base, local_controller=name, agents=agents, name=f"{base.name}-{name}")
        agents = tuple(replace(a, tracker="") for a in base.agents)
        return replace(base, tracker=name, agents=agents, name=f"{base.name}-{name}")
    find(name, "local")  # raises the informative PluginError
    raise AssertionError("unreachable")


def compare_one(scenario_path: str, name: str, t_final: float | None, out_dir: str) -> dict:
    """Run ``scenario_path`` with controller ``name`` in this process, save it to ``out_dir/name``; its table row."""
    from ..simulation import Simulation

    sc = controller_variant(load_scenario(scenario_path), name)
    if t_final is not None:
        sc = sc.with_overrides(t_final=t_final)
    sim = Simulation(sc)
    res = sim.run(sc.t_final)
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
            "_t": ts["t"].tolist(), "_er": ts["error_reduction"].tolist()}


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


def compare_controllers(scenario: str, names: list[str], out_dir: str | Path, t_final: float | None = None,
                        force: bool = False) -> list[dict]:
    """Run the same scenario (same seed) once per controller; write compare.csv, compare.md, compare.png."""
    from ..results import prepare_out_dir

    base = load_scenario(scenario)
    for name in names:  # fail before any work on an unknown name
        controller_variant(base, name)
    out = prepare_out_dir(out_dir, force)
    rows = run_all(compare_one, [(str(scenario), name, t_final, str(out)) for name in names], "local", workers=1)
    cols = columns(rows)  # the "_t", "_er" series are for the plot only
    write_table(out / "compare.csv", rows, cols=cols)
    from ..results import atomic_write_bytes

    atomic_write_bytes(out / "compare.md", (format_compare_table(rows) + "\n").encode())
    _plot(rows, base, out / "compare.png")
    return rows


def _plot(rows: list[dict], base: Scenario, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    for r in rows:
        ax.plot(r["_t"], 100 * np.asarray(r["_er"]), label=f"{r['controller']} ({r['role']})")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("error reduction 1 − E/E(0) [%]")
    ax.set_title(f"{base.name}: controllers compared (seed {base.seed})")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)
