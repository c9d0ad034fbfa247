"""The generation commands: ``procam render-frame``, ``gen`` and ``preview``.

``register`` adds them to the ``procam`` parser (procam.cli); each ``run_*`` is the command.
Flags that set a config field take their help from that field's docstring. Heavy imports
(bpy, Ray) happen inside the commands, so ``procam --help`` stays light.
"""
from __future__ import annotations

import json
from pathlib import Path

from gen.config import Config, DatasetConfig
from gen.core.errors import ProcamError
from gen.core.serde import add_field_flag
from gen.core.spec import RenderSettings


def add_size_overrides(p) -> None:
    """--width/--height/--samples: the overrides every rendering command takes (gen.config.override)."""
    p.add_argument("--width", type=int, help="camera width (px); fx, fy, cx, cy scale with it")
    p.add_argument("--height", type=int, help="camera height (px)")
    add_field_flag(p, RenderSettings, "samples", default_from="the config's render.samples")


def load_overridden(args):
    """The config of ``args.config`` with the size overrides applied."""
    from gen.config import load_config, override

    return override(load_config(args.config), width=args.width, height=args.height, samples=args.samples)


def add_render_device(p) -> None:
    """--render-device: the Cycles device, over the config's."""
    add_field_flag(p, RenderSettings, "device", "--render-device", dest="render_device",
                   default_from="the config's render.device")


def run_render_frame(args) -> int:
    import numpy as np

    from gen.config import scene_from_config
    from gen.core import geometry as geo
    from gen.core.camera_pipeline import CameraPipeline, apply
    from gen.core.dataset_format import frame_labels
    from gen.core.io import write_exr, write_json, write_png, write_text
    from gen.core.versions import versions
    from gen.render import render_cycles_frame

    if len(args.offset) not in (2, 3, 6):
        raise ProcamError("--offset", "expects 2 (DX DY), 3 or 6 values (m, rad)", args.offset)
    cfg = load_overridden(args)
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


def run_gen(args) -> int:
    from gen.dataset import generate

    cfg = load_overridden(args)
    seed = cfg.seed if args.seed is None else args.seed
    if args.sequences is not None and args.sequences < 0:
        raise ProcamError("--sequences", "must be >= 0", args.sequences)
    man = generate(cfg, args.out, seed=seed, sequences=args.sequences, renderer=args.renderer, resume=args.resume,
                   executor=args.executor, address=args.address, workers=args.workers,
                   recycle_every=args.recycle_every, render_device=args.render_device, threads=args.threads)
    c = man["counts"]
    print(f"wrote {c['frames']} frames of {c['sequences']} sequences ({c['train_frames']} train, "
          f"{c['test_frames']} test) to {args.out}")
    return 0


def run_preview(args) -> int:
    from gen.core.dataset_format import load_manifest
    from gen.dataset import contact_sheet

    load_manifest(args.dataset)
    print(contact_sheet(args.dataset, args.out, n=args.n))
    return 0


def register(sub) -> None:
    """Add render-frame, gen and preview to the subparsers ``sub``."""
    p = sub.add_parser("render-frame", help="render one Cycles frame with an offset believed extrinsic")
    p.add_argument("--config", required=True, help="TOML config (e.g. configs/default.toml)")
    p.add_argument("--offset", nargs="+", type=float, default=[0.0, 0.0], metavar="D",
                   help="believed - true projector position in the camera frame: DX DY [DZ [RX RY RZ]] (m, rad)")
    p.add_argument("--out", required=True, help="output directory")
    add_field_flag(p, Config, "seed", help="Cycles seed (default: the config's seed)")
    add_size_overrides(p)
    p.set_defaults(func=run_render_frame)

    p = sub.add_parser("gen", help="generate a domain-randomized dataset of offset sequences")
    p.add_argument("--config", required=True, help="TOML config ([randomize], [sequence], [dataset] sections)")
    p.add_argument("--out", required=True, help="dataset folder (created; an interrupted run resumes)")
    add_field_flag(p, DatasetConfig, "sequences", default_from="the config's dataset.sequences")
    add_field_flag(p, Config, "seed", help="run seed (default: the config's seed)")
    add_field_flag(p, DatasetConfig, "renderer", default_from="the config's dataset.renderer")
    p.add_argument("--resume", action="store_true", help="finish an interrupted run (the same command also resumes)")
    p.add_argument("--executor", default="local", choices=["local", "ray"], help="local (in-process, default) or ray")
    p.add_argument("--address", help="Ray cluster: auto or HOST:PORT (default: start a local Ray on loopback)")
    p.add_argument("--workers", type=int, default=2, help="Ray workers for a local Ray (CPUs it may use)")
    p.add_argument("--recycle-every", type=int, default=20, help="restart a Ray worker process after this many scenes")
    add_render_device(p)
    add_field_flag(p, RenderSettings, "threads", default_from="the config's render.threads")
    add_size_overrides(p)
    p.set_defaults(func=run_gen)

    p = sub.add_parser("preview", help="contact sheet of a dataset's frames with their offsets")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--out", required=True, help="output PNG")
    p.add_argument("--n", type=int, default=16, help="number of frames")
    p.set_defaults(func=run_preview)
