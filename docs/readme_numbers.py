"""Regenerate the numbers README.md and docs/*.md print, record them in docs/readme_numbers/, and compare.

    python docs/readme_numbers.py                      # every section: demo, compare, sweep, bands, perf (about 8 min)
    python docs/readme_numbers.py demo sweep --out DIR # some sections, runs kept in DIR
    python docs/readme_numbers.py --check              # run them and compare with the recorded files

Each section runs the documented command (``taichi-cov run demo``; ``taichi-cov compare experiment
--controllers paper,mpc``; ``taichi-cov sweep docs/sweeps/readme-example.toml``), writes what the
documents show to ``docs/readme_numbers/<section>.txt`` and rewrites the section's block in the
document that holds it. A block lies between ``<!-- numbers: <section> (...) -->`` and
``<!-- /numbers -->`` in one of ``documents()`` (README.md and docs/*.md; each block in exactly one
of them: README.md holds ``demo``, docs/controllers.md ``compare``, docs/scenarios.md ``sweep`` and
``sweep-file``, the example sweep file as it is). ``tests/system/test_readme_numbers.py`` checks
that the blocks are the recorded files (fast) and, marked slow, that a fresh run gives them again:
every figure equal, except wall times, which may differ by a factor of ``WALL_FACTOR``.
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RECORDED = HERE / "readme_numbers"
SECTIONS = ("demo", "compare", "sweep", "bands", "perf")
WALL_FACTOR = 4.0  #: a wall time may be this many times larger or smaller (a shared, loaded 2-core VM)
_NUMBER = re.compile(r"\d+(?:\.\d+)?")
#: the compare table (docs/controllers.md): compare.md without these columns
COMPARE_DROPPED = ("80 % error reduction", "90 % error reduction", "95 % error reduction", "sensed fraction")
#: table columns that are wall-clock times
WALL_COLUMNS = ("tracker ms/call", "local ms/call", "controller ms/call", "wall [s]", "measured")


def _cli(*args: str) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-m", "taichi_cov.cli", *args], capture_output=True, text=True, cwd=ROOT)
    if p.returncode != 0:
        raise SystemExit(f"taichi-cov {' '.join(args)} failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    return p


def run_demo(out: Path, record: bool = False) -> str:
    """README's first command: the summary ``taichi-cov run demo`` prints, as for ``runs/demo``."""
    d = out / "demo"
    text = _cli("run", "demo", "--out", str(d), "--no-progress").stdout
    return text.replace(str(d), "runs/demo").rstrip("\n") + "\n"


def run_compare(out: Path, record: bool = False) -> str:
    """``taichi-cov compare experiment --controllers paper,mpc``: its table without the 80/90/95 % columns."""
    d = out / "compare"
    _cli("compare", "experiment", "--controllers", "paper,mpc", "--out", str(d), "--no-progress")
    return drop_columns((d / "compare.md").read_text(encoding="utf-8"), COMPARE_DROPPED)


def run_sweep(out: Path, record: bool = False) -> str:
    """The example sweep: its table of runs (the statistics over seeds are left out); ``record``: its band
    figure copied to docs/figures/readme-sweep-band.png."""
    d = out / "sweep"
    text = _cli("sweep", str(HERE / "sweeps" / "readme-example.toml"), "--out", str(d), "--no-progress").stdout
    if record:
        shutil.copyfile(d / "sweep_band.png", HERE / "figures" / "readme-sweep-band.png")
    return text.split("\n\n")[0].rstrip("\n") + "\n"


#: the experiment as a distribution (issue 34): its scenario file, its seeds, and the paper's trial-one times to
#: 50 / 80 / 90 % "coverage" (Fig. 10), the reading that is our sensed fraction (docs/reproduction.md)
BANDS_SCENARIO = HERE / "sweeps" / "experiment-bands.toml"
BANDS_SEEDS = tuple(range(8))
TRIAL_ONE = {"0.5": 236.0, "0.8": 463.0, "0.9": 1241.0}


