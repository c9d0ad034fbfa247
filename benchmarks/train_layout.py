"""The training loop's speed in the NHWC layout (channels_last, the default) against NCHW.

`benchmarks/train_speed.py` times the network alone; this times what a user's run gets: the
real loop (`train.loop.train`, the recipe's defaults: the centroid head with the added light,
items composited on the fly by 2 workers beside the network on the same cores) with
`TrainConfig.channels_last` on and off, in interleaved pairs (off, on, off, on, ...) so the
machine's drift falls on both alike. Each run trains ``--epochs`` epochs of
``--frames-per-epoch`` items from scratch; the figure is the last epoch's images/s
(metrics.csv's ``train_img_per_s``: its items over its wall time, workers warm), then the
ratio NHWC / NCHW per pair and over the medians. Each run's last validation is printed
too, to show the two layouts train the same network (they agree to float rounding).

Usage: .venv/bin/python benchmarks/train_layout.py --data DATASET [--pairs 2]
       [--frames-per-epoch 320] [--epochs 2]
"""
from __future__ import annotations

import argparse
import csv
import statistics
import tempfile
from pathlib import Path


def run(data: str, out: Path, channels_last: bool, frames: int, epochs: int) -> dict:
    from train.config import TrainConfig
    from train.loop import train

    cfg = TrainConfig(data=data, out=str(out), frames_per_epoch=frames, epochs=epochs, val_frames=16,
                      device="cpu", channels_last=channels_last, time_budget_min=0)
    train(cfg, progress=False)
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    return {k: float(rows[-1][k]) for k in ("train_img_per_s", "train_loss", "val_l2_median_permille")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, help="a transport dataset (e.g. a demo's DEMO/dataset)")
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--frames-per-epoch", type=int, default=320)
    ap.add_argument("--epochs", type=int, default=2)
    args = ap.parse_args()
    if args.pairs < 1 or args.frames_per_epoch < 32 or args.epochs < 2:
        ap.error("--pairs must be >= 1, --frames-per-epoch >= 32 and --epochs >= 2 (the first epoch warms the workers)")
    rates = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp:
        for p in range(args.pairs):
            for cl in (False, True):
                r = run(args.data, Path(tmp) / f"{p}_{int(cl)}", cl, args.frames_per_epoch, args.epochs)
                rates[cl].append(r["train_img_per_s"])
                print(f"pair {p}, {'NHWC' if cl else 'NCHW'}: {r['train_img_per_s']:.2f} images/s "
                      f"(last epoch; train loss {r['train_loss']:.4f}, validation median "
                      f"{r['val_l2_median_permille']:.2f} ‰)", flush=True)
            print(f"pair {p}: ratio NHWC / NCHW {rates[True][-1] / rates[False][-1]:.2f}x", flush=True)
    a, b = statistics.median(rates[False]), statistics.median(rates[True])
    print(f"median over {args.pairs} pairs: NCHW {a:.2f}, NHWC {b:.2f} images/s; ratio NHWC / NCHW {b / a:.2f}x")


if __name__ == "__main__":
    main()
