"""The evaluation commands: ``procam eval`` (closed loop) and ``procam gap`` (sim-to-real gap).

``register`` adds them to the ``procam`` parser (procam.cli). Flags that set an
:class:`eval.config.EvalConfig` or :class:`eval.config.GapConfig` field take their help from
that field's docstring; torch and bpy are imported inside the commands only.
"""
from __future__ import annotations

from gen.commands import add_render_device, add_size_overrides, load_overridden
from gen.core.errors import ProcamError
from gen.core.serde import add_field_flag, flag_values, from_dict

from eval.config import EvalConfig, GapConfig

EVAL_FLAGS = {"trials": ("--trials",), "policies": ("--policy",), "renderer": ("--renderer",),
              "alpha": ("--alpha", "--step"), "eps_m": ("--eps",), "confirm": ("--confirm",),
              "stop_sigma_m": ("--stop-sigma",), "square_check_m": ("--square-check",),
              "square_reader": ("--square-reader",), "captures": ("--captures",),
              "step_rule": ("--step-rule",), "max_iters": ("--max-iters",),
              "success_m": ("--success",), "tag_pose": ("--tag-pose",),
              "plane_sigma_m": ("--plane-sigma",), "tag_refine": ("--tag-refine",),
              "tag_noise": ("--tag-noise",),
              "flat_check_px": ("--flat-check",), "tag_frame": ("--tag-frame",),
              "contradict_sigmas": ("--contradict-sigmas",), "seed": ("--seed",)}
"""EvalConfig field -> its flags (``--step`` is the old name of ``--alpha``)."""

GAP_FLAGS = {"max_sim": ("--max-sim",), "worst": ("--worst",), "imagenet_weights": ("--imagenet-weights",),
             "square_check_m": ("--square-check",), "square_reader": ("--square-reader",),
             "ratio_resamples": ("--ratio-resamples",), "ratio_level": ("--ratio-level",), "seed": ("--seed",)}
"""GapConfig field -> its flags."""


def run_eval(args) -> int:
    import dataclasses

    from gen.core.serde import to_dict
    from gen.core.versions import versions

    from eval.closed_loop import eval_intervals, evaluate, format_intervals, format_summary
    from eval.report import write_report

    cfg = load_overridden(args)
    if args.render_device:
        from gen.render import check_render_device

        check_render_device(args.render_device)
        cfg = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, device=args.render_device))
    ecfg = from_dict(EvalConfig, flag_values(args, EVAL_FLAGS))
    if "model" in ecfg.policies and not args.model:
        raise ProcamError("--model", "is required for --policy model", hint="pass --model RUN/best.pt or drop the model policy")
    results, summary = evaluate(cfg, ecfg, args.model, device=args.device)
    intervals = eval_intervals(results, ecfg)  # how well the trials pin each figure
    meta = {"config": to_dict(cfg), "eval": to_dict(ecfg), "model": args.model, "versions": versions(),
            "intervals": intervals}
    path = write_report(results, summary, args.out, meta)
    print(format_summary(summary))
    print(format_intervals(intervals))
    print(path)
    return 0


def run_gap(args) -> int:
    from eval.gap import format_captures, gap_report

    cfg = from_dict(GapConfig, flag_values(args, GAP_FLAGS))
    res = gap_report(args.model, args.real, args.out, sim_root=args.sim, twin_root=args.twin, cfg=cfg,
                     device=args.device)
    for name, v in res["open_loop"].items():
        print(f"{name:>5}: open-loop L2 median {v['l2_mm']['median']:.2f} mm over {v['frames']} frames")
        if "against_truth" in v:  # a PROXY's ground truth: the model's error and its labels' apart
            m, lab = v["against_truth"]["model"], v["against_truth"]["labels"]
            print(f"{'':>5}  against the true displacement: the model {m['l2_mm']['median']:.2f} mm median, "
                  f"the labels (the recording rig's aim) {lab['l2_mm']['median']:.2f} mm")
    caps = res["captures"]
    print("camera frames averaged per image: " + format_captures(caps))
    if len(set(caps.values())) > 1:
        print("note: the sets were recorded with different numbers of frames per image, so the gap below "
              "includes the camera noise that averaging removes (procam pseudo-real --captures, gen's [dataset] captures)")
    if "gap_ratio" in res:  # issue 14's gap figure, with its sampling interval over sequences
        g = res["gap_ratio"]
        for key, what in (("against_labels", "against the labels"), ("against_truth", "the model against the truth")):
            if key in g:
                r = g[key]
                print(f"  gap: {what}, {r['medians'][0]:.2f} / {r['medians'][1]:.2f} mm = {r['ratio']:.2f}x "
                      f"({100 * r['level']:.0f} % interval over sequences {r['low']:.2f}-{r['high']:.2f}x; "
                      f"{r['groups'][0]} and {r['groups'][1]} sequences)")
        print("  gap by step (" + g["by_step_against"] + "): " + "; ".join(
            f"step {s['step']} |o| {s['offset_mm'][0]:.1f} mm {s['ratio']:.2f}x ({s['low']:.2f}-{s['high']:.2f})"
            for s in g["by_step"]))
    for kind, block in res["features"].items():
        for name, b in block.items():
            if b:
                acc = b["classifier"]["accuracy"] if b["classifier"] else float("nan")
                print(f"{kind} features {name}: KID {b['kid']:.4g}, FID {b['fid']:.4g}, classifier {acc:.2f}")
    if "twin_pairs" in res:
        t = res["twin_pairs"]
        print(f"twin pairs: PSNR {t['psnr_db']['median']:.1f} dB, SSIM {t['ssim']['median']:.3f}, "
              f"highlight corners {t['highlight_corner_disagreement_px']['median']:.2f} px (medians)")
    if res["proxy"]:
        print("note: the 'real' capture is a PROXY (pseudo-real), not real data")
    print(f"{args.out}/gap.html")
    return 0


def register(sub) -> None:
    """Add eval and gap to the subparsers ``sub``."""
    p = sub.add_parser("eval", help="closed-loop correction through re-rendering, against baselines")
    p.add_argument("--model", help="checkpoint for --policy model (RUN/best.pt)")
    p.add_argument("--config", required=True, help="scene/randomization config (the test scenes are new draws)")
    p.add_argument("--out", required=True, help="report folder")
    for name, flags in EVAL_FLAGS.items():
        add_field_flag(p, EvalConfig, name, *flags)
    p.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda"], help="torch device of the model")
    add_render_device(p)
    add_size_overrides(p)
    p.set_defaults(func=run_eval)

    p = sub.add_parser("gap", help="sim-to-real gap report: open-loop errors, KID/FID, domain classifier, twin pairs")
    p.add_argument("--model", required=True, help="checkpoint (RUN/best.pt)")
    p.add_argument("--real", required=True, help="imported capture (procam import-real)")
    p.add_argument("--sim", help="synthetic dataset (procam gen); its test split is used")
    p.add_argument("--twin", help="the capture's twin (procam twin)")
    p.add_argument("--out", required=True, help="report folder: gap.json, gap.html, worst/")
    for name, flags in GAP_FLAGS.items():
        add_field_flag(p, GapConfig, name, *flags)
    p.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda"], help="torch device")
    p.set_defaults(func=run_gap)
