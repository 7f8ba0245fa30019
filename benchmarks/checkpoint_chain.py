"""A big field's checkpoint: the whole field in the state file against a chain of deltas (deviation 117).

    python benchmarks/checkpoint_chain.py [--voxels 1e6 1e7] [--changed 0.01 0.1 0.4] [--rounds 5] [--decay]

A synthetic field of the given domain voxels (8³ blocks, every voxel a domain voxel; Q float32, with ``--decay``
float64 update times too) is checkpointed the two ways, into a temp folder on the disk the runs use: *inline*,
the field encoded into one file written atomically (temp file, fsync, rename: what a checkpoint did before), and
*delta*, :class:`taichi_cov.files.field_chain.FieldChain` writing the blocks changed since the last checkpoint
(a random share ``--changed`` of the blocks, each with new words). Printed per size and share: ms per checkpoint
(fastest and range over the rounds), the bytes written, and the host comparison that finds the changed blocks
(ms, and ns per voxel). Numbers depend on the disk (fsync) and the load: run both ways back to back.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from taichi_cov.files.checkpoint import encode_checkpoint  # noqa: E402
from taichi_cov.files.field_chain import FieldChain, block_offsets  # noqa: E402
from taichi_cov.files.results import atomic_write_bytes  # noqa: E402

BLOCK = 512


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxels", type=float, nargs="+", default=[1e6, 1e7])
    ap.add_argument("--changed", type=float, nargs="+", default=[0.01, 0.1, 0.4])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--decay", action="store_true")
    ap.add_argument("--dir", default=None, help="folder to write in (default: a temp folder under /tmp)")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'voxels':>10} {'changed':>8} {'inline ms':>16} {'inline MB':>9} {'delta ms':>16} {'delta MB':>9} "
          f"{'compare ms':>10} {'ns/voxel':>8}")
    for nv in a.voxels:
        n_blocks = max(1, int(nv) // BLOCK)
        cells = np.ones((n_blocks, BLOCK), dtype=bool)
        offsets = block_offsets(cells)
        raw = {"coords": np.zeros((n_blocks, 3), np.int32), "q": rng.random(n_blocks * BLOCK, dtype=np.float32),
               "now": 0.0}
        if a.decay:
            raw["updated"] = rng.random(n_blocks * BLOCK)
        for share in a.changed:
            with tempfile.TemporaryDirectory(dir=a.dir) as d:
                chain = FieldChain(Path(d) / "checkpoint.npz", "0" * 64, offsets, delta_from=0, full_every=10 ** 9)
                chain.write(raw)
                chain.commit()
                last, t_in, t_de, t_cmp, b_in, b_de = raw, [], [], [], 0, 0
                for r in range(a.rounds):
                    new = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in last.items()}
                    pick = rng.choice(n_blocks, max(1, int(share * n_blocks)), replace=False)
                    sel = np.repeat(np.isin(np.arange(n_blocks), pick), BLOCK)
                    new["q"][sel] += 1.0
                    if a.decay:
                        new["updated"][sel] += 1.0
                    new["now"] = float(r + 1)
                    t0 = time.perf_counter()
                    data = encode_checkpoint({"field": new}, "0" * 64)
                    atomic_write_bytes(Path(d) / "inline.npz", data)
                    t_in.append(time.perf_counter() - t0)
                    b_in = len(data)
                    t0 = time.perf_counter()
                    chain.changed_blocks(new)
                    t_cmp.append(time.perf_counter() - t0)
                    before = chain.bytes_written
                    t0 = time.perf_counter()
                    chain.write(new)
                    chain.commit()
                    t_de.append(time.perf_counter() - t0)
                    b_de = chain.bytes_written - before
                    last = new
            ms = lambda ts: f"{min(ts) * 1e3:6.1f} ({min(ts) * 1e3:.0f}-{max(ts) * 1e3:.0f})"  # noqa: E731
            print(f"{int(nv):>10} {share:>8.2f} {ms(t_in):>16} {b_in / 1e6:>9.2f} {ms(t_de):>16} {b_de / 1e6:>9.2f} "
                  f"{min(t_cmp) * 1e3:>10.2f} {min(t_cmp) / (n_blocks * BLOCK) * 1e9:>8.2f}")


if __name__ == "__main__":
    main()
