"""Issue 34: a run's numbers do not depend on the machine's floating-point code paths.

The decision path computes its transcendentals with :mod:`geometry.portable` (kernels:
``taichi_cov.kernels.portable_ti``) and its short dot products in a fixed order, so a run gives the same
bits whichever SIMD code NumPy dispatches to (``NPY_DISABLE_CPU_FEATURES``: AVX-512's SVML where the
machine has it), whichever variant glibc's libm picks (``GLIBC_TUNABLES``: its FMA/AVX2 or SSE2 sin, cos,
exp, log, pow, with other last bits) and whichever kernel OpenBLAS picks (``OPENBLAS_CORETYPE``). Each
switch runs the demo in a subprocess and compares summary.json (less its wall times), timeseries.csv and
coverage.npz bitwise with the plain run.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

#: summary keys that measure the machine, not the run
_TIMING = ("wall_seconds", "real_time_factor", "wall_breakdown", "controllers")


def _dispatched() -> list[str]:
    """The CPU features NumPy dispatches to here beyond its baseline (what NPY_DISABLE_CPU_FEATURES switches off)."""
    from numpy._core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__

    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f) and f not in __cpu_baseline__]


def _run(tmp: Path, name: str, env_extra: dict, t_final: float) -> dict:
    out = tmp / name
    env = {**os.environ, **env_extra}
    subprocess.run([sys.executable, "-m", "taichi_cov.cli", "run", "demo", "--t-final", str(t_final), "--out",
                    str(out), "--no-plots", "--no-progress", "--force"], env=env, check=True, capture_output=True,
                   timeout=1200)
    summary = json.loads((out / "summary.json").read_text())
    for k in _TIMING:
        summary.pop(k, None)
    z = np.load(out / "coverage.npz")
    return {"summary": json.dumps(summary, sort_keys=True),
            "timeseries": hashlib.sha256((out / "timeseries.csv").read_bytes()).hexdigest(),
            "coverage": hashlib.sha256(b"".join(np.ascontiguousarray(z[k]).tobytes() for k in sorted(z.files)))
            .hexdigest()}


def _switches() -> list:
    from numpy._core._multiarray_umath import __cpu_features__

    out = []
    feats = _dispatched()
    avx512 = [f for f in feats if f.startswith(("X86_V4", "AVX512"))]
    out.append(pytest.param({"NPY_DISABLE_CPU_FEATURES": " ".join(avx512)}, id="numpy-avx512-off",
                            marks=pytest.mark.skipif(not __cpu_features__.get("AVX512_SKX"),
                                                     reason="no AVX-512 here: NumPy runs no SVML code to switch off")))
    out.append(pytest.param({"NPY_DISABLE_CPU_FEATURES": " ".join(feats)}, id="numpy-simd-off",
                            marks=pytest.mark.skipif(not feats, reason="NumPy dispatches to nothing beyond its baseline")))
    glibc = platform.libc_ver()[0] == "glibc" and platform.machine() in ("x86_64", "AMD64")
    out.append(pytest.param({"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX2_Usable,-FMA_Usable"},
                            id="glibc-libm-sse2", marks=pytest.mark.skipif(not glibc, reason="not glibc on x86-64")))
    out.append(pytest.param({"OPENBLAS_CORETYPE": "Prescott"}, id="openblas-prescott"))
    return out


_PLAIN: dict = {}  # the plain run of each length, once per session


def _check(tmp_path: Path, env_extra: dict, t_final: float) -> None:
    if t_final not in _PLAIN:
        _PLAIN[t_final] = _run(tmp_path, "plain", {}, t_final)
    plain = _PLAIN[t_final]
    other = _run(tmp_path, "switched", env_extra, t_final)
    for key in plain:
        assert other[key] == plain[key], key


@pytest.mark.parametrize("env_extra", _switches())
def test_a_short_demo_has_the_same_bits_with_every_code_path(tmp_path, env_extra):
    _check(tmp_path, env_extra, 200.0)  # libm's SSE2 variants gave the old code other numbers from t = 143 s


@pytest.mark.slow
@pytest.mark.parametrize("env_extra", _switches())
def test_a_600_s_demo_has_the_same_bits_with_every_code_path(tmp_path, env_extra):
    _check(tmp_path, env_extra, 600.0)


def test_the_glibc_switch_does_change_libms_last_bits():
    """The switch the test above relies on is live: glibc's SSE2 variants give other last bits than its
    FMA ones for some arguments (so equal runs mean the run does not read libm)."""
    if not (platform.libc_ver()[0] == "glibc" and platform.machine() in ("x86_64", "AMD64")):
        pytest.skip("not glibc on x86-64")
    code = ("import math, hashlib, random; random.seed(1); "
            "print(hashlib.sha1(repr([math.sin(random.uniform(-10, 10)) for _ in range(20000)]).encode()).hexdigest())")
    plain = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    sse2 = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          env={**os.environ, "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX2_Usable,-FMA_Usable"}
                          ).stdout
    if plain == sse2:
        pytest.skip("this CPU has no FMA: glibc ran its SSE2 variants both times")
    assert plain != sse2
