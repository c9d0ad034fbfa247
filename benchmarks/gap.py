"""Sim-to-real tools at full size: seconds per twin frame and for the gap report, 30 frames.

Makes a 30-frame pseudo-real capture (6 sequences x 5 steps, 700x700, PROXY), imports
it, renders its twin (one Cycles render of the bases per sequence, then composites) and
runs the gap report on it. Baselines, measured in the same run:
- twin: the same twin frame rendered in full by Cycles (what a replica costs without
  the render-once path), seconds per frame and the ratio;
- gap report: the model's forward passes alone on the same frames (the report's floor).
Usage: .venv/bin/python benchmarks/gap.py --model RUN/best.pt --sim DATASET [--samples 32]
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--sim", required=True, help="synthetic dataset (its test split)")
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--sequences", type=int, default=6)
    ap.add_argument("--work", help="folder for the capture, twin and report (default: a temp folder)")
    args = ap.parse_args()

    import numpy as np

    from eval.gap import GapConfig, gap_report
    from gen.sim2real.capture import import_real, load_real
    from gen.config import load_config, override
    from gen.sim2real.pseudo_real import make_pseudo_real
    from gen.sim2real.settings import PseudoRealSettings
    from gen.render import render_cycles_frame
    from gen.core.spec import RenderSettings, SceneSpec
    from gen.sim2real.twin import make_twin

    work = Path(args.work or tempfile.mkdtemp(prefix="procam_gap_"))
    for p in ("src", "real", "twin", "gap"):
        shutil.rmtree(work / p, ignore_errors=True)
    cfg = override(load_config("configs/pseudo_real.toml"), samples=args.samples)
    t = time.perf_counter()
    make_pseudo_real(cfg, work / "src", PseudoRealSettings(sequences=args.sequences), progress=False)
    t_src = time.perf_counter() - t
    t = time.perf_counter()
    import_real(work / "src", work / "real", progress=False)
    t_imp = time.perf_counter() - t
    settings = RenderSettings(samples=args.samples)
    t = time.perf_counter()
    man = make_twin(work / "real", work / "twin", settings, progress=False)
    t_twin = time.perf_counter() - t
    n = man["counts"]["frames"]
    # baseline: one twin frame rendered in full by Cycles
    spec = SceneSpec.from_json((work / "twin" / "scenes" / "000.json").read_text())
    _, rows = load_real(work / "twin")
    r0 = rows[0]
    t = time.perf_counter()
    render_cycles_frame(spec, settings, np.asarray(r0["T_proj_from_cam_believed"]), np.asarray(r0["twin"]["T_cam_from_tag"]))
    t_cyc = time.perf_counter() - t
    t = time.perf_counter()
    res = gap_report(args.model, work / "real", work / "gap", sim_root=args.sim, twin_root=work / "twin",
                     cfg=GapConfig(imagenet_weights="imagenet"), progress=False)
    t_gap = time.perf_counter() - t
    # floor of the report: forward passes alone on the same frames
    from eval.gap import _inputs, _real_domain, _run, _sim_domain
    from train.predict import Predictor

    pred = Predictor(args.model, "cpu")
    doms = [_real_domain(work / "real", "real"), _sim_domain(args.sim, GapConfig().max_sim, np.random.default_rng(0)),
            _real_domain(work / "twin", "twin")]
    t = time.perf_counter()
    for d in doms:
        xs = _inputs(pred, d)
        _run(pred.model, xs, 16)
        _run(pred.model.features, xs, 16)
    t_fwd = time.perf_counter() - t
    nf = sum(len(d.rows) for d in doms)

    print(f"capture: {n} frames, {args.sequences} sequences, 700x700, {args.samples} spp (PROXY)")
    print(f"pseudo-real capture {t_src:.1f} s, import {t_imp:.1f} s ({t_imp / n * 1e3:.0f} ms/frame)")
    print(f"twin: {t_twin:.1f} s for {n} frames = {t_twin / n:.2f} s/frame "
          f"(one Cycles bases render per sequence, {args.sequences} in all)")
    print(f"baseline, one twin frame in full Cycles: {t_cyc:.2f} s/frame -> twin speed-up {t_cyc / (t_twin / n):.1f}x")
    print(f"gap report: {t_gap:.1f} s ({nf} frames: real, sim, twin); forward passes alone {t_fwd:.1f} s "
          f"-> report / forward {t_gap / t_fwd:.2f}x")
    print(json.dumps({k: {n: v["l2_mm"] for n, v in res["open_loop"].items()} if k == "open_loop" else v
                      for k, v in res.items() if k in ("open_loop", "imagenet")}, indent=1))
    for kind, block in res["features"].items():
        for name, b in block.items():
            print(f"{kind} {name}: KID {b['kid']:.4g} ± {b['kid_std']:.2g}, FID {b['fid']:.4g}, "
                  f"classifier {b['classifier']['accuracy']:.2f} (n {b['n']})")
    tp = res["twin_pairs"]
    print(f"twin pairs: PSNR {tp['psnr_db']['median']:.1f} dB, SSIM {tp['ssim']['median']:.3f}, highlight corners "
          f"{tp['highlight_corner_disagreement_px']['median']:.2f} px median (missed: {tp['highlight_missed']})")
    print(f"report: {work / 'gap' / 'gap.html'}")


if __name__ == "__main__":
    main()
