"""Shared fixtures: Taichi is started once per test process on the arch under test.

Set ``TAICHI_COV_TEST_ARCH`` (cpu, cuda, vulkan) to run the kernel tests on another backend.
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


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
