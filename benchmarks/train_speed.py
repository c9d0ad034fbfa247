"""Training throughput on this machine: model images/s and the data pipeline's frames/s.

For each backbone and input size, side by side in one run:
- model: forward + backward + AdamW step on random tensors (batch 32, the recipe's), images/s, in
  NCHW and in channels-last (NHWC, what train.loop uses by default: TrainConfig.channels_last),
  with their ratio (the loop's own comparison, beside the loader's workers, is
  benchmarks/train_layout.py);
- loader: the on-the-fly pipeline (composite + camera pipeline + ROI/resize + augment)
  through a DataLoader with the given workers, frames/s, at steady state: over 4 scenes,
  timed after every worker has read them (a scene's first read is the cache section's).
The ratio loader/model must be >= 2 (the pipeline feeds twice what the model eats).
Input ``tagplane`` times TagPlaneNet on 6 channels and the tag-plane items (frame and
ambient frame, the recipe's camera re-draw, rectified, augmented); its loader is timed three
ways: the recipe's mix of views, fine views only and coarse views only (a coarse item's
window is 6 tag sides wide). Input ``tagplane-centroid`` (the default recipe) times the
centroid head on 7 channels (frame, ambient, added light) with its footprint loss, and items
with the added light and the true footprints; with both cases in one run the ratio of their
step times is printed. Both sides share the machine's cores in training, so the step time is
about the sum of the two costs, not the slower one.
Scene cache (tag-plane cases): the time and memory of reading one stored scene, and how many
reads the recipe's run (TrainConfig's epochs x frames_per_epoch over the dataset's training
scenes, items dealt to the workers batch by batch as the DataLoader does) costs with each
worker keeping at most 64 scenes (the cache before 12-18) against TrainConfig.scene_cache_mb.
Usage: .venv/bin/python benchmarks/train_speed.py --data DATASET [--workers 2] [--seconds 20]
"""
from __future__ import annotations

import argparse
import time

import torch
from torch.utils.data import DataLoader

from train.data import InputTransform, OnTheFlyDataset
from train.model import OffsetRegressor, TagPlaneNet
from train.tagplane import TagPlaneInput


