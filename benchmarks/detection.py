"""Tag detection a rig would get, and the geometric baseline's recovery from large offsets.

Part 1: trials' ambient frames (projector black) drawn from --config (default
configs/far_dim.toml: light level down to 0.3, camera up to 1.5 m, tags 0.06-0.16 m), full
size; the tag is searched with the plain detector (``detect_tags``, the old path) and with
``find_tag`` (metered exposures, several scales, ECC), side by side on the same frames.
Prints the found rates, their ratio, seconds per frame and the corner error of the found
tags against the true projection, and the tag pose's depth error along the camera ray
(IPPE on the found corners) with the final-error term it leaves, δz·b/Z (docs/design.md,
"The closed loop's error budget", term 2), for find_tag's ECC with its image model (blur and
light fitted) and glare mask, without the image model, without either, and with ECC's shift
capped at 1 px instead of a quarter of a cell (the previous release), side by side on the same
found tags; and how many tags only find_tag's colour-channel passes found.
Part 2 (--recovery N): N geometric closed-loop trials on configs/default.toml and
configs/paper.toml with initial offsets up to one tag size (±0.07 m per axis, so |o| up to
0.099 m; tags 0.08-0.12 m), tag pose from the detector: success rate and lost trials.
Usage: .venv/bin/python benchmarks/detection.py [--trials 100] [--samples 16] [--bases-samples N] [--recovery 20]
"""
from __future__ import annotations

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def detection(cfg_path: str, trials: int, samples: int, seed: int, bases_samples: int | None = None) -> None:
    from tqdm import tqdm

    from eval.closed_loop import trial_rng
    from eval.rig import SimRig
    from gen.config import load_config, override
    from gen.core.detect import detect_tags, find_tag, tag_depth_error
    from gen.core.pattern import tag_corners_px
    from gen.randomize import sample_config
    from gen.render import FrameRenderer, lock_exposure

    cfg = override(load_config(cfg_path), samples=samples, bases_samples=bases_samples)
    found_old = found_new = 0
    t_old = t_new = 0.0
    misses = []
    #: the refinements compared on the same frames: (label, find_tag's keywords); the first is find_tag's default
    variants = (("find_tag: ECC with the image model and the glare mask", {}),
                ("without the image model (image_model=False)", {"image_model": False}),
                ("without either (image_model=False, mask_glare=False)", {"image_model": False, "mask_glare": False}),
                ("ECC's shift capped at 1 px, not a quarter of a cell (max_shift_px=1, the previous release)", {"max_shift_px": 1.0}))
    stats = {label: ([], [], []) for label, _ in variants}  # corner error (px), |δz| (m), |δz|·b/Z (m)
    differs = 0  # tags whose corners the image model moved
    shift_moved = 0  # tags whose corners the quarter-cell shift cap changed
    by_channel = 0  # tags only a colour channel found (find_tag's last passes)
    secs = {label: 0.0 for label, _ in variants}  # find_tag's time on the found tags
    for i in tqdm(range(trials), desc="scenes", unit="scene"):
        rng = trial_rng(seed, i)
        spec, pipe, factors = sample_config(cfg, rng)
        fr = FrameRenderer(spec, cfg.render, "transport")
        pipe = lock_exposure(cfg, fr, pipe)  # the camera's auto-exposure, as in eval's trials
        black = np.zeros((spec.projector.height, spec.projector.width, 3), np.float32)
        amb = SimRig(spec, fr, pipe, np.random.default_rng(i)).project_capture(black)
        t0 = time.perf_counter()
        old = [d for d in detect_tags(amb, spec.tag.family) if d.tag_id == spec.tag.tag_id]
        t1 = time.perf_counter()
        new = find_tag(amb, spec.tag.family, spec.tag.tag_id)
        t2 = time.perf_counter()
        t_old, t_new = t_old + t1 - t0, t_new + t2 - t1
        found_old += bool(old)
        found_new += new is not None
        by_channel += new is not None and find_tag(amb, spec.tag.family, spec.tag.tag_id, ecc=False, channels=False) is None
        if new is not None:
            found = {variants[0][0]: new}
            secs[variants[0][0]] += t2 - t1
            for label, kw in variants[1:]:
                t3 = time.perf_counter()
                found[label] = find_tag(amb, spec.tag.family, spec.tag.tag_id, **kw)
                secs[label] += time.perf_counter() - t3
            for label, c in found.items():
                e_, d_, t_ = stats[label]
                e_.append(float(np.abs(c - tag_corners_px(spec)).max()))
                dz, b_over_z = tag_depth_error(c, spec)
                d_.append(abs(dz))
                t_.append(abs(dz) * b_over_z)
            differs += not np.array_equal(new, found[variants[1][0]])
            shift_moved += not np.array_equal(new, found[variants[-1][0]])
        else:
            misses.append((i, {k: factors.get(k) for k in ("light_level", "camera_distance_m", "tag_size_m")},
                           float(np.mean(amb))))
    n = trials
    print(f"\n[{cfg_path}] {n} scenes at {cfg.camera.width}x{cfg.camera.height}, bases of {cfg.render.bases().samples} spp")
    print(f"  detect_tags (old): found {found_old}/{n} = {found_old / n:.1%}, {t_old / n * 1e3:.0f} ms/frame")
    print(f"  find_tag    (new): found {found_new}/{n} = {found_new / n:.1%}, {t_new / n * 1e3:.0f} ms/frame")
    print(f"  ratio new/old found: {found_new / max(found_old, 1):.3f}x; time {t_new / max(t_old, 1e-9):.2f}x; "
          f"found only in a colour channel (find_tag's last passes): {by_channel}")
    for name, (e_, d_, t_) in stats.items():
        if not e_:
            continue
        print(f"  {name}: {secs[name] / len(e_) * 1e3:.0f} ms/tag")
        print(f"    corner error of found tags vs truth: median {np.median(e_):.3f} px, p90 "
              f"{np.percentile(e_, 90):.3f} px, max {np.max(e_):.3f} px")
        print(f"    tag pose depth error |δz| along the camera ray: median {np.median(d_) * 1e3:.2f} mm, "
              f"p90 {np.percentile(d_, 90) * 1e3:.2f} mm, max {np.max(d_) * 1e3:.2f} mm; its term δz·b/Z in the final "
              f"error: median {np.median(t_) * 1e3:.3f} mm, p90 {np.percentile(t_, 90) * 1e3:.3f} mm")
    (e1, d1, _), (e0, d0, _) = stats[variants[0][0]], stats[variants[1][0]]
    if e1:
        print(f"  the image model moved {differs}/{len(e1)} tags; ratio with/without it: corner error median "
              f"{np.median(e1) / max(np.median(e0), 1e-12):.2f}x, depth error median "
              f"{np.median(d1) / max(np.median(d0), 1e-12):.2f}x, p90 {np.percentile(d1, 90) / max(np.percentile(d0, 90), 1e-12):.2f}x; "
              f"time {secs[variants[0][0]] / max(secs[variants[1][0]], 1e-9):.2f}x")
    (_, d1, _), (_, d0, _) = stats[variants[0][0]], stats[variants[-1][0]]
    if d1:
        print(f"  the quarter-cell shift cap changed {shift_moved}/{len(d1)} tags; depth error median with/without it "
              f"{np.median(d1) / max(np.median(d0), 1e-12):.2f}x, p90 "
              f"{np.percentile(d1, 90) / max(np.percentile(d0, 90), 1e-12):.2f}x")
    for m in misses:
        print(f"  missed: trial {m[0]} {m[1]} mean sRGB {m[2]:.1f}")


