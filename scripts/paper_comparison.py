"""Reproduce Figs. 9–10: run `experiment` as shipped and with the per-iteration reading, draw both
against the paper's reported points and print the time-to-50/80/90 % table (docs/reproduction.md).

    python scripts/paper_comparison.py --out runs/paper            # runs both (a few minutes on 2 cores)
    python scripts/paper_comparison.py --stock runs/exp2400 --per-iteration runs/exp2400-iter --out runs/paper

Writes OUT/paper_comparison.png and OUT/paper_comparison.md. No parameter is tuned: the second run
differs from the first only in ``coverage.accumulation = "per_iteration"`` (control period 0.1 s = dt).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from taichi_cov import load_scenario
from taichi_cov.pictures.plots import PAPER_POINTS, plot_paper_comparison
from taichi_cov.step.simulation import Simulation

THRESHOLDS = ("0.5", "0.8", "0.9")
METRICS = (("sensed_fraction", "sensed (Q > 0)"), ("error_reduction", "1 − E/E0"), ("covered_fraction", "Q ≥ C*"))


def run(out: Path, accumulation: str, t_final: float) -> Path:
    """Run the built-in `experiment` with this accumulation into out (refuses a folder that holds a run)."""
    sc = load_scenario("experiment").with_overrides(accumulation=accumulation, t_final=t_final)
    with Simulation(sc) as sim:
        sim.run(t_final).save(out)
    return out


def table(runs: dict[str, Path]) -> str:
    """Markdown: time to 50/80/90 % for each run and coverage figure, beside the paper's two trials."""
    head = "| reading | figure | 50 % | 80 % | 90 % | final |"
    lines = [head, "|" + " --- |" * 6]
    for trial, pts in PAPER_POINTS.items():
        t = [f"{pts['times'][float(k)]:.0f} s" for k in THRESHOLDS]
        lines.append(f"| paper, {trial} | \"coverage\" | {' | '.join(t)} | {pts['final'][1]:g} % at "
                     f"{pts['final'][0]:.0f} s |")
    for label, d in runs.items():
        s = json.loads((d / "summary.json").read_text())
        for key, name in METRICS:
            tt = s["time_to"].get(key, {})
            t = ["—" if tt.get(k) is None else f"{tt[k]:.0f} s" for k in THRESHOLDS]
            final = "—" if s.get(key) is None else f"{100 * s[key]:.1f} % at {s['sim_seconds']:.0f} s"
            lines.append(f"| {label} | {name} | {' | '.join(t)} | {final} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="folder for the figure, the table and new runs")
    ap.add_argument("--stock", type=Path, help="an existing results folder of `experiment` (else run it)")
    ap.add_argument("--per-iteration", type=Path, help="an existing per-iteration run (else run it)")
    ap.add_argument("--t-final", type=float, default=2400.0, help="simulated seconds of new runs (default 2400)")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    stock = a.stock or run(a.out / "stock", "continuous", a.t_final)
    per_it = a.per_iteration or run(a.out / "per_iteration", "per_iteration", a.t_final)
    runs = {"stock (continuous)": stock, "per-iteration": per_it}
    fig = plot_paper_comparison(runs, a.out / "paper_comparison.png")
    md = table(runs)
    (a.out / "paper_comparison.md").write_text(md + "\n")
    print(md)
    print(f"figure: {fig}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
