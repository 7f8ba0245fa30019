"""Choosing and starting the Taichi backend, quietly; the one list of arch names.

Importing this module does not import Taichi (the CLI and the study files read :data:`ARCHS`).
Taichi prints a banner at ``import taichi`` and ``[Taichi] Starting on arch=...`` at every
``ti.init``. ``taichi_cov/__init__.py`` sets ``ENABLE_TAICHI_HEADER_PRINT=0`` (unless already set)
before anything imports Taichi, and :func:`init_taichi` swallows the start line unless the
``taichi_cov`` logger is enabled for INFO (``taichi-cov --verbose``). A requested GPU arch that
is not available falls back to the CPU with one notice on the ``taichi_cov`` logger (WARNING).
"""
from __future__ import annotations

import contextlib
import io
import logging
import os
import warnings

#: every value ``--arch`` and the study / sweep files accept
ARCHS = ("cpu", "cuda", "vulkan", "auto")
#: the archs that need a GPU (a Ray task then asks for one)
GPU_ARCHS = ("cuda", "vulkan")


def _ti_archs() -> dict:
    import taichi as ti

    return {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}
log = logging.getLogger("taichi_cov")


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

    verbose = log.isEnabledFor(logging.INFO)
    quiet = contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO())
    with quiet, warnings.catch_warnings():
        if not verbose:
            warnings.simplefilter("ignore")
        ti.init(arch=_ti_archs()[name], offline_cache=True, log_level=ti.INFO if verbose else ti.ERROR, **kw)
    return current_arch() == name


#: at most this many CPU threads per core (os.cpu_count()) may be asked for: more only thrash (README)
THREADS_PER_CPU = 4


def check_threads(threads: int | None, flag: str = "--threads") -> None:
    """Refuse a thread count outside [1, THREADS_PER_CPU x os.cpu_count()] before any thread starts."""
    if threads is None:
        return
    cpus = os.cpu_count() or 1
    cap = THREADS_PER_CPU * cpus
    if isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= cap:
        raise ValueError(f"{flag} = {threads!r}: must be an integer in [1, {cap}] ({THREADS_PER_CPU} x the "
                         f"{cpus} CPUs of this machine)")


def init_taichi(arch: str = "cpu", threads: int | None = None) -> str:
    """Start Taichi on ``arch`` (cpu, cuda, vulkan, auto) and return the arch actually used.

    ``auto`` tries CUDA, then Vulkan, explicitly, and falls back to the CPU: Taichi 1.7's generic
    ``ti.gpu`` probes OpenGL and can crash a headless machine. An already running runtime on the
    requested arch is reused (re-initialising would free every existing field). ``TI_ARCH`` in the
    environment overrides the argument inside Taichi; the returned name says what really runs.
    A GPU arch that is not available here runs on the CPU, with one notice (logger ``taichi_cov``).
    """
    if arch not in ARCHS:
        raise ValueError(f"--arch = {arch!r}: must be one of {', '.join(ARCHS)}")
    check_threads(threads)
    running = current_arch()
    if running is not None and (arch == running or arch == "auto"):
        return running
    kw = {"cpu_max_num_threads": threads} if threads else {}
    if arch == "auto":
        for name in GPU_ARCHS:
            try:
                if _try(name):
                    return name
            except Exception:  # noqa: BLE001 - a missing driver must not stop the CPU fallback
                pass
        _try("cpu", **kw)
        log.info("--arch auto: no CUDA or Vulkan device here; running on the CPU")
        return "cpu"
    _try(arch, **kw)
    got = current_arch() or "cpu"
    if got != arch:
        env = os.environ.get("TI_ARCH")
        why = f"TI_ARCH={env} overrides it" if env else f"no {arch} device is available here"
        log.warning("taichi-cov: notice: --arch %s requested but %s; running on %s", arch, why,
                    "the CPU" if got == "cpu" else got)
    return got
