"""Choosing the backend: ``--arch auto`` never picks a software Vulkan device (it is slower than the CPU)."""
import os
import subprocess
import sys
from pathlib import Path

from taichi_cov.step.arch import vulkan_devices

_AUTO = """
from taichi_cov.step import arch
arch.vulkan_devices = lambda: {devices!r}
tried = []
real_try = arch._try
def spy(name, **kw):
    tried.append(name)
    return real_try(name, **kw) if name == "cpu" else False
arch._try = spy
print(arch.init_taichi("auto"), tried)
"""


def _auto(devices) -> str:
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    run = subprocess.run([sys.executable, "-c", _AUTO.format(devices=devices)], cwd=root, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    return run.stdout.strip().splitlines()[-1]


def test_auto_skips_a_software_vulkan_device_and_tries_a_hardware_one():
    assert _auto([("llvmpipe (LLVM 15.0.6, 256 bits)", True)]) == "cpu ['cuda', 'cpu']"
    assert _auto([]) == "cpu ['cuda', 'cpu']"
    assert _auto([("llvmpipe", True), ("AMD Radeon RX 7900", False)]) == "cpu ['cuda', 'vulkan', 'cpu']"


def test_the_vulkan_probe_names_each_device_and_whether_it_is_software():
    for name, software in vulkan_devices():  # whatever this machine has (maybe nothing)
        assert isinstance(name, str) and name and isinstance(software, bool)
