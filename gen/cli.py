"""``procam``: one console script with subcommands. Heavy imports happen inside commands."""
from __future__ import annotations

import argparse
import sys


def _add_size_overrides(p):
    p.add_argument("--width", type=int, help="camera width (px); fx, fy, cx, cy scale with it")
    p.add_argument("--height", type=int, help="camera height (px)")
    p.add_argument("--samples", type=int, help="Cycles samples per pixel")


def cmd_render_frame(args) -> int:
    import json
    from pathlib import Path

    import numpy as np

    from . import geometry as geo
    from .camera_pipeline import CameraPipeline, apply
    from .config import load_config, override, scene_from_config
    from .errors import ProcamError
    from .io import write_exr, write_json, write_png, write_text
    from .render import frame_labels, render_cycles_frame
    from .versions import versions

    if len(args.offset) not in (2, 3, 6):
        raise ProcamError("--offset", "expects 2 (DX DY), 3 or 6 values (m, rad)", args.offset)
    cfg = override(load_config(args.config), width=args.width, height=args.height, samples=args.samples)
    spec = scene_from_config(cfg, seed=args.seed)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ProcamError("--out", "exists and is not a directory", str(out))
    T_believed = geo.apply_offset(spec.projector.T, np.asarray(args.offset, float))
    dof = {2: "xy", 3: "xyz", 6: "6dof"}[len(args.offset)]
    linear = render_cycles_frame(spec, cfg.render, T_believed)
    write_exr(out / "image.exr", {"": linear}, half=True)
    write_png(out / "image.png", apply(linear, CameraPipeline(), None))
    labels = frame_labels(spec, T_believed, dof=dof)
    labels.update(seed=spec.seed, samples=cfg.render.samples, versions=versions(), config=str(args.config))
    write_json(out / "labels.json", labels)
    write_text(out / "spec.json", spec.to_json() + "\n")
    print(json.dumps({"out": str(out), "offset": labels["offset"], "label": labels["label"]}))
    return 0


def cmd_gen(args) -> int:
    from .config import load_config, override
    from .dataset import generate

    cfg = override(load_config(args.config), width=args.width, height=args.height, samples=args.samples)
    seed = cfg.seed if args.seed is None else args.seed
    if args.sequences is not None and args.sequences < 0:
        from .errors import ProcamError

        raise ProcamError("--sequences", "must be >= 0", args.sequences)
    man = generate(cfg, args.out, seed=seed, sequences=args.sequences, renderer=args.renderer, resume=args.resume,
                   executor=args.executor, address=args.address, workers=args.workers,
                   recycle_every=args.recycle_every, render_device=args.render_device, threads=args.threads)
    c = man["counts"]
    print(f"wrote {c['frames']} frames of {c['sequences']} sequences ({c['train_frames']} train, "
          f"{c['test_frames']} test) to {args.out}")
    return 0


def cmd_preview(args) -> int:
    from .dataset import contact_sheet, load_manifest

    load_manifest(args.dataset)
    print(contact_sheet(args.dataset, args.out, n=args.n))
    return 0


_TRAIN_FLAGS = {  # flag -> TrainConfig field
    "data": "data", "out": "out", "backbone": "backbone", "weights": "weights", "input": "input",
    "epochs": "epochs", "batch_size": "batch_size", "device": "device", "source": "source", "lr": "lr",
    "workers": "workers", "frames_per_epoch": "frames_per_epoch", "max_steps": "max_steps", "seed": "seed",
    "roi_size": "roi_size", "threads": "threads", "val_fraction": "val_fraction", "tp_size": "tp_size",
    "tp_span": "tp_span", "tp_coarse_span": "tp_coarse_span", "val_frames": "val_frames",
}


def train_config_from_args(args):
    """TrainConfig from an optional --config TOML ([train] table or top level), then flags."""
    import tomllib
    from pathlib import Path

    from .errors import ProcamError
    from .serde import from_dict
    from train.config import TrainConfig

    data = {}
    if args.config:
        p = Path(args.config)
        if not p.is_file():
            raise ProcamError("--config", "no such file", str(p))
        data = tomllib.loads(p.read_text())
        data = data.get("train", data)
    for flag, field in _TRAIN_FLAGS.items():
        v = getattr(args, flag, None)
        if v is not None:
            data[field] = v
    for need in ("data", "out"):
        if not data.get(need):
            raise ProcamError(f"--{need}", "is required (flag or config)")
    return from_dict(TrainConfig, data)


