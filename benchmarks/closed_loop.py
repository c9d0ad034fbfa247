"""Closed-loop cost (transport against cycles), and the final-error table across domains.

Part 1 (always, unless --skip-cost): one trial at full size, geometric policy, run with
--renderer transport and --renderer cycles: seconds per trial, the ratio, and the estimated
time of a 30-trial evaluation for each.

Part 2 (--model RUN/best.pt, or --policies without a model: the baselines alone): every
policy on the same trials of each domain (default,
paper, degraded, the pseudo-real proxy's domain, a held-out rig), with the tag pose from
the detector (and from truth with --tag-pose detector truth; ``plane``: the detector's corners
with the depth from a calibrated table plane, its offset error --plane-sigma): the learned corrector (and,
with --paper-model, the paper's formulation), geometric, structured light and oracle. The
ratio printed per domain is the model's median final error over the geometric baseline's,
measured on the same trials in the same run. Trials use --seed (default 100), a stream no
choice of the model or its settings was made on. Per-trial records go to --out/<domain>.jsonl,
so a killed run resumes where it stopped (and a finished one, run again with the same
arguments, only summarizes). Below each table it prints how well its trials pin its figures
(eval.closed_loop.bar_intervals; --out/intervals.json): each policy's median and p95 with a
90 % bootstrap interval over the trials, its success rate's one-sided 95 % lower bound, and
its median and p95 less geometric's, the trials drawn together (the same trials).

--offset-range M (m) replaces each domain's initial offsets (±M per axis) for issue 14's
large-offset recovery: ±0.07 m per axis puts |offset| up to 0.099 m, one tag side and more,
so the highlight starts half or wholly off the tag. Its records go to
--out/<domain>_offset<M>.jsonl, apart from the domain's own.

Usage: .venv/bin/python benchmarks/closed_loop.py --model RUN/best.pt [--paper-model P.pt]
       [--domains default paper ...] [--trials N] [--tag-pose detector truth plane] [--out DIR]
       [--offset-range M] [--plane-sigma S] [--stop-sigma S] [--tag-refine image-model|plain] [--tag-noise model|none]
       [--captures N] [--flat-check PX] [--tag-frame ambient|lit|fused] [--contradict-sigmas K]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from eval.config import EvalConfig
from gen.core.geometry import TAG_FRAMES
from gen.core.squarefit import SQUARE_READER, SQUARE_READERS

#: (name, config, trials): issue 14's table (30 trials on paper.toml, 20 on each other).
DOMAINS = (("default", "configs/default.toml", 20), ("paper", "configs/paper.toml", 30),
           ("degraded", "configs/degraded.toml", 20), ("pseudo-real", "configs/pseudo_real.toml", 20),
           ("held-out rig", "configs/heldout_rig.toml", 20))


def cost(cfg):
    from eval.closed_loop import make_policies, run_trial

    per = {}
    for renderer in ("transport", "cycles"):
        ecfg = EvalConfig(trials=1, renderer=renderer, policies=("geometric",), max_iters=10)
        pol = make_policies(ecfg.policies, cfg.sequence.dof)
        t = time.perf_counter()
        r = run_trial(cfg, ecfg, 0, pol)[0]
        per[renderer] = (time.perf_counter() - t, r.images, r.final_error_m)
    print(f"{cfg.camera.width}x{cfg.camera.height}, {cfg.render.samples} samples, CPU, one trial, geometric policy")
    for k, (dt, n, e) in per.items():
        print(f"{k:>9}: {dt:7.1f} s/trial, {n} frames, {dt / n:6.2f} s/iteration (setup included), final error "
              f"{e * 1e3:.3f} mm, 30 trials ~{30 * dt / 60:.1f} min")
    print(f"ratio cycles/transport per trial: {per['cycles'][0] / per['transport'][0]:.1f}x")
    # a trial's setup (scene, bases render, metering, ambient frame, tag detection): timed
    # with a policy that stops at its first frame, for the default bases and the fast ones
    setup = {}
    from gen.config import load_config
    from gen.core.spec import RenderSettings

    with_bases = lambda r: dataclasses.replace(cfg, render=cfg.render.with_bases_of(r))  # noqa: E731
    default, fast = "default bases (16 samples, OIDN balanced)", "paper.toml's bases (4 samples, OIDN fast, no light tree)"
    for name, c in ((default, with_bases(RenderSettings())),
                    (fast, with_bases(load_config("configs/paper.toml").render))):
        ecfg = EvalConfig(trials=1, policies=("geometric",))
        ts = []
        for i in range(3):
            t = time.perf_counter()
            run_trial(c, ecfg, i, {"stop": _StopAtOnce()})
            ts.append(time.perf_counter() - t)
        setup[name] = sorted(ts)[1]
        print(f"trial setup, {name} (median of 3 trials, one frame included; each {', '.join(f'{t:.2f}' for t in ts)} s): "
              f"{setup[name]:.2f} s")
    print(f"ratio default/fast setup: {setup[default] / setup[fast]:.2f}x; "
          f"share of the geometric trial above: {setup[default] / per['transport'][0]:.0%}")


class _StopAtOnce:
    """A policy whose first prediction is 0 (it stops at once): the loop's cost is its setup."""

    def __call__(self, ctx):
        import numpy as np

        from gen.core.geometry import DOF_AXES

        return np.zeros(len(DOF_AXES[ctx.rig.dof]))


