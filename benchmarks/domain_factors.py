"""Which of a domain's factors moves a tag-plane model's reading: each set back in turn.

For each trial of --config (trial seed --seed; 8 by default, never the README's reported
100), the highlight is projected with the TRUE extrinsic, so the right reading is (0, 0):
whatever the model reads is its error on that scene. It reads the full scene, then the same
scene (the same draws, the same sensor-noise seed) with one factor set back to a value
inside the training ranges:

- ``matte``: tag roughness 0.6 / specular 0.4, table 0.5 / 0.4 (no lamp's mirror image);
- ``matte-tag``, ``matte-table``: the same for the tag alone, or the table alone;
- ``projector``: black level 0, gamma 1, no blur (a linear, sharp projector);
- ``camera``: shot / read noise 0.001 / 0.002, no JPEG, blur 0.5 px;
- ``white``: every lamp white (no tungsten tint).

Prints each trial's readings (mm, x / y in the tag plane) and, per variant, the median
|reading| over the trials and its ratio to the full scene's (one run, the same trials).
Costs one bases render per variant and trial (15-30 s at 700² with 2 cores).

Usage: .venv/bin/python benchmarks/domain_factors.py --model RUN/best.pt
       [--config configs/pseudo_real.toml] [--seed 8] [--trials 0,1,2] [--captures 8]
       [--variants full matte-tag matte-table]
"""
from __future__ import annotations

import argparse
import dataclasses as dc

import numpy as np

VARIANTS = ("full", "matte", "matte-tag", "matte-table", "projector", "camera", "white")
MATTE_TAG = {"roughness": 0.6, "specular": 0.4}
"""The ``matte`` tag (Principled roughness, specular level): default.toml's middle."""
MATTE_TABLE = {"roughness": 0.5, "specular": 0.4}
"""The ``matte`` table."""


def variant(name: str, spec, pipe):
    """(spec, pipe) with factor ``name`` set back (see the module's docstring)."""
    if name in ("matte", "matte-tag", "matte-table"):
        tag = dc.replace(spec.tag, **MATTE_TAG) if name != "matte-table" else spec.tag
        table = dc.replace(spec.table, **MATTE_TABLE) if name != "matte-tag" else spec.table
        return dc.replace(spec, tag=tag, table=table), pipe
    if name == "projector":
        return dc.replace(spec, projector=dc.replace(spec.projector, black_level=0.0, gamma=1.0, blur_px=0.0)), pipe
    if name == "camera":
        return spec, dc.replace(pipe, shot_noise=0.001, read_noise=0.002, jpeg_quality=0, blur_px=0.5)
    if name == "white":
        return dc.replace(spec, lights=tuple(dc.replace(light, color=(1.0, 1.0, 1.0)) for light in spec.lights)), pipe
    return spec, pipe


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--config", default="configs/pseudo_real.toml")
    ap.add_argument("--seed", type=int, default=8)
    ap.add_argument("--trials", default="0,1,2,3,4,5")
    ap.add_argument("--captures", type=int, default=8, help="frames averaged per capture (as EvalConfig.captures)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS,
                    help="which variants to render (full is always one: the ratios are to it)")
    args = ap.parse_args()
    variants = ["full"] + [v for v in args.variants if v != "full"]
    from tqdm import tqdm

    from eval.closed_loop import draw_trial, trial_capture
    from eval.config import EvalConfig
    from eval.rig import RigView
    from gen.config import load_config
    from gen.core.camera_pipeline import capture
    from gen.core.detect import find_tag
    from train.predict import Predictor

    cfg = load_config(args.config)
    pred = Predictor(args.model, "cpu")
    renderer = EvalConfig().renderer
    trials = [int(t) for t in args.trials.split(",")]
    reads = {v: [] for v in variants}
    for i in tqdm(trials, desc="trials", unit="trial"):
        spec0, pipe0, _, _, noise_seed = draw_trial(cfg, args.seed, i)
        row = []
        for name in variants:
            spec, pipe = variant(name, spec0, pipe0)
            fr, pipe, amb = trial_capture(cfg, spec, pipe, noise_seed, renderer, args.captures)
            view = RigView.from_spec(spec, cfg.sequence.dof)
            img = capture(fr.frame(spec.projector.T, spec.T_cam_from_tag), pipe, np.random.default_rng(noise_seed + 1),
                          args.captures)
            c = find_tag(amb, view.tag.family, view.tag.tag_id)
            if c is None:
                reads[name].append(np.nan)
                row.append(f"{name}: no tag")
                continue
            d, _, sigma = pred.displacement(img, amb, c, highlight_ratio=view.highlight.size_m / view.tag.size_m,
                                            highlight_rgb=view.highlight.color, tag=(view.tag.family, view.tag.tag_id))
            mm = d * view.tag.size_m * 1e3
            reads[name].append(float(np.linalg.norm(mm)))
            row.append(f"{name} ({mm[0]:+.2f}, {mm[1]:+.2f}) σ {sigma * view.tag.size_m * 1e3:.2f}")
        tqdm.write(f"trial {i}: " + " | ".join(row))
    full = np.nanmedian(reads["full"])
    print(f"\n{args.config}, seed {args.seed}, trials {args.trials}, {args.captures} captures: "
          "median |reading| (mm; the right answer is 0)")
    for name in variants:
        m = np.nanmedian(reads[name])
        print(f"{name:10s} {m:7.3f}   ratio to full {m / full:5.2f}x")


if __name__ == "__main__":
    main()