def model_rate(backbone, size, seconds, batch=32, mode="roi", channels_last=False):
    tp, centroid = mode.startswith("tagplane"), mode == "tagplane-centroid"
    channels = TagPlaneInput(size, added_light=centroid).channels if tp else 3
    m = TagPlaneNet(backbone, channels, "centroid" if centroid else "pooled") if tp else OffsetRegressor(backbone, 2)
    x, y = torch.rand(batch, channels, size, size), torch.rand(batch, 2)
    if channels_last:  # as train.loop trains on CUDA
        m, x = m.to(memory_format=torch.channels_last), x.contiguous(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(m.parameters(), 1e-3)
    masks = torch.rand(batch, 2, size, size)
    n, t0 = 0, None
    while True:
        if centroid:
            o, logits = m(x, with_maps=True)
            loss = torch.nn.functional.smooth_l1_loss(o[:, :2], y) + \
                torch.nn.functional.binary_cross_entropy_with_logits(logits, masks)
        else:
            loss = torch.nn.functional.smooth_l1_loss(m(x)[:, :2], y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if t0 is None:
            t0 = time.perf_counter()  # first step is warm-up
            continue
        n += batch
        if time.perf_counter() - t0 > seconds:
            return n / (time.perf_counter() - t0)


def loader_rate(data, mode, size, workers, seconds, batch=8, coarse_fraction=None):
    from train.config import TrainConfig
    from train.data import train_val_scenes

    rc = TrainConfig()  # the recipe's defaults
    scenes = train_val_scenes(data, rc.val_fraction)[0][:STEADY_SCENES]
    if mode.startswith("tagplane"):
        from train.tagplane import CameraRedraw, TagPlaneDataset

        cf = rc.tp_coarse_fraction if coarse_fraction is None else coarse_fraction
        centroid = mode == "tagplane-centroid"
        ds = TagPlaneDataset(data, scenes, 100000, 0,
                             TagPlaneInput(size, rc.tp_span, rc.tp_coarse_span, added_light=centroid), cf,
                             rc.tp_corner_noise_px, camera=CameraRedraw.from_config(rc), masks=centroid)
    else:
        tf = InputTransform(mode, full_size=size, roi_size=size, corners="label", jitter_px=0.5)
        ds = OnTheFlyDataset(data, "train", 100000, 0, tf, 1000.0, True, scenes=scenes)
    dl = DataLoader(ds, batch_size=batch, num_workers=workers)
    warm = 3 * max(1, workers)  # batches before timing: each worker has read its scenes (P(missed one) ~ 1 %)
    n, t0, k = 0, None, 0
    for x, *_ in dl:
        k += 1
        if k <= warm:
            continue
        if t0 is None:
            t0 = time.perf_counter()
            continue
        n += len(x)
        if time.perf_counter() - t0 > seconds:
            break
    return n / (time.perf_counter() - t0)


#: Scenes the loader's steady-state rate draws from (each worker reads them before timing).
STEADY_SCENES = 4
#: What each worker kept before TrainConfig.scene_cache_mb (12-18): 64 scenes, oldest out first.
OLD_CACHE_SCENES = 64


def scene_reads(data, workers, budget, scene_nbytes) -> tuple[int, int]:
    """(reads, scenes): stored-scene reads over the recipe's run, each worker's cache the
    training's own (train.data.SceneCache) with ``budget`` bytes and scenes of ``scene_nbytes``,
    items dealt to workers batch by batch in the persistent loader's order
    (train.tagplane.EpochSampler); drawn, not rendered or read."""
    import types

    import numpy as np

    from train.config import TrainConfig
    from train.data import SceneCache, train_val_scenes
    from train.tagplane import EpochSampler, TagPlaneDataset

    rc = TrainConfig()
    ds = TagPlaneDataset(data, train_val_scenes(data, rc.val_fraction)[0], rc.frames_per_epoch, rc.seed,
                         TagPlaneInput(rc.tp_size))
    caches = [SceneCache(budget) for _ in range(max(1, workers))]
    scene = types.SimpleNamespace(nbytes=scene_nbytes)  # stands for a read scene: only its size matters
    sampler = EpochSampler(ds.n, rc.seed)
    for epoch in range(rc.epochs):
        sampler.set_epoch(epoch)
        order = list(sampler)
        for b in range(len(order) // rc.batch_size):
            cache = caches[b % len(caches)]
            for g in order[b * rc.batch_size:(b + 1) * rc.batch_size]:
                e, i = divmod(g, ds.n)
                cache.get(ds.draw_scene(np.random.default_rng([rc.seed, e, i])), lambda: scene)
    return sum(c.reads for c in caches), len(ds.scene_ids)


def cache_report(data, workers):
    """The scene cache's figures (module docstring)."""
    from train.config import TrainConfig
    from train.data import train_val_scenes
    from gen.core.transport import load_compositor

    rc = TrainConfig()
    sids = train_val_scenes(data, rc.val_fraction)[0][:2]
    t0 = time.perf_counter()
    comps = [load_compositor(f"{data}/scenes/{s}") for s in sids]
    load_s = (time.perf_counter() - t0) / len(sids)
    nbytes = max(c.nbytes for c in comps)
    mib = nbytes / 2**20
    new_cap = max(1, int(rc.scene_cache_mb // mib))
    steps = rc.epochs * (rc.frames_per_epoch // rc.batch_size)
    print(f"scene cache: a scene reads in {load_s:.2f} s and holds {mib:.1f} MiB; recipe run of {steps} steps, "
          f"{workers} workers")
    rows = []
    for name, budget in ((f"{OLD_CACHE_SCENES} scenes a worker (before)", OLD_CACHE_SCENES * nbytes),
                         (f"scene_cache_mb {rc.scene_cache_mb} = {new_cap} scenes a worker", rc.scene_cache_mb * 2**20)):
        reads, n = scene_reads(data, workers, budget, nbytes)
        rows.append(reads)
        print(f"  {name:>40}: {reads:5d} reads of {n} training scenes, {reads * load_s / 60:5.1f} min of reading "
              f"({reads * load_s / steps:.2f} s a step, workers' time)")
    print(f"  reads ratio (now / before): {rows[1] / max(1, rows[0]):.3f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=20)
    ap.add_argument("--cases", default="resnet18:tagplane:160,resnet18:tagplane-centroid:160,resnet18:roi:128,resnet18:roi:224,resnet50:roi:128,"
                                       "resnet50:full:448")
    args = ap.parse_args()
    print(f"CPU, torch threads {torch.get_num_threads()}, loader workers {args.workers}, model batch 32, loader batch 8")
    print(f"{'backbone':>9} {'input':>17} {'size':>5} {'model img/s':>12} {'(NHWC)':>8} {'NHWC/NCHW':>10} "
          f"{'loader fr/s':>12} {'loader/model':>13}")
    steps = {}
    for case in args.cases.split(","):
        bb, mode, size = case.split(":")
        size = int(size)
        mr = model_rate(bb, size, args.seconds, mode=mode)
        mr1 = model_rate(bb, size, args.seconds, mode=mode, channels_last=True)
        lr = loader_rate(args.data, mode, size, args.workers, args.seconds)
        print(f"{bb:>9} {mode:>17} {size:>5} {mr:>12.1f} {mr1:>8.1f} {mr1 / mr:>10.2f} {lr:>12.1f} {lr / mr:>13.2f}",
              flush=True)
        if mode.startswith("tagplane"):
            for name, cf in (("fine", 0.0), ("coarse", 1.0)):
                r = loader_rate(args.data, mode, size, args.workers, args.seconds, coarse_fraction=cf)
                print(f"{'':>9} {name:>17} {'':>5} {'':>12} {'':>8} {'':>10} {r:>12.1f} {r / mr:>13.2f}   ({name} views only)",
                      flush=True)
            steps[(bb, mode, size)] = 32 / mr + 32 / lr
            print(f"{'':>9} step of 32 items (model + items, one after the other): {steps[(bb, mode, size)]:.2f} s "
                  f"(NHWC: {32 / mr1 + 32 / lr:.2f} s)", flush=True)
    for (bb, mode, size), t in steps.items():
        base = steps.get((bb, "tagplane", size))
        if mode == "tagplane-centroid" and base:
            print(f"{bb} {size}: centroid head / pooled head step time = {t / base:.2f} ({t:.2f} s / {base:.2f} s)")
    if steps:
        cache_report(args.data, args.workers)


if __name__ == "__main__":
    main()
