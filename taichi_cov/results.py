"""Run results: the time series, the summary, and writing a results folder (I/O only)."""
from __future__ import annotations

import csv
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geometry.grid import Grid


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


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temp file in the same folder, fsync, rename: never a half-written file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; results are for sharing
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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

    def save(self, out_dir: str | Path, force: bool = False, plots: bool = True) -> Path:
        """Write scenario.toml, summary.json, timeseries.csv, coverage.npz and coverage.png."""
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
        if plots:
            from .plots import plot_run

            plot_run(out)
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
        from .automaton import Mode

        for k in range(len(a["t"])):
            row = [f"{a['t'][k]:.6g}", f"{a['E'][k]:.9g}", f"{a['covered_fraction'][k]:.6f}",
                   f"{a['error_reduction'][k]:.6f}"]
            for i in range(n):
                x, y, z = a["pos"][k, i]
                v = a["voltage"][k, i]
                row += [f"{x:.5f}", f"{y:.5f}", f"{z:.5f}", f"{a['yaw'][k, i]:.5f}", Mode(int(a["mode"][k, i])).name,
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
