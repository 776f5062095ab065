"""Scene-flow estimator: accuracy and seconds per pair of every preset on sapien_tiny.

    python benchmarks/bench_flow.py [--split train] [--max-objects 8] [--presets default,rigid]

Prints one row per preset (and the zero flow): EPE3D, AccS %, AccR %, Outlier % (official
definitions, threshold 0.01) pooled over the forward pairs [[0,1],[1,2],[2,3]] of each object,
and seconds per pair. Run it alone on the machine for honest timings (2 cores).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ogc_ref import flow
from ogc_ref.data import open_dataset
from ogc_ref.metrics import eval_flow


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="sapien_tiny")
    ap.add_argument("--split", default="train")
    ap.add_argument("--max-objects", type=int, default=8)
    ap.add_argument("--presets", default=",".join(flow.PRESETS))
    args = ap.parse_args(argv)
    ds = open_dataset(args.data)
    seq = ds.pairs(args.split, view_sel=[[0, 1], [1, 2], [2, 3]], max_objects=args.max_objects)
    pairs = [seq[i] for i in range(len(seq))]
    gt = np.concatenate([p["flow1"] for p in pairs])[None]
    rows = [("zero", eval_flow(gt, np.zeros_like(gt)), 0.0)]
    for name in args.presets.split(","):
        t0 = time.perf_counter()
        est = np.concatenate([flow.estimate(p["pc1"], p["pc2"], preset=name) for p in pairs])[None]
        rows.append((name, eval_flow(gt, est), (time.perf_counter() - t0) / len(pairs)))
    print(f"{len(pairs)} pairs of {args.data}/{args.split}")
    print(f"| {'preset':14s} | EPE3D  | AccS % | AccR % | Outl % | s/pair |")
    print(f"|{'-' * 16}|--------|--------|--------|--------|--------|")
    for name, m, s in rows:
        print(f"| {name:14s} | {m['EPE3D']:.4f} | {100 * m['AccS']:6.1f} | {100 * m['AccR']:6.1f} "
              f"| {100 * m['Outlier']:6.1f} | {s:6.2f} |")


if __name__ == "__main__":
    main()
