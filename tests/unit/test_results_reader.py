"""One reader of a results folder (results.RunData), no backend chosen at import, one list of mode names."""
from __future__ import annotations

import subprocess
import sys

from taichi_cov.pictures import animate, plots, report

from taichi_cov.files import export, results
from taichi_cov.protocol.automaton import MODE_NAMES, Mode


def test_plots_exports_reports_and_animations_read_through_results_rundata():
    assert plots.RunData is export.RunData is report.RunData is animate.RunData is results.RunData


def test_mode_names_are_the_automaton_s():
    assert MODE_NAMES == tuple(m.name for m in Mode) and plots.MODE_NAMES is export.MODE_NAMES is MODE_NAMES


def test_importing_the_figure_modules_chooses_no_matplotlib_backend():
    code = ("import sys, taichi_cov.pictures.plots, taichi_cov.files.export, taichi_cov.pictures.report, taichi_cov.pictures.animate, "
            "taichi_cov.files.results, taichi_cov.studies, taichi_cov.cli\n"
            "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'\n"
            "assert 'taichi' not in sys.modules, 'taichi imported'\n"
            "import taichi_cov.pictures.plots as p\n"
            "p.plt.figure()\n"
            "import matplotlib\n"
            "print(matplotlib.get_backend().lower())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={"MPLBACKEND": "",
                         "PYTHONPATH": ":".join(sys.path)})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "agg"  # chosen when a figure is first drawn
