"""The training commands: ``procam train`` (also ``python -m train``) and ``procam predict``.

``register`` adds them to the ``procam`` parser (procam.cli); ``add_train_arguments`` is the
one definition of train's flags, which ``python -m train`` parses too. Every flag that sets
a :class:`train.config.TrainConfig` field takes its help from that field's docstring.
torch is imported inside the commands only.
"""
from __future__ import annotations

import json

from gen.core.errors import ProcamError
from gen.core.serde import add_field_flag, flag_values
from gen.core.squarefit import SQUARE_CHECK_M, SQUARE_READER, SQUARE_READERS
from gen.core.geometry import FLAT_CHECK_PX, TAG_FRAME, TAG_FRAMES
from train.config import TrainConfig

TRAIN_FLAGS = ("data", "out", "backbone", "weights", "input", "tp_head", "tp_added_light", "tp_specular_clamp", "tp_prior", "tp_beta", "tp_size", "tp_span",
               "tp_coarse_span", "tp_echo",
               "tp_camera_fraction", "tp_camera_noise", "tp_camera_blur_px", "tp_camera_jpeg_min", "tp_camera_joint",
               "tp_light_level_max", "tp_veil_fraction",
               "tp_veil", "tp_glare_fraction", "tp_glare", "val_frames",
               "source", "epochs", "batch_size", "lr", "frames_per_epoch", "max_steps", "time_budget_min", "roi_size", "workers",
               "threads", "channels_last", "cpu_autocast", "scene_cache_mb", "seed", "val_fraction", "device")
"""The TrainConfig fields that have a flag (--data, --tp-size, ...), in help order."""


def add_train_arguments(p) -> None:
    """train's flags: --config, one per TRAIN_FLAGS field, --resume."""
    p.add_argument("--config", help="TOML with TrainConfig fields (top level or a [train] table)")
    for name in TRAIN_FLAGS:
        add_field_flag(p, TrainConfig, name)
    p.add_argument("--resume", action="store_true", help="continue RUN/last.pt exactly where it stopped")


def train_config_from_args(args) -> TrainConfig:
    """TrainConfig from an optional --config TOML ([train] table or top level), then flags."""
    import tomllib
    from pathlib import Path

    from gen.core.serde import from_dict

    data = {}
    if args.config:
        p = Path(args.config)
        if not p.is_file():
            raise ProcamError("--config", "no such file", str(p))
        data = tomllib.loads(p.read_text())
        data = data.get("train", data)
    data.update(flag_values(args, TRAIN_FLAGS))
    for need in ("data", "out"):
        if not data.get(need):
            raise ProcamError(f"--{need}", "is required (flag or config)")
    return from_dict(TrainConfig, data)


def run_train(args) -> int:
    from train.loop import train

    cfg = train_config_from_args(args)
    last = train(cfg, resume=args.resume)
    print(json.dumps({"run": cfg.out, **{k: round(v, 4) if isinstance(v, float) else v for k, v in last.items()}}))
    return 0


def run_predict(args) -> int:
    from train.predict import predict_image

    print(json.dumps(predict_image(args.model, args.image, tag_size_m=args.tag_size, device=args.device,
                                   ambient_path=args.ambient, rig_path=args.rig, tag_id=args.tag_id,
                                   square_check_m=args.square_check, square_reader=args.square_reader,
                                   flat_path=args.flat, flat_check_px=args.flat_check,
                                   tag_frame=args.tag_frame, sensor_noise=args.sensor_noise,
                                   frames=args.frames), indent=1))
    return 0


def register(sub) -> None:
    """Add train and predict to the subparsers ``sub``."""
    p = sub.add_parser("train", help="train the ResNet offset regressor")
    add_train_arguments(p)
    p.set_defaults(func=run_train)

    p = sub.add_parser("predict", help="predict the extrinsic correction for one camera image")
    p.add_argument("--model", required=True, help="checkpoint (RUN/best.pt)")
    p.add_argument("--image", required=True, help="camera image (sRGB PNG/JPEG)")
    p.add_argument("--tag-size", type=float, help="tag side (m), needed for roi and tagplane models (default 0.10)")
    p.add_argument("--ambient", help="tagplane models: the same view with the projector black")
    p.add_argument("--rig", help="tagplane models: JSON with K_cam (3x3) and T_proj_from_cam_believed (4x4) -> correction")
    p.add_argument("--tag-id", type=int, help="tag id to look for (default: any)")
    p.add_argument("--flat", help="tagplane models: the same view with the projector white; the tag's corners are "
                                  "then checked against the projector's light alone (gen.core.detect.find_tag_checked)")
    p.add_argument("--flat-check", type=float, default=FLAT_CHECK_PX,
                   help="with --flat: where the ambient's tag corners lie farther than this from the lit frame's "
                        f"(px, in x or y), the lit frame's are used (default {FLAT_CHECK_PX:g}; 0 = off)")
    p.add_argument("--tag-frame", default=TAG_FRAME, choices=list(TAG_FRAMES),
                   help="with --flat: lit takes the tag's corners from the projector's light alone wherever it "
                        "finds the tag; ambient, the ambient's, checked by --flat-check; fused, checked so and, "
                        "where the two agree, both frames' corners weighted by their fits' precision "
                        f"(gen.core.geometry.TAG_FRAME; default {TAG_FRAME})")
    p.add_argument("--sensor-noise", type=float, nargs=2, metavar=("SHOT", "READ"),
                   help="tagplane models: the camera's calibrated sensor noise at this exposure (std "
                        "sqrt(SHOT * x + READ**2) of a linear value x, full scale 1); the tag's images are then "
                        "read without the bias it leaves at black (gen.core.detect.SensorNoise; default: plain)")
    p.add_argument("--frames", type=int, default=1,
                   help="with --sensor-noise: camera frames averaged in each image (default 1)")
    p.add_argument("--square-check", type=float, default=SQUARE_CHECK_M,
                   help="tagplane models: where the network's fine displacement and the square fit's lie farther "
                        "apart than this (m), the fit's is given, with that distance as the expected error "
                        f"(gen.core.squarefit.SQUARE_CHECK_M; default {SQUARE_CHECK_M:g}; 0 = off)")
    p.add_argument("--square-reader", default=SQUARE_READER, choices=SQUARE_READERS,
                   help="tagplane models: the square check's fit: nominal (the drawn side, every pixel) or side "
                        "(the side searched, clipped pixels left out; gen.core.squarefit.SQUARE_READERS; "
                        f"default {SQUARE_READER})")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.set_defaults(func=run_predict)
