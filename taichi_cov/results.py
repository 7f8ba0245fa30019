"""Run results: the time series, the summary, writing a results folder and the one reader of it (I/O only).

Writing: :class:`RunResult` ``.save`` writes the data files; figures are :func:`taichi_cov.plots.plot_run`'s.
Reading: :class:`RunData` is what figures, exports and reports read a results folder through.
Files are written with :func:`atomic_write_bytes` under one permission policy (see there).
"""
from __future__ import annotations

import csv
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geometry.grid import Grid

from .automaton import MODE_NAMES


@dataclass
class TimeSeries:
    """Logged samples: global figures plus per-agent pose, mode and voltage."""

    n_agents: int
    t: list = field(default_factory=list)
    E: list = field(default_factory=list)
    covered_fraction: list = field(default_factory=list)
    error_reduction: list = field(default_factory=list)
    pos: list = field(default_factory=list)
    yaw: list = field(default_factory=list)
    mode: list = field(default_factory=list)
    voltage: list = field(default_factory=list)

    def append(self, t, E, cf, er, pos, yaw, mode, voltage) -> None:
        self.t.append(float(t))
        self.E.append(float(E))
        self.covered_fraction.append(float(cf))
        self.error_reduction.append(float(er))
        self.pos.append(np.array(pos, dtype=np.float64))
        self.yaw.append(np.array(yaw, dtype=np.float64))
        self.mode.append(np.array(mode, dtype=np.int64))
        self.voltage.append(np.array(voltage, dtype=np.float64))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"t": np.asarray(self.t), "E": np.asarray(self.E),
                "covered_fraction": np.asarray(self.covered_fraction),
                "error_reduction": np.asarray(self.error_reduction),
                "pos": np.asarray(self.pos).reshape(-1, self.n_agents, 3),
                "yaw": np.asarray(self.yaw).reshape(-1, self.n_agents),
                "mode": np.asarray(self.mode).reshape(-1, self.n_agents),
                "voltage": np.asarray(self.voltage).reshape(-1, self.n_agents)}


def prepare_out_dir(path: str | Path, force: bool = False) -> Path:
    """Create the results folder; refuse a non-empty existing one unless ``force``."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise FileExistsError(f"--out {p}: exists and is not a directory")
    if p.is_dir() and any(p.iterdir()) and not force:
        raise FileExistsError(f"--out {p}: directory exists and is not empty (use --force to overwrite)")
    p.mkdir(parents=True, exist_ok=True)
    return p


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temp file in the same folder, fsync, rename: never a half-written file.

    Permission policy (every file taichi-cov writes): ``0o666`` less the process umask, as
    ``open()`` would create it — results are for sharing, and a user's umask (e.g. 077) is obeyed.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _umask() -> int:
    """The process umask (read without changing it where Linux allows; else set and restored at once)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


@dataclass
class RunResult:
    """What ``Simulation.run`` returns: summary, series, final field and grid."""

    scenario: object
    summary: dict
    series: TimeSeries
    coverage: np.ndarray
    grid: Grid
    snapshots: list = field(default_factory=list)  #: (t, Q on the plane y index ``slice_index``)
    slice_index: int = 0

    def save(self, out_dir: str | Path, force: bool = False) -> Path:
        """Write scenario.toml, summary.json, timeseries.csv, coverage.npz (and slices.npz); figures: ``plot_run``."""
        from .scenario import to_toml

        out = prepare_out_dir(out_dir, force)
        atomic_write_bytes(out / "scenario.toml", to_toml(self.scenario).encode())
        atomic_write_bytes(out / "summary.json", (json.dumps(self.summary, indent=2) + "\n").encode())
        self._write_csv(out / "timeseries.csv")
        import io

        buf = io.BytesIO()
        np.savez_compressed(buf, Q=self.coverage.astype(np.float32), origin=self.grid.origin,
                            spacing=self.grid.spacing, mask=self.grid.mask)
        atomic_write_bytes(out / "coverage.npz", buf.getvalue())
        if self.snapshots:
            buf = io.BytesIO()
            np.savez_compressed(buf, t=np.array([t for t, _ in self.snapshots]),
                                Q=np.stack([q for _, q in self.snapshots]), j=self.slice_index,
                                y=self.grid.origin[1] + (self.slice_index + 0.5) * self.grid.spacing[1],
                                origin=self.grid.origin, spacing=self.grid.spacing,
                                mask=self.grid.mask[:, self.slice_index, :])
            atomic_write_bytes(out / "slices.npz", buf.getvalue())
        return out

    def _write_csv(self, path: Path) -> None:
        a = self.series.arrays()
        n = self.series.n_agents
        header = ["t", "E", "covered_fraction", "error_reduction"]
        for i in range(n):
            header += [f"x{i}", f"y{i}", f"z{i}", f"psi{i}", f"mode{i}", f"voltage{i}"]
        import io

        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(header)
        for k in range(len(a["t"])):
            row = [f"{a['t'][k]:.6g}", f"{a['E'][k]:.9g}", f"{a['covered_fraction'][k]:.6f}",
                   f"{a['error_reduction'][k]:.6f}"]
            for i in range(n):
                x, y, z = a["pos"][k, i]
                v = a["voltage"][k, i]
                row += [f"{x:.5f}", f"{y:.5f}", f"{z:.5f}", f"{a['yaw'][k, i]:.5f}", MODE_NAMES[int(a["mode"][k, i])],
                        "" if np.isnan(v) else f"{v:.4f}"]
            w.writerow(row)
        atomic_write_bytes(path, buf.getvalue().encode())


