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
