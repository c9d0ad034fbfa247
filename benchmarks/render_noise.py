"""How much of the detector's tag-depth error is the renderer's own noise, baked into the bases.

A trial's transport bases are rendered once and every frame of the trial is composited from
them, so their Monte Carlo noise is the same in every frame: to the detector it is a bias of
the scene, which averaging frames cannot remove and which no real camera has
(docs/design.md, "The closed loop's error budget", term 2). Per scene of --config (trial
seed --seed, as eval draws them), the ambient frame (projector black) is rendered from
bases of --low samples with --seeds different Cycles seeds (nothing else changes), and once
from bases of --high samples; find_tag (eval's detector) finds the tag and IPPE gives its
depth error δz along the camera ray and the term δz·b/Z it leaves in the final error.

Prints per scene δz for every variant; then per variant the median |δz|, the median term and
the seconds per scene; the spread of δz over the low-sample seeds (standard deviation, median
over the scenes); and the ratios high / low (first seed) of the median |δz| and of the time.

Usage: .venv/bin/python benchmarks/render_noise.py [--config configs/heldout_rig.toml]
    [--seed 8] [--trials 6] [--low 16] [--seeds 3] [--high 128]
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def depth_errors(cfg, seed: int, i: int, cycles_seed_offset: int) -> tuple[float, float, float]:
    """(δz m, b/Z, seconds) of trial scene ``i``: bases rendered with ``cfg.render`` and the
    scene's Cycles seed moved by ``cycles_seed_offset``, the ambient frame through the scene's
    camera (sensor noise from a fixed stream), the tag found as eval finds it."""
    from eval.closed_loop import trial_rng
    from eval.rig import SimRig
    from gen.core.detect import find_tag, tag_depth_error
    from gen.randomize import sample_config
    from gen.render import FrameRenderer, lock_exposure

    t0 = time.perf_counter()
    spec, pipe, _ = sample_config(cfg, trial_rng(seed, i))
    spec = dataclasses.replace(spec, seed=spec.seed + 7919 * cycles_seed_offset)
    fr = FrameRenderer(spec, cfg.render, "transport")
    pipe = lock_exposure(cfg, fr, pipe)
    black = np.zeros((spec.projector.height, spec.projector.width, 3), np.float32)
    amb = SimRig(spec, fr, pipe, np.random.default_rng(i)).project_capture(black)
    c = find_tag(amb, spec.tag.family, spec.tag.tag_id)
    if c is None:
        return float("nan"), float("nan"), time.perf_counter() - t0
    dz, b_over_z = tag_depth_error(c, spec)
    return dz, b_over_z, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="configs/heldout_rig.toml")
    ap.add_argument("--seed", type=int, default=8, help="trial seed (eval's streams; 100 is the reported one)")
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--low", type=int, default=16, help="samples of the low-sample bases")
    ap.add_argument("--seeds", type=int, default=3, help="Cycles seeds of the low-sample bases")
    ap.add_argument("--high", type=int, default=128, help="samples of the reference bases")
    a = ap.parse_args()
    for name in ("trials", "low", "seeds", "high"):
        if getattr(a, name) <= 0:
            ap.error(f"--{name}: must be > 0, got {getattr(a, name)}")
    from tqdm import tqdm

    from gen.config import load_config, override

    base = load_config(a.config)
    variants = [(f"{a.low} spp, Cycles seed +{k}", override(base, bases_samples=a.low), k) for k in range(a.seeds)]
    variants.append((f"{a.high} spp", override(base, bases_samples=a.high), 0))
    dz = np.full((a.trials, len(variants)), np.nan)
    boz = np.full_like(dz, np.nan)
    secs = np.zeros_like(dz)
    for i in tqdm(range(a.trials), desc="scenes", unit="scene"):
        for j, (_, cfg, k) in enumerate(variants):
            dz[i, j], boz[i, j], secs[i, j] = depth_errors(cfg, a.seed, i, k)
        tqdm.write(f"scene {i}: δz mm " + " | ".join(f"{v[0]} {dz[i, j] * 1e3:+.2f}" for j, v in enumerate(variants)))
    print(f"\n[{a.config}] {a.trials} scenes of trial seed {a.seed}, {base.camera.width}x{base.camera.height}")
    for j, (label, _, _) in enumerate(variants):
        print(f"  {label}: median |δz| {np.nanmedian(np.abs(dz[:, j])) * 1e3:.2f} mm, its term δz·b/Z "
              f"{np.nanmedian(np.abs(dz[:, j] * boz[:, j])) * 1e3:.3f} mm; {secs[:, j].mean():.1f} s/scene")
    if a.seeds > 1:
        sd = np.nanstd(dz[:, :a.seeds], axis=1)
        print(f"  δz over the {a.seeds} Cycles seeds at {a.low} spp: standard deviation {np.nanmedian(sd) * 1e3:.2f} mm "
              f"(median over scenes), max {np.nanmax(sd) * 1e3:.2f} mm")
    lo, hi = np.nanmedian(np.abs(dz[:, 0])), np.nanmedian(np.abs(dz[:, -1]))
    print(f"  ratio {a.high} / {a.low} spp: median |δz| {hi / max(lo, 1e-12):.2f}x ({hi * 1e3:.2f} vs {lo * 1e3:.2f} mm); "
          f"time {secs[:, -1].mean() / max(secs[:, 0].mean(), 1e-9):.2f}x")
    print(f"  tags missed: {int(np.isnan(dz).sum())} of {dz.size} frames")


if __name__ == "__main__":
    main()