def load_timeseries(path: str | Path) -> dict[str, np.ndarray]:
    """Read a timeseries.csv back into arrays (modes as names)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    cols = {h: [r[k] for r in body] for k, h in enumerate(header)}
    out: dict[str, np.ndarray] = {}
    for h, vals in cols.items():
        if h.startswith("mode"):
            out[h] = np.asarray(vals)
        else:
            out[h] = np.asarray([float(v) if v else np.nan for v in vals])
    return out


def read_scenario_toml(path: str | Path) -> dict:
    """The saved ``scenario.toml`` as a parsed table (what the figures read; not re-validated)."""
    from .scenario import read_toml

    return read_toml(path)


def agent_params(scenario: dict, n: int) -> list[dict]:
    """Per-agent body and sensor parameters: ``[[agents]]`` entries over ``[defaults]``."""
    base = {"body_radius": 0.5, "sensing_range": 10.0, "half_angle_deg": 60.0, "mu": 100.0}
    base.update(scenario.get("defaults", {}))
    listed = scenario.get("agents", [])
    out = []
    for i in range(n):
        p = dict(base)
        if i < len(listed):
            p.update(listed[i])
        out.append(p)
    return out


def mode_codes(names: np.ndarray) -> np.ndarray:
    """Mode names (as in timeseries.csv) to integer codes 0..5 (-1 for anything unknown)."""
    codes = np.full(names.shape, -1, dtype=np.int64)
    for k, m in enumerate(MODE_NAMES):
        codes[names == m] = k
    return codes


class RunData:
    """Everything a figure, an export or a report needs from a results folder, loaded once."""

    def __init__(self, run_dir: str | Path) -> None:
        d = Path(run_dir)
        self.dir = d
        self.summary = json.loads((d / "summary.json").read_text())
        self.ts = load_timeseries(d / "timeseries.csv")
        self.scenario = read_scenario_toml(d / "scenario.toml") if (d / "scenario.toml").is_file() else {}
        self.t = np.asarray(self.ts["t"], dtype=float)
        n = 0
        while f"x{n}" in self.ts:
            n += 1
        self.n = n
        self.pos = np.stack([np.stack([self.ts[f"{c}{i}"] for c in "xyz"], axis=-1) for i in range(n)], axis=1) \
            if n else np.zeros((len(self.t), 0, 3))
        self.yaw = np.stack([self.ts[f"psi{i}"] for i in range(n)], axis=1) if n else np.zeros((len(self.t), 0))
        self.voltage = np.stack([self.ts[f"voltage{i}"] for i in range(n)], axis=1) if n else np.zeros((len(self.t), 0))
        self.mode_names = np.stack([self.ts[f"mode{i}"] for i in range(n)], axis=1) if n \
            else np.zeros((len(self.t), 0), dtype=str)
        self.mode = mode_codes(self.mode_names)
        self.airborne = self.mode_names != "GROUND"
        self.agents = agent_params(self.scenario, n)
        self.c_star = float(self.scenario.get("coverage", {}).get("c_star", 10.0))
        self.name = self.summary.get("scenario", self.scenario.get("name", d.name))
        npz = d / "coverage.npz"
        if npz.is_file():
            with np.load(npz) as z:
                self.Q = np.asarray(z["Q"], dtype=float)
                self.origin = np.asarray(z["origin"], dtype=float)
                self.spacing = np.asarray(z["spacing"], dtype=float)
                self.mask = np.asarray(z["mask"], dtype=bool)
        else:
            self.Q = None

    def slices(self) -> dict[str, np.ndarray | float]:
        """``slices.npz``: ``t`` (T,), ``Q`` (T, nx, nz) on the plane y = ``y``, ``mask``, ``origin``, ``spacing``."""
        src = self.dir / "slices.npz"
        if not src.is_file():
            raise FileNotFoundError(f"{src}: no cross-section snapshots (run with time.snapshot_every > 0)")
        with np.load(src) as z:
            return {"t": np.asarray(z["t"], float), "Q": np.asarray(z["Q"], float),
                    "mask": np.asarray(z["mask"], bool), "origin": np.asarray(z["origin"], float),
                    "spacing": np.asarray(z["spacing"], float), "y": float(z["y"])}

    def scenario_text(self) -> str:
        """The saved ``scenario.toml`` as written, or a note that the folder has none."""
        p = self.dir / "scenario.toml"
        return p.read_text(encoding="utf-8") if p.is_file() else "(no scenario.toml)"

    def axes(self):
        """Voxel-centre coordinates along x, y, z."""
        return tuple(self.origin[k] + (np.arange(self.Q.shape[k]) + 0.5) * self.spacing[k] for k in range(3))

    def y0_index(self) -> int:
        """Index of the voxel layer whose centres lie closest to the plane y = 0."""
        return int(np.argmin(np.abs(self.axes()[1])))
