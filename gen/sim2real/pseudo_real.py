"""A pseudo-real capture: a PROXY for a real one, rendered from a held-out domain.

No real captures ship with procam, so tests and demos of the sim-to-real tools need a
stand-in. This writes a capture in the *real* format (gen.sim2real.capture, docs/capture_format.md)
from a domain that the training configs never draw: the materials, lighting, projector
response and camera noise of ``configs/pseudo_real.toml`` (a table pattern training does
not use, glossy paper and table, warm low-temperature lamps, a gamma/black-level/blurred
projector, strong sensor noise, heavy JPEG), plus lens distortion, which the renderer
itself never has. Everything it writes says PROXY; it is never real data.

It records the way a rig does (the paper's protocol): per sequence, one image with the
projector black (the ``ambient`` column) and, with ``PseudoRealSettings.flat`` (``--flat``),
for the tag in the projector's light, one with it white and one black again (the ``flat`` and ``dark`` columns, gen.core.geometry.FLAT_CAPTURES
looks averaged each, as the closed loop's lit frame: eval.closed_loop.lit_capture; the flat at
the brightest of FLAT_LEVELS that does not saturate), the tag pose from OpenCV's detector on
those (the ambient's corners, checked against the tag in the projector's light alone, or
that frame's: gen.sim2real.capture.lit_tag_corners; undistorted with the rig's K and
distortion), then one image per injected offset with the highlight placed using the
believed extrinsic and that tag pose. The
ground truth a real rig lacks goes to ``truth.jsonl`` (pinhole pixel coordinates), for
tests only.

Scene streams: ``SeedSequence(seed, spawn_key=(2, i))`` (datasets use ``(i,)``, eval
trials ``(1, i)``), so no pseudo-real scene is a training or eval scene.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
from pathlib import Path

import numpy as np

from gen.core import geometry as geo
from gen.core.errors import ProcamError
from gen.sim2real.capture import OFFSET_COLUMNS, PROXY_NOTE, SRC_FORMAT, Capture, distort
from gen.sim2real.settings import PseudoRealSettings

FLAT_LEVELS = (1.0, 0.5, 0.25, 0.125)
"""Projector levels tried for a sequence's ``flat`` image, brightest first (the first whose
frame clips at most FLAT_MAX_CLIPPED of its pixels is kept; the last one otherwise). A
flat image whose paper saturates moves the lit frame's corners towards the ink (docs/design.md,
"The tag in the projector's light"); the proxy's camera is not metered, and a white flat
saturated 37 % of one sequence's pixels."""
FLAT_MAX_CLIPPED = 1e-3
"""The largest fraction of a flat image's pixels at 255 in some channel that is kept."""


def proxy_rng(seed: int, i: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(2, i)))


