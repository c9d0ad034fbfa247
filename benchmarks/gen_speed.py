"""Generation speed and memory: a small paper-like dataset at full size, then memory over
many scenes.

Part 1: N scenes (default 5) of configs/paper.toml at 700x700 with the transport renderer,
side by side: the default bases (RenderSettings: 16 samples, OIDN balanced, guides
prefiltered), the fast bases (4 samples, OIDN fast, guides as rendered), bases at the
config's samples without denoising (the path before issue 15), and one scene with the
cycles renderer as the baseline: s/scene, frames/min, ratios, the 100-sequence estimate.
Part 2: 50 scenes at 128x128 in the same process: peak RSS after 5 and after 50 scenes
(memory growth is about Blender data blocks, which do not depend on the image size).
Prints an estimate for the 100-sequence preset. Usage: .venv/bin/python benchmarks/gen_speed.py
"""
from __future__ import annotations

import argparse
import dataclasses
import resource
import shutil
import tempfile
import time
from pathlib import Path

from gen.config import load_config, override
from gen.dataset import generate


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--memory-scenes", type=int, default=50)
    args = ap.parse_args()
    cfg = load_config(args.config)
    tmp = Path(tempfile.mkdtemp(prefix="procam_bench_gen_"))
    try:
        def timed(name, c, n, **kw):
            t = time.perf_counter()
            man = generate(c, tmp / name, seed=0, sequences=n, progress=False, **kw)
            return time.perf_counter() - t, man["counts"]["frames"]

        def bases(**kw):
            return dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, **kw))

        variants = [
            ("default", cfg),
            ("fast bases (4 samples, OIDN fast, guides not prefiltered)",
             bases(bases_samples=4, bases_denoise_quality="fast", bases_denoise_prefilter=False)),
            (f"bases at {cfg.render.samples} samples, not denoised (the path before issue 15)",
             bases(bases_samples=0, bases_denoise=False)),
        ]
        times = {}
        for k, (name, c) in enumerate(variants):
            times[name], frames = timed(f"v{k}", c, args.scenes)
        t_cy, steps = timed("cycles", cfg, 1, renderer="cycles")
        b = cfg.render.bases()
        print(f"{cfg.camera.width}x{cfg.camera.height}, {cfg.render.samples} samples, {cfg.sequence.steps} steps/sequence, "
              f"CPU; default bases: {b.samples} samples, OIDN {cfg.render.bases_denoise_quality}, guides "
              f"{'prefiltered' if cfg.render.bases_denoise_prefilter else 'as rendered'}")
        t_tr = times["default"]
        for name, t in times.items():
            print(f"transport, {name}: {args.scenes} scenes in {t:.1f} s -> {t / args.scenes:.2f} s/scene, "
                  f"{frames / t * 60:.1f} frames/min; ratio to default {t / t_tr:.2f}x; estimate for "
                  f"{cfg.dataset.sequences} sequences {cfg.dataset.sequences * t / args.scenes / 60:.1f} min")
        fpm_tr, fpm_cy = frames / t_tr * 60, steps / t_cy * 60
        print(f"cycles (baseline): 1 scene in {t_cy:.1f} s -> {fpm_cy:.1f} frames/min")
        print(f"ratio transport/cycles frames per minute: {fpm_tr / fpm_cy:.2f}x")
        print(f"peak RSS after the full-size runs: {rss_mb():.0f} MB")

        small = override(cfg, width=128, height=128, samples=4)
        rss = {}
        for n in (5, args.memory_scenes):
            generate(small, tmp / f"mem{n}", seed=1, sequences=n, progress=False)
            rss[n] = current_rss_mb()
        print(f"RSS at 128x128: after 5 scenes {rss[5]:.0f} MB, after 5 + {args.memory_scenes} scenes "
              f"{rss[args.memory_scenes]:.0f} MB (ratio {rss[args.memory_scenes] / rss[5]:.2f})")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
