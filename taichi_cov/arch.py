"""Choosing and starting the Taichi backend; the one list of arch names.

Importing this module does not import Taichi (the CLI and the study files read :data:`ARCHS`).
"""
from __future__ import annotations

import os
import warnings

#: every value ``--arch`` and the study / sweep files accept
ARCHS = ("cpu", "cuda", "vulkan", "auto")
#: the archs that need a GPU (a Ray task then asks for one)
GPU_ARCHS = ("cuda", "vulkan")


def _ti_archs() -> dict:
    import taichi as ti

    return {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}


def current_arch() -> str | None:
    """The arch Taichi's runtime is running on, or None before ``ti.init``."""
    import taichi as ti

    rt = ti.lang.impl.get_runtime()
    if rt.prog is None:
        return None
    arch = ti.lang.impl.current_cfg().arch
    for name, value in _ti_archs().items():
        if arch == value:
            return name
    return "cpu" if arch in (ti.x64, ti.arm64) else str(arch)


def _try(name: str, **kw) -> bool:
    import taichi as ti

    ti.init(arch=_ti_archs()[name], offline_cache=True, log_level=ti.ERROR, **kw)
    return current_arch() == name


def init_taichi(arch: str = "cpu", threads: int | None = None) -> str:
    """Start Taichi on ``arch`` (cpu, cuda, vulkan, auto) and return the arch actually used.

    ``auto`` tries CUDA, then Vulkan, explicitly, and falls back to the CPU: Taichi 1.7's generic
    ``ti.gpu`` probes OpenGL and can crash a headless machine. An already running runtime on the
    requested arch is reused (re-initialising would free every existing field). ``TI_ARCH`` in the
    environment overrides the argument inside Taichi; the returned name says what really runs.
    """
    if arch not in ARCHS:
        raise ValueError(f"--arch = {arch!r}: must be one of {', '.join(ARCHS)}")
    running = current_arch()
    if running is not None and (arch == running or arch == "auto"):
        return running
    kw = {"cpu_max_num_threads": threads} if threads else {}
    if arch == "auto":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for name in GPU_ARCHS:
                try:
                    if _try(name):
                        return name
                except Exception:  # noqa: BLE001 - a missing driver must not stop the CPU fallback
                    pass
        _try("cpu", **kw)
        return "cpu"
    _try(arch, **kw)
    got = current_arch() or "cpu"
    if got != arch:
        env = os.environ.get("TI_ARCH")
        why = f" (TI_ARCH={env} overrides the argument)" if env else " (not available here)"
        warnings.warn(f"requested arch {arch!r} but Taichi runs on {got!r}{why}", RuntimeWarning, stacklevel=2)
    return got
