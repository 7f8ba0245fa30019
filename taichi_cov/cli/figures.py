"""Commands over a finished results folder: ``plot``, ``report``, ``animate``, ``export-domain``."""
from __future__ import annotations

from pathlib import Path

from ..errors import TaichiCovError
from .options import MESH_FORMATS

def _cmd_plot(args) -> int:
    from ..pictures.plots import plot_run

    d = Path(args.run_dir)
    if not (d / "summary.json").is_file():
        raise TaichiCovError(f"{d}: not a results folder (no summary.json)")
    from ..files.results import record_files

    for f in plot_run(d):
        record_files(d, [f])
        print(f)
    if args.export:
        from ..files.export import export_all

        for f in export_all(d):
            record_files(d, [f])
            print(f)
    return 0


def _results_dir(path: str) -> Path:
    d = Path(path)
    if not (d / "summary.json").is_file() or not (d / "timeseries.csv").is_file():
        raise TaichiCovError(f"{d}: not a results folder (no summary.json / timeseries.csv)")
    return d


def _cmd_report(args) -> int:
    from ..pictures.report import write_report

    from ..files.results import record_files

    d = _results_dir(args.run_dir)
    path = write_report(d, force=args.force)
    record_files(d, [path])
    print(path)
    return 0


def _cmd_animate(args) -> int:
    from ..pictures.animate import animate_cross_section, animate_run

    d = _results_dir(args.run_dir)
    if not 1 <= args.frames <= 150:
        raise TaichiCovError(f"--frames = {args.frames}: must be between 1 and 150")
    out = Path(args.out) if args.out else d / ("cross_section.gif" if args.cross_section else "agents.gif")
    if out.suffix.lower() != ".gif":
        raise TaichiCovError(f"--out {out}: must end in .gif")
    if out.exists() and not args.force:
        raise FileExistsError(f"{out}: exists (use --force to overwrite)")
    from ..files.results import record_files

    if args.cross_section:
        if not (d / "slices.npz").is_file():
            raise TaichiCovError(f"{d / 'slices.npz'}: no cross-section snapshots in this run "
                                 "(time.snapshot_every must be > 0)")
        path = animate_cross_section(d, out, max_frames=args.frames)
    else:
        path = animate_run(d, out, max_frames=args.frames)
    record_files(d, [path])  # listed only when it lies in the results folder
    print(path)
    return 0


#: mesh formats trimesh writes for a solid (its "xyz", "dict", ... are for point clouds or Python)


def _cmd_export(args) -> int:
    from ..domain import build_domain
    from ..scenario import load_scenario

    path = Path(args.path)
    if path.suffix.lower() not in MESH_FORMATS:
        raise TaichiCovError(f"{path}: the file name must end in one of {', '.join(MESH_FORMATS)}")
    if path.exists() and not args.force:
        raise FileExistsError(f"{path}: exists (use --force to overwrite)")
    dom = build_domain(load_scenario(args.scenario))
    dom.export(path, overwrite=args.force)
    print(args.path)
    return 0
