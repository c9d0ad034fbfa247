"""The sim-to-real commands: ``procam pseudo-real``, ``import-real`` and ``twin``.

``register`` adds them to the ``procam`` parser (procam.cli). The gap report that compares
the domains is eval's (``procam gap``, eval.commands).
"""
from __future__ import annotations

import dataclasses
import time

from gen.commands import add_render_device, add_size_overrides, load_overridden
from gen.core.errors import ProcamError
from gen.core.serde import add_field_flag
from gen.core.spec import RenderSettings
from gen.sim2real.settings import DEFAULT_DIST, PseudoRealSettings


def run_pseudo_real(args) -> int:
    """A PROXY capture in the real format, from the held-out domain of configs/pseudo_real.toml."""
    from gen.sim2real.pseudo_real import make_pseudo_real

    cfg = load_overridden(args)
    dist = tuple(args.dist) if args.dist else DEFAULT_DIST
    if len(dist) not in (4, 5):
        raise ProcamError("--dist", "expects 4 or 5 OpenCV coefficients (k1 k2 p1 p2 [k3])", list(dist))
    st = PseudoRealSettings(sequences=args.sequences, seed=cfg.seed if args.seed is None else args.seed, dist=dist,
                            flat=args.flat, captures=args.captures)
    out = make_pseudo_real(cfg, args.out, st)
    print(f"wrote a PROXY capture (not real data): {out}")
    return 0


def run_import_real(args) -> int:
    from gen.sim2real.capture import import_real

    man = import_real(args.src, args.out)
    print(f"imported {man['counts']['frames']} frames in {man['counts']['sequences']} sequences -> {args.out}"
          + (" (PROXY capture)" if man["proxy"] else ""))
    return 0


def run_twin(args) -> int:
    from gen.config import load_config
    from gen.sim2real.twin import make_twin

    settings = load_config(args.config).render if args.config else RenderSettings()
    if args.samples is not None:
        if args.samples <= 0:
            raise ProcamError("--samples", "must be positive", args.samples)
        settings = dataclasses.replace(settings, samples=args.samples)
    if args.render_device:
        from gen.render import check_render_device

        check_render_device(args.render_device)
        settings = dataclasses.replace(settings, device=args.render_device)
    t0 = time.perf_counter()
    man = make_twin(args.real, args.out, settings)
    n = man["counts"]["frames"]
    print(f"{n} twin frames in {time.perf_counter() - t0:.1f} s -> {args.out}")
    return 0


def register(sub) -> None:
    """Add pseudo-real, import-real and twin to the subparsers ``sub``."""
    p = sub.add_parser("pseudo-real", help="render a PROXY capture in the real format from a held-out domain")
    p.add_argument("--config", default="configs/pseudo_real.toml", help="held-out domain config")
    p.add_argument("--out", required=True, help="capture folder (SRC for import-real)")
    add_field_flag(p, PseudoRealSettings, "sequences", default=PseudoRealSettings.sequences)
    add_field_flag(p, PseudoRealSettings, "seed", default_from="the config's seed")
    add_field_flag(p, PseudoRealSettings, "dist", metavar="K", default_from="a barrel webcam, k1 k2 p1 p2 [k3]")
    add_field_flag(p, PseudoRealSettings, "flat")
    add_field_flag(p, PseudoRealSettings, "captures", default=PseudoRealSettings.captures)
    add_size_overrides(p)
    p.set_defaults(func=run_pseudo_real)

    p = sub.add_parser("import-real", help="validate a real capture folder and write its normalized copy")
    p.add_argument("src", metavar="SRC", help="capture folder: capture.json, frames.csv, images (docs/capture_format.md)")
    p.add_argument("--out", required=True, help="normalized capture folder (REAL), must be new")
    p.set_defaults(func=run_import_real)

    p = sub.add_parser("twin", help="render the digital twin of every frame of an imported capture")
    p.add_argument("--real", required=True, help="imported capture (procam import-real output)")
    p.add_argument("--out", required=True, help="twin folder (TWIN), must be new; an interrupted run resumes")
    p.add_argument("--config", help="TOML whose [render] section sets Cycles (default: 32 samples, CPU)")
    add_field_flag(p, RenderSettings, "samples", default_from="the config's, else 32; one bases render per sequence")
    add_render_device(p)
    p.set_defaults(func=run_twin)
