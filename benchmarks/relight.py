"""Render once, relight many: full Cycles per frame vs one bases render + composites.

One 700x700 scene (configs/default.toml), a 10-step sequence (offsets 0.01 m -> 0 along
camera x). Prints s/frame for each renderer, their ratio, ms per composite, the
amortised ratio for a 30-step closed loop, and PSNR of transport against full renders at
32 and 128 samples. Usage: .venv/bin/python benchmarks/relight.py [--steps 10]
"""
from __future__ import annotations

import os
import sys

# benchmarks/gen.py is named like the `gen` package: keep this folder off the import path
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

import argparse
import dataclasses
import time

import numpy as np

from gen import geometry as geo
from gen.camera_pipeline import CameraPipeline, apply
from gen.config import load_config, scene_from_config
from gen.render import FrameRenderer


def psnr_u8(a, b):
    return 10 * np.log10(255.0 ** 2 / np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--steps", type=int, default=10)
    args = ap.parse_args()
    cfg = load_config(args.config)
    spec = scene_from_config(cfg)
    st32 = dataclasses.replace(cfg.render, samples=32)
    offsets = [[0.01 * (1 - k / (args.steps - 1)), 0.0] for k in range(args.steps)]
    Ts = [geo.apply_offset(spec.projector.T, o) for o in offsets]
    FrameRenderer(dataclasses.replace(spec, camera=dataclasses.replace(spec.camera)), dataclasses.replace(st32, samples=1), "cycles").frame(Ts[0])  # warm-up

    t = time.perf_counter()
    cy = FrameRenderer(spec, st32, "cycles")
    cyc_frames = [apply(cy.frame(T), CameraPipeline(), None) for T in Ts]
    t_cycles = (time.perf_counter() - t) / args.steps

    t = time.perf_counter()
    tr = FrameRenderer(spec, st32, "transport")
    t_bases = time.perf_counter()
    tr.compositor  # the one render
    t_bases = time.perf_counter() - t_bases
    comp_times = []
    tr_frames = []
    for T in Ts:
        em = tr.emission(T)
        c0 = time.perf_counter()
        lin = tr.compositor.composite(em)
        comp_times.append(time.perf_counter() - c0)
        tr_frames.append(apply(lin, CameraPipeline(), None))
    t_transport = (time.perf_counter() - t) / args.steps
    pattern_ms = []
    for T in Ts:
        c0 = time.perf_counter()
        tr.emission(T)
        pattern_ms.append((time.perf_counter() - c0) * 1e3)

    t128 = time.perf_counter()
    ref128 = apply(FrameRenderer(spec, dataclasses.replace(st32, samples=128), "cycles").frame(Ts[0]), CameraPipeline(), None)
    t128 = time.perf_counter() - t128
    per_frame_30 = (t_bases + 30 * (t_transport - t_bases / args.steps)) / 30
    print(f"scene {spec.camera.width}x{spec.camera.height}, {args.steps}-step sequence, 32 samples, CPU")
    print(f"cycles:    {t_cycles:8.3f} s/frame (a full render per step)")
    print(f"transport: {t_transport:8.3f} s/frame (bases render {t_bases:.2f} s, amortised over {args.steps})")
    print(f"ratio cycles/transport, {args.steps} steps: {t_cycles / t_transport:.1f}x")
    print(f"ratio cycles/transport, 30 steps (closed loop, estimated from the same figures): {t_cycles / per_frame_30:.1f}x")
    print(f"composite: median {np.median(comp_times) * 1e3:.2f} ms, max {np.max(comp_times) * 1e3:.2f} ms; "
          f"pattern raster+response: median {np.median(pattern_ms):.2f} ms")
    print(f"PSNR transport vs cycles, 32 samples, same seed, step 0: {psnr_u8(tr_frames[0], cyc_frames[0]):.1f} dB "
          f"(mean over steps {np.mean([psnr_u8(a, b) for a, b in zip(tr_frames, cyc_frames)]):.1f} dB)")
    print(f"PSNR transport(32) vs cycles at 128 samples: {psnr_u8(tr_frames[0], ref128):.1f} dB; "
          f"cycles(32) vs cycles(128): {psnr_u8(cyc_frames[0], ref128):.1f} dB  (128-sample render {t128:.1f} s)")


if __name__ == "__main__":
    main()
