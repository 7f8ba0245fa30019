"""What the memory benchmarks' child processes start with: ``rss()``, this process's resident bytes now, and
``init_taichi`` already called on the CPU (each figure is measured in a fresh process, from after that point)."""

#: the child script's first lines (``python -c RSS_PRELUDE + body``)
RSS_PRELUDE = r"""
import json, os, sys, time
def rss():
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
from taichi_cov.step.arch import init_taichi
init_taichi("cpu", None)
"""
