"""Training throughput on this machine: model images/s and the data pipeline's frames/s.

For each backbone and input size, side by side in one run:
- model: forward + backward + AdamW step on random tensors (batch 8), images/s;
- loader: the on-the-fly pipeline (composite + camera pipeline + ROI/resize + augment)
  through a DataLoader with the given workers, frames/s.
The ratio loader/model must be >= 2 (the pipeline feeds twice what the model eats).
Input ``tagplane`` (the default recipe) times TagPlaneNet on 6 channels and the tag-plane
items (frame and ambient frame, the recipe's camera re-draw, rectified, augmented); its loader
is timed three ways: the recipe's mix of views, fine views only and coarse views only (a
coarse item's window is 6 tag sides wide). Input ``tagplane-centroid`` (the demo's recipe)
times the centroid head on 7 channels (frame, ambient, added light) with its footprint loss,
and items with the added light and the true footprints; with both cases in one run the
ratio of their step times is printed. Both sides share the machine's cores in training,
so the step time is about the sum of the two costs, not the slower one.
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


def model_rate(backbone, size, seconds, batch=8, mode="roi"):
    tp, centroid = mode.startswith("tagplane"), mode == "tagplane-centroid"
    channels = TagPlaneInput(size, added_light=centroid).channels if tp else 3
    m = TagPlaneNet(backbone, channels, "centroid" if centroid else "pooled") if tp else OffsetRegressor(backbone, 2)
    opt = torch.optim.AdamW(m.parameters(), 1e-3)
    x, y = torch.rand(batch, channels, size, size), torch.rand(batch, 2)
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
    if mode.startswith("tagplane"):
        from train.config import TrainConfig
        from train.data import train_val_scenes
        from train.tagplane import CameraRedraw, TagPlaneDataset

        rc = TrainConfig()  # the recipe's defaults
        cf = rc.tp_coarse_fraction if coarse_fraction is None else coarse_fraction
        centroid = mode == "tagplane-centroid"
        ds = TagPlaneDataset(data, train_val_scenes(data, rc.val_fraction)[0], 100000, 0,
                             TagPlaneInput(size, rc.tp_span, rc.tp_coarse_span, added_light=centroid), cf,
                             rc.tp_corner_noise_px, camera=CameraRedraw.from_config(rc), masks=centroid)
    else:
        tf = InputTransform(mode, full_size=size, roi_size=size, corners="label", jitter_px=0.5)
        ds = OnTheFlyDataset(data, "train", 100000, 0, tf, 1000.0, True)
    dl = DataLoader(ds, batch_size=batch, num_workers=workers)
    n, t0 = 0, None
    for x, *_ in dl:
        if t0 is None:
            t0 = time.perf_counter()
            continue
        n += len(x)
        if time.perf_counter() - t0 > seconds:
            break
    return n / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=20)
    ap.add_argument("--cases", default="resnet18:tagplane:160,resnet18:tagplane-centroid:160,resnet18:roi:128,resnet18:roi:224,resnet50:roi:128,"
                                       "resnet50:full:448")
    args = ap.parse_args()
    print(f"CPU, torch threads {torch.get_num_threads()}, loader workers {args.workers}, batch 8")
    print(f"{'backbone':>9} {'input':>17} {'size':>5} {'model img/s':>12} {'loader fr/s':>12} {'loader/model':>13}")
    steps = {}
    for case in args.cases.split(","):
        bb, mode, size = case.split(":")
        size = int(size)
        mr = model_rate(bb, size, args.seconds, mode=mode)
        lr = loader_rate(args.data, mode, size, args.workers, args.seconds)
        print(f"{bb:>9} {mode:>17} {size:>5} {mr:>12.1f} {lr:>12.1f} {lr / mr:>13.2f}", flush=True)
        if mode.startswith("tagplane"):
            for name, cf in (("fine", 0.0), ("coarse", 1.0)):
                r = loader_rate(args.data, mode, size, args.workers, args.seconds, coarse_fraction=cf)
                print(f"{'':>9} {name:>17} {'':>5} {'':>12} {r:>12.1f} {r / mr:>13.2f}   ({name} views only)", flush=True)
            steps[(bb, mode, size)] = 32 / mr + 32 / lr
            print(f"{'':>9} step of 32 items (model + items, one after the other): {steps[(bb, mode, size)]:.2f} s",
                  flush=True)
    for (bb, mode, size), t in steps.items():
        base = steps.get((bb, "tagplane", size))
        if mode == "tagplane-centroid" and base:
            print(f"{bb} {size}: centroid head / pooled head step time = {t / base:.2f} ({t:.2f} s / {base:.2f} s)")


if __name__ == "__main__":
    main()
