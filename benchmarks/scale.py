"""Generation on Ray: scenes/min with 1 and 2 workers and 1 and 2 threads per worker, and
worker memory over many scenes with process recycling on and off.

This machine has 2 cores: 2 workers x 1 thread and 1 worker x 2 threads use the same
CPUs, so their ratio measures Ray's per-task overhead and Cycles' threading efficiency, not
a cluster's scaling. Baseline: 1 worker x 1 thread, in the same run.
Usage: .venv/bin/python benchmarks/scale.py [--scenes 6] [--memory-scenes 50]
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from gen.config import load_config, override
from gen.dataset import generate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--memory-scenes", type=int, default=50)
    args = ap.parse_args()
    cfg = override(load_config(args.config), width=args.size, height=args.size, samples=args.samples)
    tmp = Path(tempfile.mkdtemp(prefix="procam_scale_"))
    try:
        rows = []
        for workers, threads in ((1, 1), (2, 1), (1, 2)):
            t = time.perf_counter()
            generate(cfg, tmp / f"w{workers}t{threads}", seed=0, sequences=args.scenes, executor="ray",
                     workers=workers * threads, threads=threads, progress=False)
            dt = time.perf_counter() - t
            rows.append((workers, threads, args.scenes / dt * 60))
        base = rows[0][2]
        print(f"{args.size}x{args.size}, {args.samples} samples, {args.scenes} scenes per run (Ray start-up included)")
        print(f"{'workers':>8} {'threads':>8} {'scenes/min':>11} {'ratio':>6}")
        for w, th, r in rows:
            print(f"{w:>8} {th:>8} {r:>11.1f} {r / base:>6.2f}")
        small = override(cfg, width=128, height=128, samples=4)
        mem = {}
        for name, every in (("on (every 10)", 10), ("off", 10**6)):
            man = generate(small, tmp / f"mem{every}", seed=1, sequences=args.memory_scenes, executor="ray",
                           workers=2, threads=1, recycle_every=every, progress=False)
            rss = man["ray_worker_peak_rss_mb"]
            mem[name] = (max(rss.values()), len(rss))
        print(f"worker peak RSS over {args.memory_scenes} scenes at 128x128 (2 workers):")
        for name, (mb, procs) in mem.items():
            print(f"  recycling {name:>14}: max {mb:.0f} MB per process, {procs} worker processes")
        print(f"  ratio off/on: {mem['off'][0] / mem['on (every 10)'][0]:.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
