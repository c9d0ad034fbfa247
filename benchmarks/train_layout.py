"""The training loop's speed with one of TrainConfig's speed switches off and on.

`benchmarks/train_speed.py` times the network alone; this times what a user's run gets: the
real loop (`train.loop.train`, the recipe's defaults: the centroid head with the added light,
items composited on the fly by 2 workers beside the network on the same cores) with the
switch off and on, in interleaved pairs (off, on, off, on, ...) so the machine's drift falls
on both alike. ``--compare`` picks the switch:
- ``layout`` (the default): `TrainConfig.channels_last`, NCHW against NHWC (the default);
- ``precision``: `TrainConfig.cpu_autocast`, float32 (the default) against bfloat16 autocast
  (``bf16``; on a CPU without native bfloat16 arithmetic it is emulated, and slower: the run
  says which it has).
Each run trains ``--epochs`` epochs of ``--frames-per-epoch`` items from scratch; the figure is
the last epoch's images/s (metrics.csv's ``train_img_per_s``: its items over its wall time,
workers warm), then the ratio on / off per pair and over the medians. Each run's last
validation is printed too, to show the two train the same network (the layouts agree to float
rounding; bfloat16 rounds each product to an 8-bit mantissa, so its validation is near, not equal).

Usage: .venv/bin/python benchmarks/train_layout.py --data DATASET [--compare layout|precision]
       [--pairs 2] [--frames-per-epoch 320] [--epochs 2]
"""
from __future__ import annotations

import argparse
import csv
import statistics
import tempfile
from pathlib import Path

#: --compare: (name off, name on, TrainConfig fields off, fields on).
SWITCHES = {
    "layout": ("NCHW", "NHWC", {"channels_last": False}, {"channels_last": True}),
    "precision": ("float32", "bf16", {"cpu_autocast": "off"}, {"cpu_autocast": "bf16"}),
}


def run(data: str, out: Path, fields: dict, frames: int, epochs: int) -> dict:
    from train.config import TrainConfig
    from train.loop import train

    cfg = TrainConfig(data=data, out=str(out), frames_per_epoch=frames, epochs=epochs, val_frames=16,
                      device="cpu", time_budget_min=0, **fields)
    train(cfg, progress=False)
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    return {k: float(rows[-1][k]) for k in ("train_img_per_s", "train_loss", "val_l2_median_permille")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, help="a transport dataset (e.g. a demo's DEMO/dataset)")
    ap.add_argument("--compare", choices=sorted(SWITCHES), default="layout")
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--frames-per-epoch", type=int, default=320)
    ap.add_argument("--epochs", type=int, default=2)
    args = ap.parse_args()
    if args.pairs < 1 or args.frames_per_epoch < 32 or args.epochs < 2:
        ap.error("--pairs must be >= 1, --frames-per-epoch >= 32 and --epochs >= 2 (the first epoch warms the workers)")
    names = SWITCHES[args.compare][:2]
    if args.compare == "precision":
        from train.config import cpu_bf16_native

        print(f"this CPU {'has' if cpu_bf16_native() else 'lacks'} native bfloat16 arithmetic (AVX512-BF16 or AMX)")
    rates = {0: [], 1: []}
    with tempfile.TemporaryDirectory() as tmp:
        for p in range(args.pairs):
            for on in (0, 1):
                r = run(args.data, Path(tmp) / f"{p}_{on}", SWITCHES[args.compare][2 + on], args.frames_per_epoch,
                        args.epochs)
                rates[on].append(r["train_img_per_s"])
                print(f"pair {p}, {names[on]}: {r['train_img_per_s']:.2f} images/s "
                      f"(last epoch; train loss {r['train_loss']:.4f}, validation median "
                      f"{r['val_l2_median_permille']:.2f} ‰)", flush=True)
            print(f"pair {p}: ratio {names[1]} / {names[0]} {rates[1][-1] / rates[0][-1]:.2f}x", flush=True)
    a, b = statistics.median(rates[0]), statistics.median(rates[1])
    print(f"median over {args.pairs} pairs: {names[0]} {a:.2f}, {names[1]} {b:.2f} images/s; "
          f"ratio {names[1]} / {names[0]} {b / a:.2f}x")


if __name__ == "__main__":
    main()