def cmd_train(args) -> int:
    import json

    from train.loop import train

    cfg = train_config_from_args(args)
    last = train(cfg, resume=args.resume)
    print(json.dumps({"run": cfg.out, **{k: round(v, 4) if isinstance(v, float) else v for k, v in last.items()}}))
    return 0


def cmd_predict(args) -> int:
    import json

    from train.predict import predict_image

    print(json.dumps(predict_image(args.model, args.image, tag_size_m=args.tag_size, device=args.device,
                                   ambient_path=args.ambient, rig_path=args.rig, tag_id=args.tag_id), indent=1))
    return 0


def cmd_eval(args) -> int:
    import dataclasses

    from .config import load_config, override
    from .errors import ProcamError
    from .serde import from_dict, to_dict
    from .versions import versions
    from eval.closed_loop import EvalConfig, evaluate
    from eval.report import write_report

    cfg = override(load_config(args.config), width=args.width, height=args.height, samples=args.samples)
    if args.render_device:
        from .render import check_render_device

        check_render_device(args.render_device)
        cfg = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, device=args.render_device))
    d = {"trials": args.trials, "step": args.step, "eps_m": args.eps, "max_iters": args.max_iters,
         "seed": args.seed, "renderer": args.renderer, "policies": args.policy, "success_m": args.success,
         "tag_pose": args.tag_pose}
    ecfg = from_dict(EvalConfig, {k: v for k, v in d.items() if v is not None})
    if "model" in ecfg.policies and not args.model:
        raise ProcamError("--model", "is required for --policy model", hint="pass --model RUN/best.pt or drop the model policy")
    results, summary = evaluate(cfg, ecfg, args.model, device=args.device)
    meta = {"config": to_dict(cfg), "eval": to_dict(ecfg), "model": args.model, "versions": versions()}
    path = write_report(results, summary, args.out, meta)
    from eval.closed_loop import format_summary

    print(format_summary(summary))
    print(path)
    return 0


def cmd_demo(args) -> int:
    """The end-to-end job on the default config: gen -> train (CPU recipe: ResNet-18, tag plane) -> eval."""
    import time
    from pathlib import Path

    from .config import load_config, override
    from .dataset import generate
    from .serde import from_dict, to_dict
    from .versions import versions
    from eval.closed_loop import EvalConfig, evaluate
    from eval.report import write_report
    from train.config import TrainConfig
    from train.loop import train

    out = Path(args.out)
    cfg = override(load_config(args.config), width=args.width, height=args.height, samples=args.samples)
    t0 = time.perf_counter()
    print(f"[1/3] generating {args.sequences} sequences -> {out / 'dataset'}", flush=True)
    generate(cfg, out / "dataset", seed=cfg.seed, sequences=args.sequences)
    print(f"[2/3] training ResNet-18 (tag plane, CPU) -> {out / 'run'}", flush=True)
    run = out / "run"
    # the CPU recipe (TrainConfig's defaults on CPU), shortened: fewer items, a smaller validation set
    tcfg = TrainConfig(data=str(out / "dataset"), out=str(run), epochs=args.epochs,
                       frames_per_epoch=args.frames_per_epoch, val_frames=32, device="cpu", seed=cfg.seed)
    train(tcfg, resume=(run / "last.pt").exists())
    policies = ["model", "geometric", "structured-light", "oracle"]
    print(f"[3/3] closed loop, {args.trials} trials x {len(policies)} policies -> {out / 'report'}", flush=True)
    ecfg = from_dict(EvalConfig, {"trials": args.trials, "seed": cfg.seed, "policies": policies})
    results, summary = evaluate(cfg, ecfg, run / "best.pt")
    path = write_report(results, summary, out / "report",
                        {"config": to_dict(cfg), "eval": to_dict(ecfg), "model": str(run / "best.pt"),
                         "train": to_dict(tcfg), "versions": versions()})
    from eval.closed_loop import format_summary

    print(format_summary(summary))
    print(f"done in {(time.perf_counter() - t0) / 60:.1f} min")
    print(path.resolve())
    return 0


