"""Open-loop error of a tag-plane model on its validation scenes, binned by displacement.

Draws items from the checkpoint's own ``val_scenes`` (held-out training scenes; nothing is
reported on the closed-loop trials here), rectified with the detector's corners as at test
time, and prints the displacement error (mm on the scene's tag) per |d| bin, the visibility
accuracy, how the network's expected error (sigma) ranks its real error, and the cost of
one prediction (fine view, CPU).
Usage: .venv/bin/python benchmarks/tagplane_open_loop.py --model RUN/best.pt [--items 400]
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--items", type=int, default=400)
    ap.add_argument("--seed", type=int, default=424242)
    args = ap.parse_args()
    import torch

    from train.predict import Predictor
    from train.tagplane import TagPlaneDataset, TagPlaneInput, displacement_tag_units, is_visible

    pred = Predictor(args.model, "cpu")
    meta = pred.meta
    data = meta["config"]["data"]
    inp = TagPlaneInput.from_meta(meta)
    ds = TagPlaneDataset(data, meta["val_scenes"], args.items, args.seed, inp, coarse_fraction=0.0, do_augment=False)
    from gen.core.detect import find_tag

    rows = []
    t_pred = 0.0
    for i in range(args.items):
        img, amb, origin, row, coarse, rng = ds.draw(i)
        c = find_tag(amb, row["tag_family"], row["tag_id"], ecc=False)
        if c is None:
            continue
        c = c + np.asarray(origin, float)
        d = displacement_tag_units(row)
        # shift the windows back into frame coordinates for the predictor: pad to the origin
        ox, oy = origin
        big = lambda a: np.pad(a, ((oy, 0), (ox, 0), (0, 0)))  # noqa: E731
        t = time.perf_counter()
        dp, p, s = pred.displacement(big(img), big(amb), c, tag=(row["tag_family"], row["tag_id"]))
        t_pred += time.perf_counter() - t
        size = row["tag_size_m"]
        rows.append((np.linalg.norm(d), np.linalg.norm(dp - d) * size * 1e3, p, s * size * 1e3,
                     is_visible(d, inp.span, row["highlight_size_m"] / size)))
    a = np.array(rows)
    print(f"{len(a)} items of {len(meta['val_scenes'])} validation scenes, {t_pred / len(a) * 1e3:.1f} ms per prediction")
    for lo, hi in ((0, 0.01), (0.01, 0.03), (0.03, 0.1), (0.1, 0.3), (0.3, 0.75)):
        m = (a[:, 0] >= lo) & (a[:, 0] < hi) & (a[:, 4] > 0)
        if m.any():
            e = a[m, 1]
            print(f"|d| {lo:.2f}-{hi:.2f} tag sides: n {m.sum():3d}, error median {np.median(e):.3f} mm, p95 "
                  f"{np.percentile(e, 95):.3f} mm; sigma median {np.median(a[m, 3]):.3f} mm")
    vis = a[:, 4] > 0
    print(f"visibility accuracy {np.mean((a[:, 2] >= 0.5) == vis):.3f} ({vis.sum()} visible, {(~vis).sum()} not)")
    v = a[vis]
    if len(v) > 4:
        rank = np.corrcoef(np.argsort(np.argsort(v[:, 3])), np.argsort(np.argsort(v[:, 1])))[0, 1]
        print(f"sigma vs error Spearman {rank:.2f}")


if __name__ == "__main__":
    main()