def _band_runs(out: Path) -> list[dict]:
    """Each seed's summary.json, two runs at a time (one per core of the smallest machine we record on)."""
    d = out / "bands"
    done = []
    for pair in (BANDS_SEEDS[k:k + 2] for k in range(0, len(BANDS_SEEDS), 2)):
        procs = [subprocess.Popen([sys.executable, "-m", "taichi_cov.cli", "run", str(BANDS_SCENARIO), "--seed",
                                   str(seed), "--out", str(d / f"seed-{seed}"), "--no-progress", "--no-plots", "--force"],
                                  cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for seed in pair]
        for seed, p in zip(pair, procs):
            _, err = p.communicate()
            if p.returncode != 0:
                raise SystemExit(f"bands: seed {seed} failed ({p.returncode}): {err.strip()[-2000:]}")
            done.append(json.loads((d / f"seed-{seed}" / "summary.json").read_text(encoding="utf-8")))
    return done


def bands_table(summaries: list[dict]) -> str:
    """min / median / max over the seeds of the times to 50 / 80 / 90 % (sensed, error reduction) and of the
    final values, beside the paper's trial one; a time never reached counts as later than every reached one."""
    def cell(values, fmt):
        reached = sorted(v for v in values if v is not None)
        n = len(values)
        if not reached:
            return "—", "—", "—", f"0 of {n}"
        ordered = reached + [None] * (n - len(reached))  # never reached: after every reached time
        med = ordered[(n - 1) // 2] if n % 2 else (ordered[n // 2 - 1], ordered[n // 2])
        if isinstance(med, tuple):
            med = None if None in med else (med[0] + med[1]) / 2
        show = lambda v: "not reached" if v is None else fmt(v)  # noqa: E731
        return show(reached[0]), show(med), show(ordered[-1]), f"{len(reached)} of {n}"

    rows = ["| figure | paper, trial one | min | median | max | seeds reaching |", "| --- | --- | --- | --- | --- | --- |"]
    for metric, label in (("sensed_fraction", "sensed (Q > 0)"), ("error_reduction", "error reduction")):
        for th in ("0.5", "0.8", "0.9"):
            vals = [s["time_to"][metric][th] for s in summaries]
            paper = f"{TRIAL_ONE[th]:.0f} s" if metric == "sensed_fraction" else "—"
            rows.append(f"| time to {round(float(th) * 100)} % {label} | {paper} | " + " | ".join(cell(vals, lambda v: f"{v:.1f} s")) + " |")
        finals = [s[metric] for s in summaries]
        paper = "95.6 %" if metric == "sensed_fraction" else "—"
        lo, mid, hi = min(finals), sorted(finals)[(len(finals) - 1) // 2], max(finals)
        rows.append(f"| final {label} | {paper} | {lo * 100:.1f} % | {mid * 100:.1f} % | {hi * 100:.1f} % | {len(finals)} seeds |")
    return "\n".join(rows) + "\n"


def run_bands(out: Path, record: bool = False) -> str:
    """The experiment over 8 seeds with the batteries' 1 s spread: its bands beside the paper's trial one."""
    return bands_table(_band_runs(out))


#: the checkpoint figure's run: hemisphere-10 from take-off, a checkpoint every 100 s (issue 33's set-up, shorter)
_CHECKPOINT_CHILD = """
import json, sys, tempfile
from pathlib import Path
from taichi_cov import Simulation, load_scenario
sc = load_scenario("hemisphere-10")
with tempfile.TemporaryDirectory() as d, Simulation(sc) as sim:
    path = Path(d) / "checkpoint.npz"
    sim.run(float(sys.argv[1]), checkpoint_path=path, checkpoint_every=100.0)
    n = int(round(float(sys.argv[1]) / 100.0))
    print("ROW " + json.dumps({"checkpoints": n, "seconds": sim.checkpoint_seconds, "stepping": sim.wall_seconds,
                               "bytes": path.stat().st_size}))
"""


def _python(*args: str) -> str:
    p = subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT)
    if p.returncode != 0:
        raise SystemExit(f"python {' '.join(args[:2])} failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    return p.stdout


def run_perf(out: Path, record: bool = False) -> str:
    """README's performance block of issue 33: a new layout's seconds before its first step (benchmarks/compile.py,
    demo at seven spacings in one process), memory and start-up per domain voxel (benchmarks/bigdomain.py,
    hemisphere-10's team in R_D = 40 m at 0.125 m), and hemisphere-10's checkpoints to 1000 s, every 100 s. Every
    figure is a measurement of the machine it ran on (checked within the wall factor)."""
    out.mkdir(parents=True, exist_ok=True)
    _python("benchmarks/compile.py", "--scenario", "demo", "--json", str(out / "compile.json"))
    rows = json.loads((out / "compile.json").read_text())["rows"]
    later = sorted(r["seconds_to_first_step"] for r in rows[1:])
    median = later[len(later) // 2] if len(later) % 2 else 0.5 * (later[len(later) // 2 - 1] + later[len(later) // 2])
    _python("benchmarks/bigdomain.py", "--sizes", "40:0.125", "--json", str(out / "bigdomain.json"))
    big = json.loads((out / "bigdomain.json").read_text())[-1]
    text = _python("-c", _CHECKPOINT_CHILD, "1000")
    ck = json.loads([ln[4:] for ln in text.splitlines() if ln.startswith("ROW ")][-1])
    lines = ["| what | measured |", "| --- | --- |",
             f"| a new layout in a running process: seconds before its first step (demo, {len(later)} spacings after "
             f"the first; `benchmarks/compile.py`) | median {median:.2f} s, largest {later[-1]:.2f} s (first layout, "
             f"compiling: {rows[0]['seconds_to_first_step']:.1f} s) |",
             f"| start-up and two steps, R_D = 40 m at 0.125 m ({big['domain_voxels'] / 1e6:.1f} M domain voxels; "
             f"`benchmarks/bigdomain.py`) | {big['bytes_per_domain_voxel']:.1f} B per domain voxel, "
             f"{big['startup_s_per_mvoxel']:.2f} s per million voxels |",
             f"| `hemisphere-10` to 1000 s, a checkpoint every 100 s | {1e3 * ck['seconds'] / ck['checkpoints']:.0f} ms "
             f"each, {ck['bytes'] / 1e6:.2f} MB, {100 * ck['seconds'] / ck['stepping']:.1f} % of stepping |"]
    return "\n".join(lines) + "\n"

RUNS = {"demo": run_demo, "compare": run_compare, "sweep": run_sweep, "bands": run_bands, "perf": run_perf}


def drop_columns(table: str, names) -> str:
    """A Markdown table without the named columns."""
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in table.strip().splitlines()]
    keep = [k for k, h in enumerate(rows[0]) if h not in names]
    return "".join("| " + " | ".join(r[k] for k in keep) + " |\n" for r in rows)


def documents() -> list[Path]:
    """The files that may hold numbers blocks: README.md, then docs/*.md in name order."""
    return [ROOT / "README.md", *sorted(HERE.glob("*.md"))]


def _block_pattern(section: str) -> re.Pattern:
    return re.compile(rf"(<!-- numbers: {re.escape(section)} [^>]*-->\n)(.*?)(<!-- /numbers -->)", re.S)


#: every block's opening marker, for its section name
MARKER = re.compile(r"<!-- numbers: (\S+) [^>]*-->")


def find_block(section: str) -> Path:
    """The one document (README.md or docs/*.md) that holds ``section``'s block."""
    found = [doc for doc in documents() if _block_pattern(section).search(doc.read_text(encoding="utf-8"))]
    if len(found) != 1:
        where = ", ".join(str(d.relative_to(ROOT)) for d in found) or "none of README.md, docs/*.md"
        raise KeyError(f"<!-- numbers: {section} --> must be in exactly one document; found in {where}")
    return found[0]


def readme_block(text: str, section: str) -> str:
    """The block for ``section`` in the document ``text``: the text between its markers, code fences removed."""
    m = _block_pattern(section).search(text)
    if m is None:
        raise KeyError(f"no <!-- numbers: {section} --> block")
    body = m.group(2)
    body = re.sub(r"^```\w*\n", "", body)
    body = re.sub(r"```\n?$", "", body.rstrip("\n") + "\n")
    return body.rstrip("\n") + "\n"


def block(section: str) -> str:
    """``section``'s block, from whichever document holds it, code fences removed."""
    return readme_block(find_block(section).read_text(encoding="utf-8"), section)


def write_block(section: str, text: str) -> Path:
    """Put ``text`` into ``section``'s block in the document that holds it, keeping the block's code fence."""
    doc = find_block(section)
    old = doc.read_text(encoding="utf-8")
    m = _block_pattern(section).search(old)
    fence = re.match(r"```\w*\n", m.group(2))
    body = text.rstrip("\n") + "\n"
    if fence:
        body = fence.group(0) + body + "```\n"
    doc.write_text(old[: m.start(2)] + body + old[m.end(2):], encoding="utf-8")
    return doc


def _wall_cells(lines: list[str], section: str) -> set[tuple[int, int]]:
    """(line, number index) of the wall-clock figures in a section's text."""
    cells: set[tuple[int, int]] = set()
    if section == "demo" and lines:  # "... simulated in W s of wall time (stepping W s, ...), N agents"
        n = len(_NUMBER.findall(lines[0]))
        cells |= {(0, k) for k in range(1, n - 1)}
        return cells
    sep = "|" if lines and lines[0].startswith("|") else None
    header = [c.strip() for c in lines[0].strip("|").split(sep)] if sep else re.split(r"\s{2,}", lines[0].strip())
    cols = [k for k, h in enumerate(header) if h in WALL_COLUMNS]
    for i, line in enumerate(lines[1:], 1):
        cells_text = [c.strip() for c in line.strip().strip("|").split(sep)] if sep else re.split(r"\s{2,}", line.strip())
        before = 0
        for k, cell in enumerate(cells_text):
            found = len(_NUMBER.findall(cell))
            if k in cols:
                cells |= {(i, before + j) for j in range(found)}
            before += found
    return cells


def differences(expected: str, got: str, section: str, factor: float = WALL_FACTOR) -> list[str]:
    """Where ``got`` differs from ``expected``: text and figures exactly, wall times within ``factor``."""
    a, b = expected.rstrip("\n").splitlines(), got.rstrip("\n").splitlines()
    if len(a) != len(b):
        return [f"{section}: {len(b)} lines, expected {len(a)}"]
    wall = _wall_cells(a, section)
    out = []
    for i, (x, y) in enumerate(zip(a, b)):
        if _NUMBER.sub("#", x) != _NUMBER.sub("#", y):
            out.append(f"{section} line {i + 1}: {y!r}, expected {x!r}")
            continue
        for k, (u, v) in enumerate(zip(_NUMBER.findall(x), _NUMBER.findall(y))):
            if (i, k) in wall:
                fu, fv = float(u), float(v)
                if not (fu == fv or (fu > 0 and fv > 0 and max(fu / fv, fv / fu) <= factor)):
                    out.append(f"{section} line {i + 1}: wall time {v}, expected {u} within x{factor:g}")
            elif u != v:
                out.append(f"{section} line {i + 1}: {v}, expected {u} ({y.strip()!r})")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sections", nargs="*", metavar="SECTION", default=list(SECTIONS),
                   help="what to regenerate (default: all)")
    p.add_argument("--out", default=None, help="keep the runs in this folder (default: a temporary one)")
    p.add_argument("--check", action="store_true",
                   help="compare with docs/readme_numbers/ instead of rewriting it and the blocks; exit 1 on a difference")
    p.add_argument("--wall-factor", type=float, default=WALL_FACTOR,
                   help=f"with --check: how far a wall time may be from the recorded one (default x{WALL_FACTOR:g}; "
                        "every other figure must be equal)")
    args = p.parse_args(argv)
    unknown = [s for s in args.sections if s not in SECTIONS]
    if unknown:
        p.error(f"unknown section(s) {', '.join(unknown)}; known: {', '.join(SECTIONS)}")
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="readme-numbers-"))
    bad = []
    for section in args.sections or SECTIONS:
        text = RUNS[section](out, record=not args.check)
        rec = RECORDED / f"{section}.txt"
        if args.check:
            bad += differences(rec.read_text(encoding="utf-8"), text, section, args.wall_factor)
        else:
            RECORDED.mkdir(exist_ok=True)
            rec.write_text(text, encoding="utf-8")
            doc = write_block(section, text)
            print(f"wrote {rec.relative_to(ROOT)} and its <!-- numbers: {section} --> block in {doc.relative_to(ROOT)}")
    for line in bad:
        print(line)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