def rig_tag_pose(amb_u8: np.ndarray, spec, K: np.ndarray, dist: np.ndarray, flat_u8: np.ndarray | None = None,
                 dark_u8: np.ndarray | None = None):
    """What the rig's software does: detect the tag in its (distorted) ambient image (with
    ``flat_u8`` and ``dark_u8``, the projector-white and -black images, as ``procam import-real`` does:
    gen.sim2real.capture.lit_tag_corners), undistort the corners, solve the pose. Returns
    (T_cam_from_tag, corners_px pinhole) or (None, None)."""
    import cv2

    from gen.core.detect import find_tag, tag_pose_from_corners
    from gen.sim2real.capture import lit_tag_corners

    if flat_u8 is None:
        c = find_tag(amb_u8, spec.tag.family, spec.tag.tag_id)  # as eval's rig finds it
    else:
        try:
            c = lit_tag_corners(amb_u8, flat_u8, spec.tag.family, spec.tag.tag_id, "pseudo-real", dark_u8)[0]
        except ProcamError:
            c = None
    if c is None:
        return None, None
    c_pin = cv2.undistortPoints(c.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    return tag_pose_from_corners(c_pin, K, spec.tag.size_m), c_pin


def _sequence(cfg, settings: PseudoRealSettings, i: int) -> tuple[list[dict], list[dict], dict]:
    """Render sequence ``i``: (frame rows, truth rows, {image name: sRGB uint8})."""
    from gen.core.camera_pipeline import capture
    from gen.core.geometry import FLAT_CAPTURES
    from gen.config import check_visibility, scene_from_config
    from gen.core.pattern import highlight_corners_px, projector_emission, tag_corners_px
    from gen.randomize import sample_config
    from gen.render import FrameRenderer
    from gen.core.draws import draw_offset

    rng = proxy_rng(settings.seed, i)
    seq = cfg.sequence
    dist = np.asarray(settings.dist, float)
    rig = scene_from_config(cfg)  # one rig: camera and projector fixed, as in the paper's captures
    black = projector_emission(rig.projector, np.zeros((rig.projector.height, rig.projector.width, 3), np.float32))
    white = np.ones((rig.projector.height, rig.projector.width, 3), np.float32)
    # what an operator does when the rig cannot see the tag or its detector cannot find it
    # (a glossy tag under a lamp's reflection): place the tag again, i.e. draw the scene again
    # from the same stream, so the capture stays a function of (seed, i)
    for _ in range(20):
        spec, pipe, factors = sample_config(cfg, rng)
        spec = dataclasses.replace(spec, camera=rig.camera,
                                   projector=dataclasses.replace(rig.projector, power_w=spec.projector.power_w))
        try:
            check_visibility(spec)
        except ProcamError:
            continue
        o0 = draw_offset(rng, seq.dof, seq.offset_range_m, seq.rot_range_rad)
        noise_rng = np.random.default_rng(rng.integers(0, 2**63 - 1))
        # the flat's own stream: the other frames' noise is as without it
        flat_rng = np.random.default_rng(rng.integers(0, 2**63 - 1)) if settings.flat else None
        fr = FrameRenderer(spec, cfg.render, "transport")
        K = spec.camera.K
        amb = capture(distort(fr.frame_emission(black), K, dist), pipe, noise_rng, settings.captures)
        flat = dark = None
        if settings.flat:
            def look(e):
                return capture(distort(fr.frame_emission(e), K, dist), pipe, flat_rng, FLAT_CAPTURES)

            for level in FLAT_LEVELS:  # as an operator would: the brightest flat that does not saturate
                flat = look(projector_emission(rig.projector, level * white))
                if float((flat >= 255).any(axis=2).mean()) <= FLAT_MAX_CLIPPED:
                    break
            dark = look(black)
        T_cam_from_tag, _ = rig_tag_pose(amb, spec, K, dist, flat, dark)
        if T_cam_from_tag is not None:
            break
    else:
        raise ProcamError("pseudo-real", f"sequence {i}: in 20 draws, no scene where the fixed rig sees the tag "
                                         "and its detector finds it")
    name = f"s{i:03d}"
    images = {f"images/{name}_ambient.png": amb}
    lit = {}
    if settings.flat:
        lit = {"flat": f"images/{name}_flat.png", "dark": f"images/{name}_dark.png"}
        images.update({lit["flat"]: flat, lit["dark"]: dark})
    rows, truth = [], []
    for k, off in enumerate(seq.offsets(o0)):
        T_b = geo.apply_offset(spec.projector.T, off)
        img = capture(distort(fr.frame(T_b, T_cam_from_tag), K, dist), pipe, noise_rng, settings.captures)
        rel = f"images/{name}_{k:02d}.png"
        images[rel] = img
        n = len(geo.DOF_AXES[seq.dof])
        rows.append({"image": rel, "sequence": name, "step": k, "offset": [float(v) for v in np.asarray(off)[:n]],
                     "ambient": f"images/{name}_ambient.png", **lit})
        truth.append({"image": rel, "sequence": name, "step": k, "proxy": True,
                      "highlight_corners_px": highlight_corners_px(spec, T_b, T_cam_from_tag).tolist(),
                      # where it would land had the rig's detector found the true pose
                      "highlight_corners_px_true_pose": highlight_corners_px(spec, T_b).tolist(),
                      "tag_corners_px": tag_corners_px(spec).tolist(),
                      "T_cam_from_tag_true": spec.T_cam_from_tag.tolist(),
                      "T_cam_from_tag_rig": T_cam_from_tag.tolist(),
                      "pixel_coordinates": "pinhole (undistorted) camera px", "factors": factors,
                      "spec": spec.to_dict()})
    return rows, truth, images


def make_pseudo_real(cfg, out, settings: PseudoRealSettings, progress: bool = True) -> Path:
    """Write a pseudo-real capture (real format, marked PROXY) to ``out``; resumable.

    Each finished sequence is kept under ``out/.sequences/`` so a rerun after a kill goes
    on from there; capture.json and frames.csv are written last.
    """
    from tqdm import tqdm

    from gen.core.io import write_json, write_png, write_text
    from gen.core.serde import raise_on_check
    from gen.core.versions import versions

    raise_on_check(settings)
    r = cfg.randomize
    for name in ("tag_id", "tag_size_m", "highlight_size_scale"):
        v = getattr(r, name)
        if r.enabled and v[0] != v[1]:
            raise ProcamError(f"randomize.{name}", "a capture has one tag and one highlight: give a fixed range [v, v]",
                              list(v))
    out = Path(out)
    if (out / "capture.json").exists():
        raise ProcamError("--out", "already holds a capture; choose a new folder", str(out))
    if out.exists() and any(out.iterdir()) and not (out / ".sequences" / "settings.json").exists():
        raise ProcamError("--out", "exists and is not an unfinished pseudo-real capture; choose a new folder", str(out))
    sp = out / ".sequences"
    key = {"seed": settings.seed, "dist": list(settings.dist), "config": cfg_to_dict(cfg),
           **({"flat": True} if settings.flat else {}),
           **({"captures": settings.captures} if settings.captures != 1 else {})}  # one frame: the key as before
    if (sp / "settings.json").exists():
        if json.loads((sp / "settings.json").read_text()) != json.loads(json.dumps(key)):
            raise ProcamError("--out", "holds an unfinished pseudo-real capture made with other settings; "
                                       "choose a new folder", str(out))
    else:
        write_json(sp / "settings.json", key)
    for i in tqdm(range(settings.sequences), desc="pseudo-real sequences", unit="seq", disable=not progress):
        marker = sp / f"s{i:03d}.json"
        if marker.exists():
            continue
        rows, truth, images = _sequence(cfg, settings, i)
        for rel, img in images.items():
            write_png(out / rel, img)
        write_json(marker, {"rows": rows, "truth": truth})  # written last: the sequence is done
    rows, truth = [], []
    for i in range(settings.sequences):
        d = json.loads((sp / f"s{i:03d}.json").read_text())
        rows += d["rows"]
        truth += d["truth"]
    from gen.core.spec import SceneSpec

    s0 = SceneSpec.from_dict(truth[0]["spec"])
    cap = Capture((s0.camera.width, s0.camera.height), s0.camera.K, np.asarray(settings.dist, float),
                  (s0.projector.width, s0.projector.height), s0.projector.K, s0.projector.T, s0.tag.family,
                  s0.tag.tag_id, s0.tag.size_m, s0.highlight.size_m, s0.highlight.color, cfg.sequence.dof, True,
                  settings.captures)
    d = cap.to_json_dict(SRC_FORMAT, note=PROXY_NOTE,
                         generator={"seed": settings.seed, "sequences": settings.sequences, "config": cfg_to_dict(cfg),
                                    "versions": versions()})
    axes = geo.DOF_AXES[cfg.sequence.dof]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    extra = ["flat", "dark"] if settings.flat else []
    w.writerow(["image", "sequence", "step", *[OFFSET_COLUMNS[a] for a in axes], "ambient", *extra])
    for r in rows:
        w.writerow([r["image"], r["sequence"], r["step"], *[repr(v) for v in r["offset"]], r["ambient"],
                    *[r[k] for k in extra]])
    write_text(out / "truth.jsonl", "".join(json.dumps({k: v for k, v in t.items() if k != "spec"}) + "\n" for t in truth))
    write_text(out / "PROXY.md", f"# {PROXY_NOTE}\n\nA stand-in for a real capture, made by `procam pseudo-real` "
                                 "from a held-out synthetic domain (configs/pseudo_real.toml). Do not report "
                                 "figures on it as real-world results. truth.jsonl holds the ground truth a "
                                 "real rig does not have.\n")
    write_text(out / "frames.csv", buf.getvalue())
    write_json(out / "capture.json", d)  # last: its presence marks the capture complete
    return out


def cfg_to_dict(cfg) -> dict:
    from gen.core.serde import to_dict

    return to_dict(cfg)
