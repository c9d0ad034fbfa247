"""Averaged captures: gen.core.camera_pipeline.capture against its definition, side by side.

A look of ``--frames`` N camera frames (EvalConfig.captures) at the closed loop's size (700x700
by default) through the pseudo-real proxy's camera (every stage on: metering, white balance,
vignetting, blur, shot and read noise, JPEG 65). The baseline is the definition, N calls of
``apply`` averaged (what capture did before it computed the optics and the noise's std once);
the two run interleaved in one process, so the machine's noise falls on both alike, and their
outputs are checked equal bit for bit. Prints ms per look for each and their ratio.

Usage: .venv/bin/python benchmarks/camera_capture.py [--frames 8] [--size 700] [--repeats 15]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from gen.core.camera_pipeline import CameraPipeline, apply, capture


def by_definition(x, cam, rng, frames):
    """The rounded mean of ``frames`` calls of apply (uint8 (H, W, 3))."""
    acc = np.zeros(x.shape, np.float32)
    for _ in range(frames):
        acc += apply(x, cam, rng)
    return np.clip(np.rint(acc * np.float32(1.0 / frames)), 0, 255).astype(np.uint8)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8, help="frames per look (EvalConfig.captures)")
    ap.add_argument("--size", type=int, default=700, help="frame side (px)")
    ap.add_argument("--repeats", type=int, default=15, help="looks timed per variant")
    args = ap.parse_args(argv)
    for name in ("frames", "size", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name}: must be >= 1, got {getattr(args, name)}")
    scene = np.random.default_rng(0).random((args.size, args.size, 3), dtype=np.float32) * 0.6
    cam = CameraPipeline(exposure_ev=0.4, white_balance=(1.1, 1.0, 0.9), vignetting=0.4, blur_px=0.9,
                         shot_noise=0.008, read_noise=0.01, jpeg_quality=65, meter_gain=1.3)
    assert np.array_equal(capture(scene, cam, np.random.default_rng(1), args.frames),
                          by_definition(scene, cam, np.random.default_rng(1), args.frames))
    t = {"definition": [], "capture": []}
    for i in range(args.repeats):
        for name, fn in (("definition", by_definition), ("capture", capture)):
            t0 = time.perf_counter()
            fn(scene, cam, np.random.default_rng(100 + i), args.frames)
            t[name].append(time.perf_counter() - t0)
    ms = {k: 1e3 * float(np.median(v)) for k, v in t.items()}
    print(f"{args.frames} frames a look at {args.size}x{args.size}, median of {args.repeats} looks each, interleaved; "
          "outputs equal bit for bit")
    print(f"  by definition ({args.frames} x apply): {ms['definition']:.1f} ms a look")
    print(f"  capture (optics and noise std once):  {ms['capture']:.1f} ms a look")
    print(f"  ratio definition / capture: {ms['definition'] / ms['capture']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
