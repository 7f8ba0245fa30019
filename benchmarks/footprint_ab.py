"""A/B of the footprint kernel (issue 35): ``footprint.py`` of a baseline revision beside this checkout's, same
process, same inputs: one step of dt = 0.2 s from the same random Q (is Q bitwise? the largest relative one-step
difference of Q and of every output), then interleaved timings.

    python benchmarks/footprint_ab.py [--rev f8e5d72] [spacing ...]
    python benchmarks/footprint_ab.py --base /path/to/other/checkout [spacing ...]

``--rev`` loads only that revision's ``footprint.py`` (beside this checkout's other kernel modules); ``--base``
loads another checkout's whole ``taichi_cov`` package under another name, for revisions whose kernel modules
changed together (issue 33: the storage's capacity classes).
"""
import importlib.util, os, subprocess, sys, tempfile
import numpy as np
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
rev = "f8e5d72"
if len(sys.argv) > 2 and sys.argv[1] == "--rev":
    rev = sys.argv[2]
    del sys.argv[1:3]
base_dir = None
if len(sys.argv) > 2 and sys.argv[1] == "--base":
    base_dir = sys.argv[2]
    del sys.argv[1:3]
from taichi_cov.step.arch import init_taichi
init_taichi("cpu", None)
import taichi_cov.kernels as K
from taichi_cov.kernels import footprint as new
if base_dir is not None:  # the other checkout's package as _base_taichi_cov (its relative imports stay inside it)
    link_dir = tempfile.mkdtemp()
    os.symlink(os.path.join(os.path.abspath(base_dir), "taichi_cov"), os.path.join(link_dir, "_base_taichi_cov"))
    sys.path.insert(0, link_dir)
    base = importlib.import_module("_base_taichi_cov.kernels.footprint")
else:
    src = subprocess.run(["git", "-C", HERE, "show", f"{rev}:taichi_cov/kernels/footprint.py"], check=True,
                         capture_output=True, text=True).stdout
    base_path = os.path.join(tempfile.mkdtemp(), "base_footprint.py")
    with open(base_path, "w") as fh:
        fh.write(src)
    spec = importlib.util.spec_from_file_location("taichi_cov.kernels._base_fp", base_path)
    base = importlib.util.module_from_spec(spec); sys.modules[spec.name] = base; spec.loader.exec_module(base)
from taichi_cov import load_scenario
from geometry.domains import Hemisphere
import _workload as W
sc = load_scenario("hemisphere-10")
p = W.params_from_specs(sc.agents); n = len(p); act = np.ones(n, bool); nb = W.neighbours(p, act)
spacings = [float(s) for s in sys.argv[1:]] or [1.0, 0.5, 0.25]
for h in spacings:
    grid = Hemisphere(radius=40.0).make_grid(h)
    rng = np.random.default_rng(0); Q0 = np.where(grid.mask, rng.uniform(0, sc.c_star, grid.shape), 0.0)
    fs = []
    for mod in (base, new):
        f = mod.CoverageField(grid, sc.c_star, n, max_range=10.0, dtype="f32"); f.load(Q0); fs.append(f)
    # correctness: one step each from the same Q
    outs = [f.footprint_step(p, act, nb, 0.2) for f in fs]
    qa, qb = fs[0].to_numpy(), fs[1].to_numpy()
    d = np.abs(qa - qb) / np.maximum(np.abs(qa), 1e-30)
    same = all(np.array_equal(outs[0][k], outs[1][k]) for k in outs[0].dtype.names)
    print(f"h={h}: Q bitwise {np.array_equal(qa, qb)} max rel {d.max():.3g}; outputs bitwise {same}")
    if not same:
        for k in outs[0].dtype.names:
            a, b = outs[0][k], outs[1][k]
            print("   ", k, np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-300)))
    for f in fs: f.load(Q0)
    foot = int(outs[0]["n_footprint"].sum())
    steps = max(3, int(2e6 / max(foot, 1)))
    best, _ = W.time_many([(f, p, act, nb) for f in fs], steps, rounds=7)
    print(f"   foot {foot}: base {foot/best[0]/1e6:.1f} M/s ({best[0]*1e3:.2f} ms)  new {foot/best[1]/1e6:.1f} M/s ({best[1]*1e3:.2f} ms)  ({best[0]/best[1]:.2f}x)")