def _record(r) -> dict:
    d = dataclasses.asdict(r)
    d.pop("frames")
    return d


def domain_table(name, config, trials, policies, tag_poses, out: Path, seed: int, offset_range_m=None,
                 bases_samples: int | None = None, **loop):
    """One domain's trials (resumable: --out/<domain>.jsonl) and its summary per tag pose.
    ``loop``: EvalConfig fields (plane_sigma_m, tag_refine, tag_noise, stop_sigma_m, captures, flat_check_px,
    tag_frame, contradict_sigmas); returns ``({pose: summary}, {pose: intervals}, wall s)``, the
    intervals eval.closed_loop.eval_intervals' (the j-th tag pose's from its own stream)."""
    from tqdm import tqdm

    from eval.closed_loop import TrialResult, eval_intervals, run_trial, summarize
    from gen.config import load_config, override

    cfg = load_config(config)
    stem = name.replace(' ', '_')
    ecfg = EvalConfig(trials=trials, seed=seed, policies=(), **loop)
    bad = ecfg.check()
    if bad:
        raise SystemExit("; ".join(f"{f}: {why}, got {v!r}" for f, why, v in bad))
    head = {"seed": seed, "tag_poses": list(tag_poses), "policies": list(policies), "config": str(config),
            "eps_m": ecfg.eps_m, "confirm": ecfg.confirm, "stop_sigma_m": ecfg.stop_sigma_m, "alpha": ecfg.alpha,
            "step_rule": ecfg.step_rule, "tag_refine": ecfg.tag_refine, "tag_noise": ecfg.tag_noise,
            "captures": ecfg.captures,
            "flat_check_px": ecfg.flat_check_px, "tag_frame": ecfg.tag_frame,
            "contradict_sigmas": ecfg.contradict_sigmas, "square_check_m": getattr(policies.get("model"), "square_check_m", 0.0),
            "square_reader": getattr(policies.get("model"), "square_reader", None) or SQUARE_READER}
    if offset_range_m is not None:
        cfg = dataclasses.replace(cfg, sequence=dataclasses.replace(cfg.sequence, offset_range_m=offset_range_m))
        stem += f"_offset{offset_range_m:g}"
        head["offset_range_m"] = offset_range_m
    if "plane" in tag_poses:
        head["plane_sigma_m"] = ecfg.plane_sigma_m
    if bases_samples is not None:  # converged bases: the render's own noise is fixed per scene (no camera has it)
        cfg = override(cfg, bases_samples=bases_samples)
        stem += f"_bases{bases_samples}"
        head["bases_samples"] = bases_samples
    path = out / f"{stem}.jsonl"
    done = {}
    if path.is_file():
        lines = path.read_text().splitlines()
        if not lines or json.loads(lines[0]) != {"run": head}:
            raise SystemExit(f"{path}: holds another run (seed, tag poses, policies, config, stopping rule, tag refinement "
                             "or captures differ); "
                             "use another --out")
        for line in lines[1:]:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # the line a kill cut short: that trial runs again
                continue
            done.setdefault(rec["trial"], []).append(TrialResult(**rec))
        done = {i: rs for i, rs in done.items() if len(rs) == len(policies) * len(tag_poses)}
        keep = [lines[0]] + [json.dumps(_record(r)) for i in sorted(done) for r in done[i]]
        path.write_text("\n".join(keep) + "\n")
    else:
        path.write_text(json.dumps({"run": head}) + "\n")
    t0 = time.perf_counter()
    with path.open("a") as f:
        for i in tqdm(range(trials), desc=name, unit="trial"):
            if i in done:
                continue
            rs = run_trial(cfg, ecfg, i, policies, tag_poses=tag_poses)
            f.write("".join(json.dumps(_record(r)) + "\n" for r in rs))
            f.flush()
            done[i] = rs
    results = [r for i in range(trials) for r in done[i]]
    wall = time.perf_counter() - t0
    tables, intervals = {}, {}
    for j, pose in enumerate(tag_poses):
        rs = [r for r in results if r.tag_pose == pose]
        tables[pose] = summarize(rs, ecfg)
        intervals[pose] = eval_intervals(rs, ecfg, j)
    return tables, intervals, wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/default.toml", help="config of part 1")
    ap.add_argument("--model", help="the learned corrector (RUN/best.pt)")
    ap.add_argument("--paper-model", help="an offset-regression checkpoint (input full, the paper's formulation, or roi) for its own row, \"model (offset)\"")
    ap.add_argument("--domains", nargs="+", default=[d[0] for d in DOMAINS])
    ap.add_argument("--trials", type=int, help="trials per domain (default: 30 on paper, 20 elsewhere)")
    ap.add_argument("--tag-pose", nargs="+", default=["detector"], choices=["detector", "truth", "plane"])
    ap.add_argument("--stop-sigma", type=float, default=EvalConfig.stop_sigma_m,
                    help="the sigma gate: a model frame counts towards the stop only when its expected error is "
                         "below this (m; 0 = off; eval.config.EvalConfig.stop_sigma_m)")
    ap.add_argument("--square-check", type=float, default=EvalConfig.square_check_m,
                    help="the model's square check: where its displacement and the square fit's (the highlight's "
                         "known side over the tag's known cells) lie farther apart than this (m), the fit's is used "
                         "and the stop refused (eval.config.EvalConfig.square_check_m; 0 = off)")
    ap.add_argument("--square-reader", default=EvalConfig.square_reader, choices=SQUARE_READERS,
                    help="the square check's fit: nominal (the drawn side, every pixel) or side (the side searched, "
                         "clipped pixels left out; eval.config.EvalConfig.square_reader)")
    ap.add_argument("--captures", type=int, default=EvalConfig.captures,
                    help="camera frames averaged per look (eval.config.EvalConfig.captures)")
    ap.add_argument("--flat-check", type=float, default=EvalConfig.flat_check_px,
                    help="the tag's corners from the projector's light alone where the ambient frame's lie farther "
                         "than this from them (px; default 0.3, kept by rule 7; 0 = off, the ambient's alone; "
                         "eval.config.EvalConfig.flat_check_px)")
    ap.add_argument("--tag-frame", default=EvalConfig.tag_frame, choices=list(TAG_FRAMES),
                    help="the tag's corners from the ambient frame, or from the projector's light alone wherever "
                         "it finds the tag, or both frames' fused where they agree (eval.config.EvalConfig.tag_frame)")
    ap.add_argument("--contradict-sigmas", type=float, default=EvalConfig.contradict_sigmas,
                    help="a model reading that exceeds what its previous reading left after the loop's step by "
                         "more than this many times their sigmas ends the trial lost (default 3; 0 = off; "
                         "eval.config.EvalConfig.contradict_sigmas)")
    ap.add_argument("--plane-sigma", type=float, default=EvalConfig.plane_sigma_m,
                    help="--tag-pose plane: the calibrated table plane's offset error, standard deviation (m)")
    ap.add_argument("--tag-refine", default=EvalConfig.tag_refine, choices=["image-model", "plain"],
                    help="the detector's corner refinement (EvalConfig.tag_refine)")
    ap.add_argument("--tag-noise", default=EvalConfig.tag_noise, choices=["model", "none"],
                    help="the detector's linearisation of the tag's frames: model (the rig's calibrated sensor "
                         "noise, its bias removed) or none (EvalConfig.tag_noise)")
    ap.add_argument("--policies", nargs="*", default=["geometric", "structured-light", "oracle"],
                    help="baselines beside --model (none: the model alone); without --model, the baselines alone "
                         "(geometric-plain: geometric without the specular clamp)")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--out", default="benchmarks/out/closed_loop")
    ap.add_argument("--skip-cost", action="store_true")
    ap.add_argument("--offset-range", type=float, help="initial offsets ±M per axis (m), instead of each domain's")
    ap.add_argument("--bases-samples", type=int,
                    help="render each trial's transport bases with N Cycles samples instead of the domain config's "
                         "(its Monte Carlo noise is baked into the bases: a per-scene error no camera has)")
    args = ap.parse_args()
    if args.offset_range is not None and not args.offset_range > 0:
        ap.error(f"--offset-range: must be > 0 (m), got {args.offset_range}")
    if args.bases_samples is not None and args.bases_samples <= 0:
        ap.error(f"--bases-samples: must be > 0, got {args.bases_samples}")
    if not args.square_check >= 0:
        ap.error(f"--square-check: must be >= 0 (m), got {args.square_check}")
    if not args.stop_sigma >= 0:
        ap.error(f"--stop-sigma: must be >= 0 (m), got {args.stop_sigma}")
    if args.captures < 1:
        ap.error(f"--captures: must be >= 1, got {args.captures}")
    if not args.flat_check >= 0:
        ap.error(f"--flat-check: must be >= 0 (px), got {args.flat_check}")
    if not args.contradict_sigmas >= 0:
        ap.error(f"--contradict-sigmas: must be >= 0, got {args.contradict_sigmas}")
    if not args.plane_sigma >= 0:
        ap.error(f"--plane-sigma: must be >= 0 (m), got {args.plane_sigma}")
    from gen.config import load_config

    if not args.skip_cost:
        cost(load_config(args.config))
    if not args.model and not args.paper_model and not args.policies:
        return  # the cost table alone
    from eval.closed_loop import format_intervals, format_summary, make_policies
    from eval.policies import ModelPolicy
    from train.predict import Predictor

    known = {d[0]: d for d in DOMAINS}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report, bands = {}, {}
    for name in args.domains:
        if name not in known:
            raise SystemExit(f"--domains: unknown domain {name!r}; known: {', '.join(known)}")
        _, config, n = known[name]
        dof = load_config(config).sequence.dof
        policies = ({"model": ModelPolicy(Predictor(args.model), "model", square_check_m=args.square_check,
                                           square_reader=args.square_reader)}
                    if args.model else {})  # else the baselines alone
        if args.paper_model:
            policies["model (offset)"] = ModelPolicy(Predictor(args.paper_model), "model (offset)")
        policies.update(make_policies(args.policies, dof))
        tables, intervals, wall = domain_table(name, config, args.trials or n, policies, tuple(args.tag_pose), out, args.seed,
                                    args.offset_range, args.bases_samples, plane_sigma_m=args.plane_sigma,
                                    tag_refine=args.tag_refine, tag_noise=args.tag_noise, stop_sigma_m=args.stop_sigma,
                                    captures=args.captures,
                                    flat_check_px=args.flat_check, tag_frame=args.tag_frame,
                                    contradict_sigmas=args.contradict_sigmas)
        if args.offset_range is not None:
            name = f"{name}, offsets ±{args.offset_range:g} m"
        if args.bases_samples is not None:
            name = f"{name}, {args.bases_samples}-sample bases"
        report[name] = tables
        bands[name] = intervals
        for pose, summary in tables.items():
            by = {r["policy"]: r for r in summary}
            print(f"\n### {name} ({config}), tag pose from {pose}, {args.trials or n} trials, seed {args.seed}, "
                  f"{wall / 60:.1f} min")
            print(format_summary(summary, paper=False))
            if "geometric" in by and by["geometric"]["median_final_error_mm"] > 0:
                for p in [k for k in by if k.startswith("model")]:
                    ratio = by[p]["median_final_error_mm"] / by["geometric"]["median_final_error_mm"]
                    print(f"ratio {p} / geometric median final error: {ratio:.2f}x "
                          f"({by[p]['median_final_error_mm']:.3f} vs {by['geometric']['median_final_error_mm']:.3f} mm)")
            print(format_intervals(intervals[pose]))
    for fname, block in (("summary.json", report), ("intervals.json", bands)):
        merged = json.loads((out / fname).read_text()) if (out / fname).is_file() else {}
        merged.update(block)  # runs over other domains into the same --out add to it
        (out / fname).write_text(json.dumps(merged, indent=1))
        print(f"\nwrote {out / fname}")


if __name__ == "__main__":
    main()
