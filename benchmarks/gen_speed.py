"""Generation speed and memory: a small paper-like dataset at full size, then memory over
many scenes.

Part 1: N scenes (default 5) of configs/paper.toml at 700x700 with the transport renderer,
side by side: the config's own bases (paper.toml: 4 samples, OIDN fast, guides as
rendered), the library's default bases (RenderSettings: 16 samples, OIDN balanced, guides
prefiltered), bases at the config's samples without denoising (the path before issue 15,
the baseline of the ratios), and one scene with the cycles renderer: s/scene, frames/min,
ratios, the 100-sequence estimate; with --ray, also the config's bases on a local Ray with 2
workers of 1 Cycles thread each over --ray-scenes (20) scenes, Ray's start-up included (one
scene's single-threaded phases overlap the other's render). The preset's own wall time is `procam gen --config configs/paper.toml`.
Part 2: 50 scenes at 128x128 in the same process: peak RSS after 5 and after 50 scenes
(memory growth is about Blender data blocks, which do not depend on the image size).
Prints an estimate for the 100-sequence preset. Usage: .venv/bin/python benchmarks/gen_speed.py [--scenes 5] [--memory-scenes 50] [--ray [--ray-scenes 20]]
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
from gen.core.spec import RenderSettings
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
    ap.add_argument("--ray", action="store_true", help="also time the config's bases on a local Ray, 2 workers x 1 thread")
    ap.add_argument("--ray-scenes", type=int, default=20, help="scenes of the Ray run (its start-up is amortized over them)")
    args = ap.parse_args()
    cfg = load_config(args.config)
    tmp = Path(tempfile.mkdtemp(prefix="procam_bench_gen_"))
    try:
        def timed(name, c, n, **kw):
            t = time.perf_counter()
            man = generate(c, tmp / name, seed=0, sequences=n, progress=False, **kw)
            return time.perf_counter() - t, man["counts"]["frames"]

        def bases(**kw):
            return dataclasses.replace(cfg, render=cfg.render.with_bases_of(dataclasses.replace(RenderSettings(), **kw)))

        def describe(r):
            b = r.bases()
            if not r.bases_denoise:
                return f"{b.samples} samples, not denoised"
            return (f"{b.samples} samples, OIDN {r.bases_denoise_quality}, guides "
                    f"{'prefiltered' if r.bases_denoise_prefilter else 'as rendered'}"
                    f"{'' if r.light_tree else ', no light tree'}")

        fidelity = bases()  # RenderSettings' own bases
        before = bases(bases_samples=0, bases_denoise=False)
        variants = [("the config's bases", cfg)]
        if fidelity.render != cfg.render:
            variants.append(("16-sample bases (the library's default)", fidelity))
        variants.append(("the path before issue 15", before))
        timed("warm-up", override(cfg, width=64, height=64, samples=1), 1)  # bpy's import and first render, untimed
        times = {}
        for k, (name, c) in enumerate(variants):
            times[name], frames = timed(f"v{k}", c, args.scenes)
        ray_t = None
        if args.ray:  # 2 Ray tasks of 1 Cycles thread each, over --ray-scenes scenes (Ray's start-up included)
            ray_t, _ = timed("ray", cfg, args.ray_scenes, executor="ray", workers=2, threads=1)
        t_cy, steps = timed("cycles", cfg, 1, renderer="cycles")
        print(f"{cfg.camera.width}x{cfg.camera.height}, {cfg.render.samples} samples, {cfg.sequence.steps} steps/sequence, "
              f"CPU, {args.scenes} scenes per variant (seed 0)")
        t_base = times["the path before issue 15"]
        for (name, c) in variants:
            t = times[name]
            print(f"transport, {name} ({describe(c.render)}): {t:.1f} s -> {t / args.scenes:.2f} s/scene, "
                  f"{frames / t * 60:.1f} frames/min; ratio to the path before issue 15 {t / t_base:.2f}x; "
                  f"estimate for {cfg.dataset.sequences} sequences {cfg.dataset.sequences * t / args.scenes / 60:.1f} min")
        if ray_t is not None:
            print(f"transport, the config's bases on Ray, 2 workers x 1 thread: {args.ray_scenes} scenes in {ray_t:.1f} s "
                  f"(Ray's start-up included) -> {ray_t / args.ray_scenes:.2f} s/scene; estimate for "
                  f"{cfg.dataset.sequences} sequences {cfg.dataset.sequences * ray_t / args.ray_scenes / 60:.1f} min")
        t_tr = times["the config's bases"]
        fpm_tr, fpm_cy = frames / t_tr * 60, steps / t_cy * 60
        print(f"cycles (baseline): 1 scene in {t_cy:.1f} s -> {fpm_cy:.1f} frames/min")
        print(f"ratio transport (the config's bases)/cycles frames per minute: {fpm_tr / fpm_cy:.2f}x")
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