def cmd_pseudo_real(args) -> int:
    """A PROXY capture in the real format, from the held-out domain of configs/pseudo_real.toml."""
    from .config import load_config, override
    from .pseudo_real import DEFAULT_DIST, PseudoRealSettings, make_pseudo_real

    cfg = override(load_config(args.config), width=args.width, height=args.height, samples=args.samples)
    dist = tuple(args.dist) if args.dist else DEFAULT_DIST
    if len(dist) not in (4, 5):
        from .errors import ProcamError

        raise ProcamError("--dist", "expects 4 or 5 OpenCV coefficients (k1 k2 p1 p2 [k3])", list(dist))
    st = PseudoRealSettings(sequences=args.sequences, seed=cfg.seed if args.seed is None else args.seed, dist=dist)
    out = make_pseudo_real(cfg, args.out, st)
    print(f"wrote a PROXY capture (not real data): {out}")
    return 0


def cmd_import_real(args) -> int:
    from .capture import import_real

    man = import_real(args.src, args.out)
    print(f"imported {man['counts']['frames']} frames in {man['counts']['sequences']} sequences -> {args.out}"
          + (" (PROXY capture)" if man["proxy"] else ""))
    return 0


def cmd_twin(args) -> int:
    import dataclasses
    import time

    from .config import load_config
    from .twin import make_twin

    settings = load_config(args.config).render if args.config else None
    from .spec import RenderSettings

    settings = settings or RenderSettings()
    if args.samples is not None:
        if args.samples <= 0:
            from .errors import ProcamError

            raise ProcamError("--samples", "must be positive", args.samples)
        settings = dataclasses.replace(settings, samples=args.samples)
    if args.render_device:
        from .render import check_render_device

        check_render_device(args.render_device)
        settings = dataclasses.replace(settings, device=args.render_device)
    t0 = time.perf_counter()
    man = make_twin(args.real, args.out, settings)
    n = man["counts"]["frames"]
    print(f"{n} twin frames in {time.perf_counter() - t0:.1f} s -> {args.out}")
    return 0


