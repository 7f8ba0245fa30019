"""Cost and memory of the geodesic distance g from O (issue 23), and the method's accuracy.

Part 1 (``--sizes``): the ``building`` scenario's boxes on grids of about 1e6 and 1e7 voxels; for each,
in a fresh subprocess, the seconds of :func:`geometry.geodesic.geodesic_field` (reachability, fast
marching, parent tree, clearance) and the process's peak RSS above what it held before (the grid's mask
included in the base). Part 2 (``--accuracy``): one convex room (exact answer: the straight distance)
and the TARDIS boxes (reference: fast marching on a 4x finer grid), g's relative error and time for
scikit-fmm order 1, order 2 and SciPy's Dijkstra on the 26-neighbour graph.
``python benchmarks/geodesic.py [--sizes 1e6 1e7] [--accuracy] [--json FILE]``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np


def _one(n_voxels: float) -> dict:
    import resource

    from geometry.boxes import BoxUnion
    from geometry.geodesic import geodesic_field
    from taichi_cov.scenario import load_scenario

    sc = load_scenario("building")
    dom = BoxUnion.from_rows(sc.domain.boxes)
    lo, hi = dom.bounds
    h = float((np.prod(hi - lo) / n_voxels) ** (1 / 3))
    grid = dom.make_grid(h)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    f = geodesic_field(grid)
    sec = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"spacing": h, "box_voxels": int(np.prod(grid.shape)), "domain_voxels": grid.n_domain,
            "seconds": sec, "peak_mib_above_base": (peak - base) / 1024, "bytes_per_box_voxel":
            (peak - base) * 1024 / np.prod(grid.shape), "R_D": f.R_D}


def _accuracy() -> list[dict]:
    import skfmm
    from scipy import ndimage, sparse
    from scipy.sparse import csgraph

    from geometry.boxes import BoxUnion
    from geometry.geodesic import geodesic_field

    rows = []
    cases = {"convex room 12x12x4 m": [[-6, -6, 0, 6, 6, 4]],
             "TARDIS boxes": [[-3, -3, 0, 4, 4, 3], [4, 2.5, 0, 4.5, 4, 3], [4.5, -3, 0, 9, 4, 3]]}
    for name, boxes in cases.items():
        b = BoxUnion.from_rows(boxes)
        grid = b.make_grid(0.25)
        c = grid.centres()[grid.mask]
        if len(boxes) == 1:
            ref = np.linalg.norm(c, axis=1)
        else:
            fine = geodesic_field(b.make_grid(0.0625))
            ref = fine(c)
        far = ref > 1.0
        for method in ("fmm order 1", "fmm order 2", "dijkstra 26"):
            t = time.perf_counter()
            if method.startswith("fmm"):
                g = geodesic_field(grid, order=int(method[-1])).voxel_g
            else:
                g = _dijkstra26(grid, sparse, csgraph, ndimage)
            sec = time.perf_counter() - t
            rel = (g[far] - ref[far]) / ref[far]
            rows.append({"case": name, "method": method, "seconds": sec, "max_rel_error": float(np.abs(rel).max()),
                         "mean_rel_error": float(rel.mean()), "voxels": int(grid.n_domain)})
    return rows


def _dijkstra26(grid, sparse, csgraph, ndimage) -> np.ndarray:
    """g by Dijkstra on the 26-neighbour graph of the domain voxels, from the voxels next to O."""
    from geometry.geodesic import _seeds

    mask = grid.mask
    order = grid.domain_order()
    h = grid.spacing
    rows, cols, w = [], [], []
    for o in np.array([(a, b_, c) for a in (-1, 0, 1) for b_ in (-1, 0, 1) for c in (-1, 0, 1) if (a, b_, c) > (0, 0, 0)]):
        src = tuple(slice(max(0, -o[d]), mask.shape[d] - max(0, o[d])) for d in range(3))
        dst = tuple(slice(max(0, o[d]), mask.shape[d] - max(0, -o[d])) for d in range(3))
        both = mask[src] & mask[dst]
        rows.append(order[src][both])
        cols.append(order[dst][both])
        w.append(np.full(int(both.sum()), float(np.linalg.norm(o * h))))
    n = grid.n_domain
    G = sparse.coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    seeds = order.ravel()[_seeds(grid)]
    c = grid.centres()[mask]
    d = csgraph.dijkstra(G, directed=False, indices=seeds, min_only=True)
    # the seeds start at their straight distance from O: add it by a virtual source
    start = np.linalg.norm(c[seeds], axis=1)
    best = np.full(n, np.inf)
    for s, s0 in zip(seeds, start):
        best = np.minimum(best, csgraph.dijkstra(G, directed=False, indices=int(s)) + s0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="*", default=[1e6, 1e7])
    ap.add_argument("--accuracy", action="store_true")
    ap.add_argument("--json", default=None)
    ap.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one is not None:
        print(json.dumps(_one(a.one)))
        return
    out = {"sizes": [], "accuracy": []}
    for n in a.sizes:
        res = subprocess.run([sys.executable, __file__, "--one", str(n)], capture_output=True, text=True, check=True)
        row = json.loads(res.stdout.strip().splitlines()[-1])
        out["sizes"].append(row)
        print(f"{row['domain_voxels']:.3g} domain voxels ({row['box_voxels']:.3g} in the box, h = {row['spacing']:.3g} m): "
              f"{row['seconds']:.2f} s, peak +{row['peak_mib_above_base']:.0f} MiB "
              f"({row['bytes_per_box_voxel']:.0f} B per box voxel)")
    if a.accuracy:
        for r in _accuracy():
            out["accuracy"].append(r)
            print(f"{r['case']:24s} {r['method']:12s} {r['voxels']} voxels {r['seconds']:.3f} s  "
                  f"max |rel err| {100 * r['max_rel_error']:.2f} %  mean {100 * r['mean_rel_error']:+.2f} %")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