def recovery(trials: int, samples: int) -> None:
    from eval.closed_loop import EvalConfig, evaluate
    from gen.config import load_config, override

    for path in ("configs/default.toml", "configs/paper.toml"):
        cfg = override(load_config(path), samples=samples)
        cfg = dataclasses.replace(cfg, sequence=dataclasses.replace(cfg.sequence, offset_range_m=0.07))
        ecfg = EvalConfig(trials=trials, policies=("geometric",), seed=7)
        t0 = time.perf_counter()
        results, summary = evaluate(cfg, ecfg)
        s = summary[0]
        print(f"\n[{path}] geometric, {trials} trials, offsets up to ±0.07 m per axis "
              f"(median initial {s['median_initial_error_mm']:.1f} mm), {time.perf_counter() - t0:.0f} s")
        print(f"  success {s['success_rate']:.0%}, median {s['median_final_error_mm']:.3f} mm, "
              f"p95 {s['p95_final_error_mm']:.3f} mm, lost {s['lost']}, tag misses {s['tag_misses']}, "
              f"false stops {s['false_stops']}, hit max iters {s['hit_max_iters']}")
        for r in results:
            if r.lost or r.final_error_m >= ecfg.success_m:
                print(f"  trial {r.trial}: initial {r.errors_m[0] * 1e3:.1f} mm -> {r.final_error_m * 1e3:.2f} mm"
                      f" lost={r.lost} tag={r.factors.get('tag_size_m'):.3f} m")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/far_dim.toml")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bases-samples", type=int,
                    help="render the transport bases with N samples (default: the config's, at most --samples)")
    ap.add_argument("--recovery", type=int, default=0, help="geometric trials per config with large offsets")
    a = ap.parse_args()
    if a.trials:
        detection(a.config, a.trials, a.samples, a.seed, a.bases_samples)
    if a.recovery:
        recovery(a.recovery, a.samples)


if __name__ == "__main__":
    main()