def cmd_gap(args) -> int:
    from .serde import from_dict
    from eval.gap import GapConfig, gap_report

    d = {"max_sim": args.max_sim, "seed": args.seed, "worst": args.worst, "imagenet_weights": args.imagenet_weights}
    cfg = from_dict(GapConfig, {k: v for k, v in d.items() if v is not None})
    res = gap_report(args.model, args.real, args.out, sim_root=args.sim, twin_root=args.twin, cfg=cfg,
                     device=args.device)
    for name, v in res["open_loop"].items():
        print(f"{name:>5}: open-loop L2 median {v['l2_mm']['median']:.2f} mm over {v['frames']} frames")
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


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="procam", description="Physically based camera-projector calibration data, training and closed-loop evaluation.")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("render-frame", help="render one Cycles frame with an offset believed extrinsic")
    p.add_argument("--config", required=True, help="TOML config (e.g. configs/default.toml)")
    p.add_argument("--offset", nargs="+", type=float, default=[0.0, 0.0], metavar="D",
                   help="believed - true projector position in the camera frame: DX DY [DZ [RX RY RZ]] (m, rad)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, help="Cycles seed (default: the config's seed)")
    _add_size_overrides(p)
    p.set_defaults(func=cmd_render_frame)

    p = sub.add_parser("gen", help="generate a domain-randomized dataset of offset sequences")
    p.add_argument("--config", required=True, help="TOML config ([randomize], [sequence], [dataset] sections)")
    p.add_argument("--out", required=True, help="dataset folder (created; an interrupted run resumes)")
    p.add_argument("--sequences", type=int, help="number of sequences (default: dataset.sequences)")
    p.add_argument("--seed", type=int, help="run seed (default: the config's seed)")
    p.add_argument("--renderer", choices=["transport", "cycles"], help="default: dataset.renderer (transport)")
    p.add_argument("--resume", action="store_true", help="finish an interrupted run (the same command also resumes)")
    p.add_argument("--executor", default="local", choices=["local", "ray"], help="local (in-process, default) or ray")
    p.add_argument("--address", help="Ray cluster: auto or HOST:PORT (default: start a local Ray on loopback)")
    p.add_argument("--workers", type=int, default=2, help="Ray workers for a local Ray (CPUs it may use)")
    p.add_argument("--recycle-every", type=int, default=20, help="restart a Ray worker process after this many scenes")
    p.add_argument("--render-device", choices=["cpu", "cuda", "optix"], help="Cycles device (default: render.device)")
    p.add_argument("--threads", type=int, help="Cycles threads per process (Ray: CPUs per task); 0 = all")
    _add_size_overrides(p)
    p.set_defaults(func=cmd_gen)

    p = sub.add_parser("train", help="train the ResNet offset regressor")
    p.add_argument("--config", help="TOML with TrainConfig fields (top level or a [train] table)")
    p.add_argument("--data", help="dataset folder (procam gen)")
    p.add_argument("--out", help="run folder")
    p.add_argument("--backbone", choices=["auto", "resnet50", "resnet34", "resnet18"],
                   help="auto (default): resnet50 on CUDA, resnet18 on CPU")
    p.add_argument("--weights", help="auto (default: imagenet on CUDA, none on CPU) | imagenet | none | PATH")
    p.add_argument("--input", choices=["tagplane", "full", "roi"],
                   help="tagplane (default): tag-plane crop -> displacement; full: the paper's whole frame -> offset")
    p.add_argument("--tp-size", type=int, help="tagplane crop side (px, default 160)")
    p.add_argument("--tp-span", type=float, help="tagplane fine view in tag sides (default 2.0)")
    p.add_argument("--tp-coarse-span", type=float, help="tagplane coarse view in tag sides (default 6.0)")
    p.add_argument("--val-frames", type=int, help="tagplane validation items (default 128)")
    p.add_argument("--source", choices=["disk", "onthefly"], help="default onthefly: new offsets composited per epoch")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--frames-per-epoch", type=int)
    p.add_argument("--max-steps", type=int)
    p.add_argument("--roi-size", type=int)
    p.add_argument("--workers", type=int)
    p.add_argument("--threads", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--val-fraction", type=float, help="share of the training scenes held out to choose best.pt (default 0.15)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"])
    p.add_argument("--resume", action="store_true", help="continue RUN/last.pt exactly where it stopped")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("predict", help="predict the extrinsic correction for one camera image")
    p.add_argument("--model", required=True, help="checkpoint (RUN/best.pt)")
    p.add_argument("--image", required=True, help="camera image (sRGB PNG/JPEG)")
    p.add_argument("--tag-size", type=float, help="tag side (m), needed for roi and tagplane models (default 0.10)")
    p.add_argument("--ambient", help="tagplane models: the same view with the projector black")
    p.add_argument("--rig", help="tagplane models: JSON with K_cam (3x3) and T_proj_from_cam_believed (4x4) -> correction")
    p.add_argument("--tag-id", type=int, help="tag id to look for (default: any)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("eval", help="closed-loop correction through re-rendering, against baselines")
    p.add_argument("--model", help="checkpoint for --policy model (RUN/best.pt)")
    p.add_argument("--config", required=True, help="scene/randomization config (the test scenes are new draws)")
    p.add_argument("--trials", type=int, help="number of trials (default 30)")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--policy", nargs="+", help="model geometric oracle structured-light (default: model geometric oracle)")
    p.add_argument("--renderer", choices=["transport", "cycles"])
    p.add_argument("--step", type=float, help="ALPHA in (0, 1] (default 0.5)")
    p.add_argument("--eps", type=float, help="stop when the predicted correction is below this (m, default 2e-4)")
    p.add_argument("--max-iters", type=int, help="at most K updates (default 20)")
    p.add_argument("--success", type=float, help="success threshold on the final error (m, default 1e-3)")
    p.add_argument("--tag-pose", choices=["detector", "truth"], help="tag pose for the pattern (default detector)")
    p.add_argument("--seed", type=int)
    p.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda"], help="torch device of the model")
    p.add_argument("--render-device", choices=["cpu", "cuda", "optix"], help="Cycles device (default: render.device)")
    _add_size_overrides(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("demo", help="end to end on the default config: generate, train briefly, evaluate, report")
    p.add_argument("--config", default="configs/default.toml")
    p.add_argument("--out", default="out/demo")
    p.add_argument("--sequences", type=int, default=6)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--frames-per-epoch", type=int, default=512)
    p.add_argument("--trials", type=int, default=6)
    _add_size_overrides(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("preview", help="contact sheet of a dataset's frames with their offsets")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--n", type=int, default=16, help="number of frames")
    p.set_defaults(func=cmd_preview)

    p = sub.add_parser("pseudo-real", help="render a PROXY capture in the real format from a held-out domain")
    p.add_argument("--config", default="configs/pseudo_real.toml", help="held-out domain config")
    p.add_argument("--out", required=True, help="capture folder (SRC for import-real)")
    p.add_argument("--sequences", type=int, default=6, help="sequences (one scene each; steps from [sequence])")
    p.add_argument("--seed", type=int, help="root seed (default: the config's seed)")
    p.add_argument("--dist", nargs="+", type=float, help="lens distortion k1 k2 p1 p2 [k3] (default a barrel webcam)")
    _add_size_overrides(p)
    p.set_defaults(func=cmd_pseudo_real)

    p = sub.add_parser("import-real", help="validate a real capture folder and write its normalized copy")
    p.add_argument("src", metavar="SRC", help="capture folder: capture.json, frames.csv, images (docs/capture_format.md)")
    p.add_argument("--out", required=True, help="normalized capture folder (REAL), must be new")
    p.set_defaults(func=cmd_import_real)

    p = sub.add_parser("twin", help="render the digital twin of every frame of an imported capture")
    p.add_argument("--real", required=True, help="imported capture (procam import-real output)")
    p.add_argument("--out", required=True, help="twin folder (TWIN), must be new; an interrupted run resumes")
    p.add_argument("--config", help="TOML whose [render] section sets Cycles (default: 32 samples, CPU)")
    p.add_argument("--samples", type=int, help="Cycles samples per pixel of the one bases render per sequence")
    p.add_argument("--render-device", choices=["cpu", "cuda", "optix"], help="Cycles device")
    p.set_defaults(func=cmd_twin)

    p = sub.add_parser("gap", help="sim-to-real gap report: open-loop errors, KID/FID, domain classifier, twin pairs")
    p.add_argument("--model", required=True, help="checkpoint (RUN/best.pt)")
    p.add_argument("--real", required=True, help="imported capture (procam import-real)")
    p.add_argument("--sim", help="synthetic dataset (procam gen); its test split is used")
    p.add_argument("--twin", help="the capture's twin (procam twin)")
    p.add_argument("--out", required=True, help="report folder: gap.json, gap.html, worst/")
    p.add_argument("--max-sim", type=int, help="at most this many synthetic frames (default 300)")
    p.add_argument("--worst", type=int, help="worst twin pairs shown (default 4)")
    p.add_argument("--imagenet-weights", help="imagenet (default, if cached) | none | PATH: ImageNet ResNet-50 features")
    p.add_argument("--seed", type=int, help="seed of the subsets and folds (default 0)")
    p.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda"], help="torch device")
    p.set_defaults(func=cmd_gap)
    return ap


def _check_finite(args) -> None:
    """ProcamError naming the flag when any number on the command line is NaN or infinite."""
    import math

    from .errors import ProcamError

    for name, v in vars(args).items():
        vals = v if isinstance(v, (list, tuple)) else [v]
        if any(isinstance(x, float) and not math.isfinite(x) for x in vals):
            raise ProcamError("--" + name.replace("_", "-"), "must be finite numbers", v)


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    from .errors import ProcamError

    try:
        _check_finite(args)
        return int(args.func(args) or 0)
    except ProcamError as e:
        print(f"procam {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
