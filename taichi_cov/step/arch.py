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


#: VkPhysicalDeviceType of a device that runs on the CPU (Mesa's lavapipe, SwiftShader)
_VK_DEVICE_TYPE_CPU = 4


def vulkan_devices() -> "list[tuple[str, bool]]":
    """The Vulkan devices here, as (name, is_software), asked of the Vulkan loader directly (no Taichi);
    empty where there is no loader or no device. A software device runs on the CPU, far slower than
    Taichi's CPU backend, so ``--arch auto`` skips it."""
    import ctypes
    import ctypes.util

    try:
        vk = ctypes.CDLL(ctypes.util.find_library("vulkan") or "libvulkan.so.1")
    except OSError:
        return []

    class InstanceInfo(ctypes.Structure):  # VkInstanceCreateInfo
        _fields_ = [("sType", ctypes.c_int32), ("pNext", ctypes.c_void_p), ("flags", ctypes.c_uint32),
                    ("pApplicationInfo", ctypes.c_void_p), ("enabledLayerCount", ctypes.c_uint32),
                    ("ppEnabledLayerNames", ctypes.c_void_p), ("enabledExtensionCount", ctypes.c_uint32),
                    ("ppEnabledExtensionNames", ctypes.c_void_p)]

    info = InstanceInfo(sType=1)  # VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO
    inst = ctypes.c_void_p()
    if vk.vkCreateInstance(ctypes.byref(info), None, ctypes.byref(inst)) != 0:
        return []
    try:
        count = ctypes.c_uint32(0)
        vk.vkEnumeratePhysicalDevices(inst, ctypes.byref(count), None)
        handles = (ctypes.c_void_p * count.value)()
        if count.value == 0 or vk.vkEnumeratePhysicalDevices(inst, ctypes.byref(count), handles) not in (0, 5):
            return []
        out = []
        for h in handles[: count.value]:
            props = ctypes.create_string_buffer(4096)  # VkPhysicalDeviceProperties (< 1 KiB)
            vk.vkGetPhysicalDeviceProperties(ctypes.c_void_p(h), props)
            kind = int.from_bytes(props.raw[16:20], "little")  # deviceType, after four uint32
            name = props.raw[20:276].split(b"\0", 1)[0].decode("utf-8", "replace")  # deviceName[256]
            out.append((name, kind == _VK_DEVICE_TYPE_CPU))
        return out
    finally:
        vk.vkDestroyInstance(inst, None)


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

    ``auto`` tries CUDA, then Vulkan (only where a hardware Vulkan device exists: a software one such as
    Mesa's lavapipe is ~45× slower than the CPU backend), and falls back to the CPU: Taichi 1.7's
    generic ``ti.gpu`` probes OpenGL and can crash a headless machine. An already running runtime on the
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
            if name == "vulkan" and not any(not soft for _, soft in vulkan_devices()):
                continue  # no Vulkan device, or only a software one (slower than the CPU backend)
            try:
                if _try(name):
                    return name
            except Exception:  # noqa: BLE001 - a missing driver must not stop the CPU fallback
                pass
        _try("cpu", **kw)
        log.info("--arch auto: no CUDA or Vulkan device here; running on the CPU")
        return "cpu"
    if arch == "vulkan" and vulkan_devices() and all(soft for _, soft in vulkan_devices()):
        log.info("taichi-cov: --arch vulkan runs on a software Vulkan device (%s), slower than --arch cpu",
                 vulkan_devices()[0][0])
    _try(arch, **kw)
    got = current_arch() or "cpu"
    if got != arch:
        env = os.environ.get("TI_ARCH")
        why = f"TI_ARCH={env} overrides it" if env else f"no {arch} device is available here"
        log.warning("taichi-cov: notice: --arch %s requested but %s; running on %s", arch, why,
                    "the CPU" if got == "cpu" else got)
    return got
