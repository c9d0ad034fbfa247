"""Structured light (Gray code, Moreno & Taubin) beside the closed loop, on the same trials.

Runs --trials trials of `procam eval` (transport renderer, tag pose from the detector) with
geometric, structured-light and oracle (and model with --model) and prints: images per
calibration; structured light's seconds per calibration, rendering (composites and camera
pipeline) and decoding + calibration apart; each policy's images, final error (median,
p95) and wall time per trial; the ratios against the geometric policy measured in the same
run. The per-trial setup every policy shares (one Cycles render of the transport bases,
the ambient frame, tag detection) is printed apart and is in no policy's wall time.
Usage: .venv/bin/python benchmarks/structured_light.py [--config configs/paper.toml]
       [--model RUN/best.pt] [--trials 30] [--threshold]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from eval.closed_loop import EvalConfig, make_policies, run_trial, summarize, trial_rng
from eval.structured_light import StructuredLightPolicy
from gen.core import geometry as geo
from gen.config import load_config, override
from gen.randomize import sample_config


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--model")
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--width", type=int)
    ap.add_argument("--samples", type=int)
    ap.add_argument("--threshold", action="store_true",
                    help="also run the uncompensated mid-grey decoder (22 images) as 'structured-light/threshold'")
    args = ap.parse_args()
    cfg = load_config(args.config)
    if args.width or args.samples:
        cfg = override(cfg, width=args.width, height=args.width, samples=args.samples)
    names = (("model",) if args.model else ()) + ("geometric", "structured-light", "oracle")
    ecfg = EvalConfig(trials=args.trials, policies=names)
    policies = make_policies(names, cfg.sequence.dof, args.model)
    if args.threshold:
        policies["structured-light/threshold"] = StructuredLightPolicy(cfg.sequence.dof, mode="threshold")
    results, setup_s, tag_plane = [], [], []
    t_all = time.perf_counter()
    for i in range(args.trials):
        t = time.perf_counter()
        rs = run_trial(cfg, ecfg, i, policies)
        setup_s.append(time.perf_counter() - t - sum(r.wall_s for r in rs))
        results += rs
        c = policies["structured-light"].history[-1] if policies["structured-light"].history else None
        if c is not None and "T_tag_plane" in c.extra:  # the same capture, solved on the tag's plane
            spec, *_ = sample_config(cfg, trial_rng(ecfg.seed, i))
            tag_plane.append(float(np.linalg.norm(geo.extrinsic_error(c.extra["T_tag_plane"], spec.projector.T)[:3])))
        print(f"trial {i}: " + ", ".join(f"{r.policy} {r.final_error_m * 1e3:.3f} mm" for r in rs), flush=True)
    total = time.perf_counter() - t_all
    summary = {s["policy"]: s for s in summarize(results, ecfg)}

    print(f"\n{cfg.camera.width}x{cfg.camera.height}, {cfg.render.samples} samples, CPU, {args.trials} trials "
          f"({args.config}), transport renderer, tag pose from the detector; {total / 60:.1f} min")
    print(f"shared per-trial setup (bases render, ambient frame, tag detection): median {np.median(setup_s):.2f} s")
    for name, pol in policies.items():
        if not isinstance(pol, StructuredLightPolicy):
            continue
        h = pol.history
        ren, dec = np.array([c.render_s for c in h]), np.array([c.decode_s for c in h])
        rms = np.array([c.rms_px for c in h if c.ok])
        print(f"{name}: {h[0].images} images per calibration; seconds per calibration: rendering {np.median(ren):.2f} "
              f"(median; {np.median(ren) / h[0].images * 1e3:.0f} ms per image), decoding + calibration "
              f"{np.median(dec):.2f}, total {np.median(ren + dec):.2f}; projector reprojection error median "
              f"{np.median(rms):.3f} px (max {rms.max():.3f}); failed {sum(not c.ok for c in h)}")
    if tag_plane:
        tp = np.array(tag_plane)
        print(f"structured-light with the tag's plane instead of the refined one (same captures): median "
              f"{np.median(tp):.2e} m, p95 {np.percentile(tp, 95):.2e} m")
    from eval.closed_loop import format_summary

    print(format_summary(list(summary.values())))
    g, sl = summary["geometric"], summary["structured-light"]
    print(f"\nstructured-light / geometric (same run, medians per trial): images {sl['median_images'] / g['median_images']:.1f}x, "
          f"wall time {sl['median_wall_s'] / g['median_wall_s']:.1f}x, final error "
          f"{sl['median_final_error_mm'] / g['median_final_error_mm']:.2f}x")


if __name__ == "__main__":
    main()
