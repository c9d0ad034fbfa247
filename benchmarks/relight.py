"""Render once, relight many: fidelity where the signal is, and speed.

Part 1, fidelity, on the tests' scene (configs/default.toml at 320x320, f = 640 px, offset
(6, 4) mm; tests/conftest.py): transport from seed-0 bases against an independent-seed
Cycles render (seed 1) and a high-sample one (seed 2), each beside the Cycles-vs-Cycles
floor on the same pixels, separately on the highlight's lit interior, its edge band
(±1.5 px about the edges) and the unlit rest; linear RMS and PSNR (peak 1.0). The
baseline, measured in the same run, is the compositor without the pixel filter (one sample
at each pixel centre, the path before issue 15). Then the finest Gray-code bit's contrast
(OpenCV's pattern 18 and its inverse), and a relit composite (world and lamp re-drawn)
against Cycles renders of that lighting. Transport uses the default bases (RenderSettings:
at most 16 samples, light groups denoised); the same figures for bases at the full sample
count without denoising are printed beside them.
Part 2, speed, on configs/default.toml at 700x700, 32 samples: a 10-step sequence with a
full Cycles render per frame vs one bases render + composites; ms per composite with and
without the pixel filter.

Usage: .venv/bin/python benchmarks/relight.py [--samples 64] [--hi-samples 1024] [--steps 10]
       [--skip-fidelity] [--skip-speed]
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from gen.core import geometry as geo
from gen.config import load_config, override, scene_from_config
from gen.render import FrameRenderer, render_linear
from gen.core.transport import (Compositor, draw_lighting, expected_bright, highlight_regions, projector_lit_mask,
                           region_errors, stripe_contrast)


def fmt(errs, floor=None):
    out = []
    for k in ("interior", "edge", "rest"):
        s = f"{k} {errs[k]['rms']:.5f} ({errs[k]['psnr_db']:.1f} dB)"
        if floor is not None:
            s += f" = {errs[k]['rms'] / floor[k]['rms']:.2f}x floor"
        out.append(s)
    return "; ".join(out)


def fidelity(args):
    cfg = load_config(args.config)
    cfg = override(cfg, width=320, height=320, samples=args.samples)
    cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, fx=640.0, fy=640.0))
    spec = scene_from_config(cfg)
    st = cfg.render
    T_b = geo.apply_offset(spec.projector.T, [0.006, 0.004])
    t = time.perf_counter()
    tr = FrameRenderer(spec, st, "transport")
    comp = tr.compositor
    t_bases = time.perf_counter() - t
    t = time.perf_counter()
    old_st = dataclasses.replace(st, bases_samples=0, bases_denoise=False)
    old_bases = FrameRenderer(spec, old_st, "transport").compositor.bases
    t_old = time.perf_counter() - t
    raw = Compositor(spec, old_bases)  # the pixel filter on bases as rendered before (samples, no denoising)
    point = Compositor(spec, old_bases, footprint=False)  # the path before issue 15
    em = tr.emission(T_b)
    regions = highlight_regions(spec, T_b)
    cyc = lambda s, seed, samples=args.samples, em=em: render_linear(  # noqa: E731
        dataclasses.replace(s, seed=seed), em, dataclasses.replace(st, samples=samples))["Combined"][..., :3]
    c0, c1 = cyc(spec, 0), cyc(spec, 1)
    t = time.perf_counter()
    hi = cyc(spec, 2, args.hi_samples)
    t_hi = time.perf_counter() - t
    T, P, T_raw = comp.composite(em), point.composite(em), raw.composite(em)
    floor = region_errors(c0, c1, regions)
    floor_hi = region_errors(c0, hi, regions)
    print(f"Fidelity: {spec.camera.width}x{spec.camera.height}, {args.samples} samples, offset (6, 4) mm, CPU; "
          f"pixels: " + ", ".join(f"{k} {v.sum()}" for k, v in regions.items()))
    b = st.bases()
    print(f"  transport: bases at {b.samples} samples{', light groups denoised' if st.bases_denoise else ''} "
          f"({t_bases:.1f} s); baseline (before issue 15): bases at {args.samples} samples ({t_old:.1f} s), "
          f"no pixel filter")
    print(f"  floor, cycles seed 0 vs seed 1:              {fmt(floor)}")
    print(f"  transport vs cycles seed 1:                  {fmt(region_errors(T, c1, regions), floor)}")
    print(f"  pixel filter, {args.samples}-sample bases vs seed 1:   {fmt(region_errors(T_raw, c1, regions), floor)}")
    print(f"  baseline vs seed 1:                          {fmt(region_errors(P, c1, regions), floor)}")
    print(f"  cycles seed 0 vs {args.hi_samples} samples ({t_hi:.0f} s):       {fmt(floor_hi)}")
    print(f"  transport vs {args.hi_samples} samples:                  {fmt(region_errors(T, hi, regions), floor_hi)}")
    print(f"  pixel filter, {args.samples}-sample bases vs {args.hi_samples}: {fmt(region_errors(T_raw, hi, regions), floor_hi)}")
    print(f"  baseline vs {args.hi_samples} samples:                   {fmt(region_errors(P, hi, regions), floor_hi)}")
    e_T, e_P = region_errors(T, c1, regions)["edge"], region_errors(P, c1, regions)["edge"]
    print(f"  edge band ratio to floor: transport {e_T['rms'] / floor['edge']['rms']:.2f}x, baseline "
          f"{e_P['rms'] / floor['edge']['rms']:.2f}x (bar 1.25x); edge RMS baseline/transport "
          f"{e_P['rms'] / e_T['rms']:.2f}x")

    from eval.structured_light import gray_code

    _, pats, _, _ = gray_code(spec.projector.width, spec.projector.height)
    rgb = lambda a: np.repeat((a.astype(np.float32) / 255.0)[..., None], 3, axis=2)  # noqa: E731
    pt, inv = rgb(pats[18]), rgb(pats[19])
    g = [cyc(spec, 1, em=e) for e in (pt, inv)]
    mask = projector_lit_mask(comp.bases)
    ex = expected_bright(comp, pt[..., 0])
    bits = lambda a, b: float((((a - b).sum(-1) > 0) == ex)[mask].mean())  # noqa: E731
    c_c = stripe_contrast(*g, ex, mask)
    gt, gp = [comp.composite(e) for e in (pt, inv)], [point.composite(e) for e in (pt, inv)]
    c_t, c_p = stripe_contrast(*gt, ex, mask), stripe_contrast(*gp, ex, mask)
    print(f"Finest Gray-code bit (2 projector px stripes), {mask.sum()} lit pixels: contrast cycles {c_c:.3f}, "
          f"transport {c_t:.3f} ({c_t / c_c:.2f}x), baseline {c_p:.3f} ({c_p / c_c:.2f}x); bits correct "
          f"cycles {bits(*g):.3f}, transport {bits(*gt):.3f}, baseline {bits(*gp):.3f}")

    from gen.config import RandomizeConfig

    light = draw_lighting(spec, np.random.default_rng(3), RandomizeConfig())
    relit = light.apply(spec)
    r0, r1 = cyc(relit, 0), cyc(relit, 1)
    rf = region_errors(r0, r1, regions)
    R = comp.composite(em, gains=light.gains(spec))
    print(f"Relit (world {spec.world.strength:.3f} -> {relit.world.strength:.3f}, lamp "
          f"{spec.lights[0].power_w if spec.lights else 0:.2f} -> {relit.lights[0].power_w if relit.lights else 0:.2f} W, "
          f"colour {tuple(round(c, 2) for c in relit.lights[0].color) if relit.lights else ()}):")
    print(f"  floor:                    {fmt(rf)}")
    print(f"  relit transport vs seed 1: {fmt(region_errors(R, r1, regions), rf)}")
    n_groups = len(comp.bases.group_names())
    print(f"Lighting per render: {n_groups} light groups ({', '.join(comp.bases.group_names())}), each with "
          f"intensity and colour free at composite time: {2 * n_groups} continuous parameters")


def speed(args):
    cfg = load_config(args.config)
    spec = scene_from_config(cfg)
    st32 = dataclasses.replace(cfg.render, samples=32)
    offsets = [[0.01 * (1 - k / (args.steps - 1)), 0.0] for k in range(args.steps)]
    Ts = [geo.apply_offset(spec.projector.T, o) for o in offsets]
    FrameRenderer(spec, dataclasses.replace(st32, samples=1), "cycles").frame(Ts[0])  # warm-up
    t = time.perf_counter()
    cy = FrameRenderer(spec, st32, "cycles")
    for T in Ts:
        cy.frame(T)
    t_cycles = (time.perf_counter() - t) / args.steps
    t = time.perf_counter()
    tr = FrameRenderer(spec, st32, "transport")
    tb = time.perf_counter()
    tr.compositor
    t_bases = time.perf_counter() - tb
    for T in Ts:
        tr.frame(T)
    t_transport = (time.perf_counter() - t) / args.steps
    point = Compositor(spec, tr.compositor.bases, footprint=False)
    from gen.core.pattern import highlight_support

    ems = [tr.emission(T) for T in Ts]
    ms = {}
    for name, comp, windowed in (("footprint", tr.compositor, False), ("point", point, False),
                                 ("window", tr.compositor, True)):
        comp.composite(ems[0])
        times = []
        for _ in range(3):
            for em, T in zip(ems, Ts):
                c0 = time.perf_counter()
                if windowed:  # what FrameRenderer.frame does: the box from the believed pose, then the window
                    comp.composite(em, support=highlight_support(spec, T))
                else:
                    comp.composite(em)
                times.append(time.perf_counter() - c0)
        ms[name] = (np.median(times) * 1e3, np.min(times) * 1e3)
    per_frame_30 = (t_bases + 30 * (t_transport - t_bases / args.steps)) / 30
    print(f"Speed: {spec.camera.width}x{spec.camera.height}, {args.steps}-step sequence, 32 samples, CPU")
    print(f"  cycles:    {t_cycles:8.3f} s/frame (a full render per step)")
    print(f"  transport: {t_transport:8.3f} s/frame (bases render {t_bases:.2f} s, amortised over {args.steps})")
    print(f"  ratio cycles/transport, {args.steps} steps: {t_cycles / t_transport:.1f}x; 30 steps (estimated): "
          f"{t_cycles / per_frame_30:.1f}x")
    (fm, fmin), (pm, pmin) = ms["footprint"], ms["point"]
    print(f"  composite at {spec.camera.width}x{spec.camera.height} (median, min of 30): {fm:.2f}, {fmin:.2f} ms with "
          f"the pixel filter; {pm:.2f}, {pmin:.2f} ms without (baseline); ratio {fm / pm:.2f}x (medians), "
          f"{fmin / pmin:.2f}x (minima)")
    wm, wmin = ms["window"]
    print(f"  composite of the highlight through its support window (FrameRenderer.frame, same frame bit for bit): "
          f"{wm:.2f}, {wmin:.2f} ms; full frame / window {fm / wm:.2f}x (medians)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--hi-samples", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--skip-fidelity", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    args = ap.parse_args()
    if not args.skip_fidelity:
        fidelity(args)
    if not args.skip_speed:
        speed(args)


if __name__ == "__main__":
    main()
