"""Shared fixtures: Taichi is started once per test process on the arch under test.

Set ``TAICHI_COV_TEST_ARCH`` (cpu, cuda, vulkan) to run the kernel tests on another backend. The
SPIR-V backends (vulkan) have no 64-bit cos, acos or exp, so there the coverage field is f32 only:
cases of dtype f64 skip (README deviation 57).
"""
import os

import numpy as np
import pytest


@pytest.fixture(scope="session")
def arch() -> str:
    from taichi_cov.arch import init_taichi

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
