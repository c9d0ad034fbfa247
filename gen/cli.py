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
    man = generate(cfg, args.out, seed=seed, sequences=args.sequences, renderer=args.renderer, resume=args.resume)
    c = man["counts"]
    print(f"wrote {c['frames']} frames of {c['sequences']} sequences ({c['train_frames']} train, "
          f"{c['test_frames']} test) to {args.out}")
    return 0


def cmd_preview(args) -> int:
    from .dataset import contact_sheet, load_manifest

    load_manifest(args.dataset)
    print(contact_sheet(args.dataset, args.out, n=args.n))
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
    _add_size_overrides(p)
    p.set_defaults(func=cmd_gen)

    p = sub.add_parser("preview", help="contact sheet of a dataset's frames with their offsets")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--n", type=int, default=16, help="number of frames")
    p.set_defaults(func=cmd_preview)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    from .errors import ProcamError

    try:
        return int(args.func(args) or 0)
    except ProcamError as e:
        print(f"procam {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
