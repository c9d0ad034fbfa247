"""Seconds per full-size Cycles frame at 16/32/64 samples, with and without denoising.

Baseline: 16 samples, no denoising, measured in the same run. Usage:
    .venv/bin/python benchmarks/render_frame.py [--config configs/default.toml] [--repeat 1]
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from gen.core import geometry as geo
from gen.config import load_config, scene_from_config
from gen.render import render_cycles_frame


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    cfg = load_config(args.config)
    spec = scene_from_config(cfg)
    T_b = geo.apply_offset(spec.projector.T, [0.01, 0.0])
    render_cycles_frame(spec, dataclasses.replace(cfg.render, samples=1), T_b)  # warm-up (kernels, bpy)
    rows = []
    for denoise in (False, True):
        for samples in (16, 32, 64):
            st = dataclasses.replace(cfg.render, samples=samples, denoise=denoise)
            ts = []
            for _ in range(args.repeat):
                t = time.perf_counter()
                render_cycles_frame(spec, st, T_b)
                ts.append(time.perf_counter() - t)
            rows.append((samples, denoise, float(np.median(ts))))
    base = rows[0][2]
    print(f"{spec.camera.width}x{spec.camera.height}, {args.repeat} repeat(s), baseline = 16 samples without denoising")
    print(f"{'samples':>8} {'denoise':>8} {'s/frame':>9} {'ratio':>7}")
    for s, d, t in rows:
        print(f"{s:>8} {str(d):>8} {t:>9.2f} {t / base:>7.2f}")


if __name__ == "__main__":
    main()
