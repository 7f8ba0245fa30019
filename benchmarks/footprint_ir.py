"""Vectorisation report of the footprint kernel (issue 35): compiles the step kernel once with Taichi's optimised
LLVM IR dump on (in a temporary folder; the offline cache off, so it really compiles) and prints, for every loop
block that holds a square root, its vector width, its f32 square roots and divisions and its IR instructions per
voxel. With ``--asm`` it also compiles that IR with the system's ``llc -O3 -mcpu=native`` and counts the machine
instructions of the vectorised loop (an approximation: another LLVM than Taichi's own JIT).

    python benchmarks/footprint_ir.py [spacing] [--asm]
"""
import glob, os, re, subprocess, sys, tempfile
import numpy as np
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
asm = "--asm" in sys.argv
args = [a for a in sys.argv[1:] if a != "--asm"]
h = float(args[0]) if args else 1.0
from taichi_cov.step.arch import init_taichi
import taichi as ti
init_taichi("cpu", None)
cfg = ti.lang.impl.current_cfg()
cfg.offline_cache = False
cfg.print_kernel_llvm_ir_optimized = True
from taichi_cov import load_scenario
from geometry.domains import Hemisphere
import _workload as W
from taichi_cov.kernels import footprint as fp
sc = load_scenario("hemisphere-10")
p = W.params_from_specs(sc.agents); n = len(p); act = np.ones(n, bool); nb = W.neighbours(p, act)
grid = Hemisphere(radius=40.0).make_grid(h)
out = tempfile.mkdtemp()
here = os.getcwd()
os.chdir(out)  # Taichi writes its IR dumps into the working directory
try:
    f = fp.CoverageField(grid, sc.c_star, n, max_range=10.0, dtype="f32")
    f.load(np.where(grid.mask, 0.5 * sc.c_star, 0.0))
    f.footprint_step(p, act, nb, 0.0)
finally:
    os.chdir(here)
ll = next(x for x in sorted(glob.glob(os.path.join(out, "*.ll"))) if "define void @_step_" in open(x).read())
blocks, name = {}, None
for line in open(ll):
    m = re.match(r"^([A-Za-z_.0-9]+):", line)
    if m:
        name = m.group(1); blocks[name] = []
    elif name and line.startswith("  "):
        blocks[name].append(line)
print(f"step kernel IR: {ll}")
for b, body in blocks.items():
    text = "".join(body)
    if "llvm.sqrt" not in text:
        continue
    widths = sorted({int(w) for w in re.findall(r"<(\d+) x float>", text)} or {1})
    vw = max(widths)
    sq = len(re.findall(r"call [^(]*@llvm\.sqrt\.", text))
    dv = len(re.findall(r"= fdiv ", text))
    print(f"  {b:32s} width {vw:2d}  sqrt {sq:2d}  fdiv {dv:2d}  IR instructions {len(body):4d}"
          + (f"  ({len(body) / (vw * max(1, sq // 3)):.1f} a voxel: 3 sqrt, 3 div each)" if vw > 1 else ""))
if asm:
    s = ll[:-3] + ".s"
    subprocess.run(["llc", "-O3", "-mcpu=native", ll, "-o", s], check=True)
    lines = open(s).read().split("\n")
    start = next(i for i, l in enumerate(lines) if l.endswith("# %vector.body"))
    stop = next(i for i in range(start + 1, len(lines)) if lines[i].startswith((".LBB", "# %bb")))
    ins = [l.split()[0] for l in lines[start + 1:stop] if l.strip() and not l.strip().startswith(("#", "."))]
    vs = sum(x in ("vsqrtps", "vdivps") for x in ins)
    print(f"  vector.body in llc's x86 code: {len(ins)} instructions, {vs} vsqrtps/vdivps, "
          f"{len(ins) / (8 * max(1, vs // 6)):.1f} a voxel")
