"""Many simulations, one per point: scaling studies, controller comparisons and parameter sweeps.

One runner (:mod:`.runner`: a fresh spawned process per run, locally or as Ray tasks), one table
writer (:mod:`.tables`: CSV / Markdown / JSON), one module per study kind (:mod:`.scale`,
:mod:`.compare`, :mod:`.sweep_spec` and :mod:`.sweep`). Study and sweep files are read through
:mod:`taichi_cov.scenario`.

May import every room of the core below it (the step, files, pictures, the scenario); only the CLI
imports it.
"""
from .compare import compare_controllers, compare_one, controller_variant, format_compare_table
from .runner import Finished, run_all, run_local, run_ray, run_tasks
from .scale import ScaleStudy, fit_slope, load_study, measure_point, run_study, scenario_variant
from .sweep import (SweepInterrupted, comparable, format_sweep_table, prepare_sweep_dir, run_sweep, sweep_one,
                    sweep_rows, write_sweep_tables)
from .sweep_spec import SweepRun, SweepSpec, load_sweep, sweep_doc, sweep_runs, sweep_to_toml
from .tables import write_table

__all__ = ["Finished", "format_compare_table", "ScaleStudy", "SweepInterrupted", "SweepRun", "SweepSpec", "comparable", "compare_controllers",
           "compare_one", "controller_variant", "fit_slope", "format_sweep_table", "load_study", "load_sweep",
           "measure_point", "prepare_sweep_dir", "run_all", "run_local", "run_ray", "run_study", "run_sweep",
           "run_tasks", "scenario_variant", "sweep_doc", "sweep_one", "sweep_rows", "sweep_runs", "sweep_to_toml",
           "write_sweep_tables", "write_table"]
