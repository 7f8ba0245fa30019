"""Shared fixtures: Taichi is started once per test process on the arch under test.

Set ``TAICHI_COV_TEST_ARCH`` (cpu, cuda, vulkan) to run the kernel tests on another backend. The
SPIR-V backends (vulkan) have no 64-bit cos, acos or exp, so there the coverage field is f32 only:
cases of dtype f64 skip (README deviation 57).

The test-only plug-ins of ``tests/plugin_pkg`` are found without installing them: at start-up this
file puts the package on ``sys.path`` and, in a temporary folder also on ``sys.path``, a generated
``.dist-info`` holding its entry points (read from its ``pyproject.toml``), so
``importlib.metadata`` sees them as installed; ``PYTHONPATH`` carries both to subprocesses. Users'
installs (README's first command) never see them.
"""
import atexit
import os
import shutil
import sys
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pytest

PLUGIN_PKG = Path(__file__).resolve().parent / "plugin_pkg"


def _register_test_plugins() -> Path:
    """A dist-info for ``tests/plugin_pkg`` in a fresh temporary folder; both put on sys.path and PYTHONPATH."""
    meta = tomllib.loads((PLUGIN_PKG / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    site = Path(tempfile.mkdtemp(prefix="taichi-cov-test-plugins-"))
    atexit.register(shutil.rmtree, site, True)
    info = site / f"{meta['name'].replace('-', '_')}-{meta['version']}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {meta['name']}\nVersion: {meta['version']}\n")
    groups = meta.get("entry-points", {})
    (info / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items()) + "\n" for group, eps in groups.items()))
    for path in (str(PLUGIN_PKG), str(site)):
        if path not in sys.path:
            sys.path.insert(0, path)
    os.environ["PYTHONPATH"] = os.pathsep.join([str(PLUGIN_PKG), str(site)] +
                                               [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    return site


TEST_PLUGIN_SITE = _register_test_plugins()


@pytest.fixture(scope="session")
def arch() -> str:
    from taichi_cov.step.arch import init_taichi

    want = os.environ.get("TAICHI_COV_TEST_ARCH", "cpu")
    got = init_taichi(want)
    if got != want:
        pytest.skip(f"arch {want} not available (running {got})")
    return got


def _dtypes_of(arch: str) -> tuple:
    return ("f32", "f64") if arch in ("cpu", "cuda") else ("f32",)


@pytest.fixture(scope="session")
def dtypes(arch) -> tuple:
    """The coverage dtypes the arch under test computes."""
    return _dtypes_of(arch)


@pytest.fixture
def f64(arch) -> str:
    """``"f64"``, for a test that needs it; skipped on an arch without 64-bit trigonometry."""
    if "f64" not in _dtypes_of(arch):
        pytest.skip(f"arch {arch}: no 64-bit cos, acos or exp (coverage in f32 only)")
    return "f64"


@pytest.fixture(autouse=True)
def _dtype_f64_needs_64_bit_math(request):
    """Skip a case parametrised with dtype f64 on an arch without 64-bit trigonometry."""
    spec = getattr(request.node, "callspec", None)
    arch = os.environ.get("TAICHI_COV_TEST_ARCH", "cpu")
    if spec is not None and spec.params.get("dtype") == "f64" and "f64" not in _dtypes_of(arch):
        pytest.skip(f"arch {arch}: no 64-bit cos, acos or exp (coverage in f32 only)")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


#: ``python -m pytest -m smoke``: a few minutes' check of every wing (issue 34 item 3). A test id without
#: parameters marks every parametrisation of it. Timed on a 2-core VM with load ~10 (issue 34 item 3). Kept here, in one place; a listed id that names no test
#: fails the collection (a rename cannot silently shrink the smoke set).
SMOKE = (
    # kernels against the NumPy reference
    "tests/reference/test_kernel_matches_reference.py::test_coverage_update_and_incremental_error_match_reference[f64-1e-12]",
    "tests/reference/test_kernel_matches_reference.py::test_sensed_count_change_matches_reference[f32]",
    "tests/reference/test_motion_matches_reference.py::test_the_motion_stage_gives_bitwise_the_numpy_reference_on_random_teams",
    # model and protocol
    "tests/unit/test_bounds.py::test_the_papers_example_gives_31_agents",
    "tests/unit/test_guards.py::test_the_edge_table_is_exactly_the_papers_twelve_edges",
    "tests/unit/test_plugin_contract.py::test_a_table_for_a_plug_in_without_settings_is_refused",
    # a run and its resume; files
    "tests/system/test_resume.py::test_resume_of_a_finished_run_does_nothing",
    "tests/unit/test_checkpoint.py::test_an_empty_file_is_refused",
    # plug-ins
    "tests/unit/test_plugins.py::test_find_returns_the_external_class",
    "tests/unit/test_plugins.py::test_scenario_with_broken_or_malformed_plugin_fails_naming_it",
    "tests/unit/test_plugin_contract.py::test_a_settings_error_is_a_scenario_error_on_the_settings_table",
    "tests/unit/test_plugin_calls.py::test_a_keyboard_interrupt_the_plugin_raises_itself_is_its_failure_named",
    # the learning API
    "tests/system/test_rl_parallel.py::test_observations_lie_in_their_spaces",
    "tests/system/test_rl_vector.py::test_a_simulation_refuses_an_environment_slab_made_for_another_layout",
    # figures
    "tests/system/test_plots.py::test_run_writes_every_figure_and_the_exports",
    # the scenario loader
    "tests/unit/test_scenario_toml.py::test_every_field_reads_back",
    "tests/unit/test_scenario_base.py::test_a_scenario_overrides_two_values_of_a_builtin",
    "tests/unit/test_scenario_validation.py::test_bad_agent_values_name_file_field_and_range",
    "tests/unit/test_scenario_validation.py::test_builtin_scenarios_load_and_round_trip_through_toml",
    # the CLI's errors
    "tests/unit/test_scenario_validation.py::test_cli_reports_a_bad_scenario_with_exit_status_2_and_no_traceback",
    "tests/system/test_bad_input.py::test_out_below_a_file_is_refused",
    "tests/system/test_bad_input.py::test_a_step_count_beyond_the_limit_is_refused_at_load",
    "tests/system/test_bad_input.py::test_a_tiny_spacing_fails_fast_with_the_estimate",
    "tests/system/test_cli_output.py::test_without_debug_an_error_is_one_line",
    "tests/system/test_cli_output.py::test_a_usage_error_is_one_line",
    # studies, and the house's layering
    "tests/unit/test_study_runner.py::test_a_task_s_exception_is_raised_as_it_was_raised",
    "tests/system/test_studies_keep_and_check.py::test_a_scale_point_beyond_theorem_4_is_refused_before_the_first_point_runs",
    "tests/unit/test_errors_cross_processes.py::test_every_taichi_cov_error_survives_a_pickle_round_trip",
    "tests/unit/test_import_contracts.py::test_no_room_imports_a_room_above_it",
)


@pytest.hookimpl(tryfirst=True)  # before -m deselects
def pytest_collection_modifyitems(config, items):
    """Mark the :data:`SMOKE` tests ``smoke``; a listed id naming no test of a collected file is an error."""
    root = Path(config.rootpath)
    base = {}
    for item in items:
        base.setdefault(item.nodeid.split("[", 1)[0], []).append(item)
    collected = {nid.split("::", 1)[0] for nid in base}
    missing = []
    for nid in SMOKE:
        path = nid.split("::", 1)[0]
        if not (root / path).is_file():
            missing.append(f"{nid} (no such file)")
        elif path in collected and nid not in base and not any(i.nodeid == nid for i in items):
            missing.append(f"{nid} (no such test)")
        for item in base.get(nid, []) or [i for i in items if i.nodeid == nid]:
            item.add_marker(pytest.mark.smoke)
    if missing:
        raise pytest.UsageError("tests/conftest.py SMOKE lists tests that do not exist (renamed?): "
                                + "; ".join(missing))
