"""Digital twins of real frames: the synthetic replica of each, pair by pair.

For every sequence of an imported capture (gen.sim2real.capture): the same camera K and calibrated
extrinsic, the tag pose estimated from the real image (OpenCV's detector + ECC, the
corners import stored), the same offsets and highlight. The world is put in the tag's
frame (the tag at the origin on the table, z up). Appearance is fitted roughly from the
real image in two steps:

1. the table's albedo, from the ratio of table to paper pixels in the projector-black
   image (the same light falls on both, so it cancels; the paper is assumed to have the
   spec's default albedo 0.85);
2. after the one Cycles render of the bases, per-channel gains of the ambient and the
   projector basis by least squares in linear light over all of the sequence's frames
   (they absorb the light level, the projector's brightness, exposure and white balance).

Twin frames then are ``a ⊙ ambient + b ⊙ projector ⊙ pattern`` in linear light, through
the sRGB curve without noise. The twin folder has the normalized capture layout
(``procam-real/1``, ``kind: twin``), so every reader of real captures reads it too; each
row adds the twin's geometric highlight corners and the fitted appearance.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np

from gen.core import geometry as geo
from gen.sim2real.capture import REAL_FORMAT, Capture, load_real, require_new_out, write_manifest
from gen.core.errors import ProcamError

PAPER_ALBEDO = 0.85


def plane_points_px(T_cam_from_tag: np.ndarray, K: np.ndarray, half_in: float, half_out: float,
                    n: int = 24) -> np.ndarray:
    """Pixels (M, 2) of a square ring in the tag plane, |x|,|y| in [half_in, half_out] (m)."""
    g = np.linspace(-half_out, half_out, n)
    X, Y = np.meshgrid(g, g)
    keep = np.maximum(np.abs(X), np.abs(Y)) >= half_in
    P = np.stack([X[keep], Y[keep], np.zeros(keep.sum())], -1)
    return geo.project(K, geo.transform_points(T_cam_from_tag, P))


def _sample(lin: np.ndarray, uv: np.ndarray) -> np.ndarray:
    h, w = lin.shape[:2]
    ok = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    ij = np.round(uv[ok]).astype(int)
    return lin[ij[:, 1], ij[:, 0]]


def fit_table_color(reference_u8: np.ndarray, T_cam_from_tag: np.ndarray, K: np.ndarray, tag_size_m: float) -> tuple:
    """Table albedo (linear RGB) from a projector-black image: paper ring vs table ring."""
    from gen.core.camera_pipeline import srgb_to_linear

    lin = srgb_to_linear(reference_u8)
    s = tag_size_m
    paper = _sample(lin, plane_points_px(T_cam_from_tag, K, 0.54 * s, 0.6 * s))  # white margin is 0.5-0.625 s
    table = _sample(lin, plane_points_px(T_cam_from_tag, K, 1.0 * s, 2.5 * s))
    if len(paper) < 8 or len(table) < 8:
        raise ProcamError("twin", "the tag's surroundings are not in view; cannot fit the table colour")
    ratio = np.median(table, 0) / np.maximum(np.median(paper, 0), 1e-4)
    return tuple(float(v) for v in np.clip(PAPER_ALBEDO * ratio, 0.01, 0.95))


def twin_spec(cap: Capture, T_cam_from_tag: np.ndarray, table_color, seed: int = 0, base=None):
    """SceneSpec of the twin: world = the tag's frame on the table (z up)."""
    from gen.config import PAPER_HEIGHT_M, scene_from_config
    from gen.core.spec import CameraSpec, HighlightSpec, TableSpec, TagSpec, mat4

    base = base if base is not None else _base_config()
    ref = scene_from_config(base)
    T_world_from_tag = geo.make_T(np.eye(3), [0.0, 0.0, PAPER_HEIGHT_M])
    T_world_from_cam = T_world_from_tag @ geo.invert_T(T_cam_from_tag)
    K, Kp = cap.K_cam, cap.K_proj
    cam = CameraSpec(width=cap.camera_size[0], height=cap.camera_size[1], fx=float(K[0, 0]), fy=float(K[1, 1]),
                     cx=float(K[0, 2]), cy=float(K[1, 2]), T_world_from_cam=mat4(T_world_from_cam))
    proj = dataclasses.replace(ref.projector, width=cap.proj_size[0], height=cap.proj_size[1], fx=float(Kp[0, 0]),
                               fy=float(Kp[1, 1]), cx=float(Kp[0, 2]), cy=float(Kp[1, 2]),
                               T_proj_from_cam=mat4(cap.T_proj_from_cam))
    tag = TagSpec(family=cap.tag_family, tag_id=cap.tag_id, size_m=cap.tag_size_m, margin_m=cap.tag_size_m / 8.0,
                  T_world_from_tag=mat4(T_world_from_tag), paper_albedo=PAPER_ALBEDO)
    table = TableSpec(size_m=(4.0, 4.0), color=tuple(table_color), roughness=0.5, specular=0.5, texture="plain")
    # the lamps of the default scene are placed relative to its tag at the origin: keep them
    return dataclasses.replace(ref, camera=cam, projector=proj, tag=tag, table=table, distractors=(),
                               highlight=HighlightSpec(size_m=cap.highlight_size_m, color=tuple(cap.highlight_color)), seed=seed)


def _base_config():
    from gen.config import load_config

    return load_config(Path(__file__).resolve().parents[2] / "configs" / "default.toml")


def projector_light(compositor, emission: np.ndarray) -> np.ndarray:
    """The projector's part of a frame, projector basis ⊙ pattern (H, W, 3) linear, before gains."""
    return compositor.sample(emission) * compositor.bases.projector


def fit_gains(ambient: np.ndarray, projector_lights: list[np.ndarray], reals_u8: list[np.ndarray],
              max_px: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel (a, b) minimizing sum |real - (a ambient + b projector light)|^2, linear light.

    ``ambient`` (H, W, 3) is the ambient basis, ``projector_lights`` the frames'
    :func:`projector_light`. Pixels clipped in the real image (sRGB >= 250) or black are
    left out; up to ``max_px`` pixels per frame on a regular grid (deterministic)."""
    from gen.core.camera_pipeline import srgb_to_linear

    amb = ambient
    h, w = amb.shape[:2]
    step = max(1, int(np.sqrt(h * w / max_px)))
    A_all, P_all, R_all = [], [], []
    for P_full, real in zip(projector_lights, reals_u8):
        sl = (slice(0, h, step), slice(0, w, step))
        P = P_full[sl]
        R = srgb_to_linear(real)[sl]
        ok = np.all((real[sl] < 250) & (real[sl] > 2), axis=-1)
        A_all.append(amb[sl][ok])
        P_all.append(P[ok])
        R_all.append(R[ok])
    A, P, R = (np.concatenate(v).astype(np.float64) for v in (A_all, P_all, R_all))
    a, b = np.zeros(3), np.zeros(3)
    for c in range(3):
        M = np.stack([A[:, c], P[:, c]], -1)
        sol, *_ = np.linalg.lstsq(M, R[:, c], rcond=None)
        a[c], b[c] = max(sol[0], 0.0), max(sol[1], 0.0)
    return a, b


def twin_frame(ambient: np.ndarray, projector_light_: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sRGB uint8 twin frame: a ⊙ ambient + b ⊙ projector light, noise-free."""
    from gen.core.camera_pipeline import linear_to_srgb_u8

    return linear_to_srgb_u8(ambient * a.astype(np.float32) + projector_light_ * b.astype(np.float32))


def make_twin(real, out, settings, progress: bool = True, seed: int = 0) -> dict:
    """Render the twin of every frame of imported capture ``real`` into ``out``; returns the manifest.

    ``settings``: gen.core.spec.RenderSettings for the one Cycles render (bases) per sequence.
    Resumable: finished sequences are kept in ``out``'s hidden work folder.
    """
    from tqdm import tqdm

    from gen.core.detect import tag_pose_from_corners
    from gen.core.io import read_image_rgb, write_json, write_png, write_text
    from gen.core.pattern import highlight_corners_px, highlight_emission, projector_emission
    from gen.render import FrameRenderer

    real, out = Path(real), Path(out)
    cap, rows = load_real(real)
    require_new_out(out)
    work = out.parent / f".{out.name}.partial"
    work.mkdir(parents=True, exist_ok=True)  # kept across a kill: finished sequences are skipped
    seqs = list(dict.fromkeys(r["sequence"] for r in rows))
    for si, seq in enumerate(tqdm(seqs, desc="twin sequences", unit="seq", disable=not progress)):
        done = work / "sequences" / f"{si:03d}.jsonl"
        if done.exists():
            continue
        rs = sorted((r for r in rows if r["sequence"] == seq), key=lambda r: r["step"])
        reals = [read_image_rgb(real / r["frame"]) for r in rs]
        ref = read_image_rgb(real / rs[0]["ambient"]) if rs[0].get("ambient") else np.min(np.stack(reals), 0)
        corners = np.asarray(rs[0]["tag_corners_px"], float)
        T_cam_from_tag = tag_pose_from_corners(corners, cap.K_cam, cap.tag_size_m)
        table_color = fit_table_color(ref, T_cam_from_tag, cap.K_cam, cap.tag_size_m)
        spec = twin_spec(cap, T_cam_from_tag, table_color, seed=seed)
        fr = FrameRenderer(spec, settings, "transport")
        comp = fr.compositor  # the one Cycles render of this sequence
        Ts = [np.asarray(r["T_proj_from_cam_believed"], float) for r in rs]
        lights = [projector_light(comp, highlight_emission(spec, T_b, T_cam_from_tag)) for T_b in Ts]
        amb = comp.bases.ambient
        a, b = fit_gains(amb, lights, reals)
        out_rows = []
        for r, T_b, light in zip(rs, Ts, lights):
            rel = r["frame"]
            write_png(work / rel, twin_frame(amb, light, a, b))
            row = dict(r, twin={"highlight_corners_px": highlight_corners_px(spec, T_b, T_cam_from_tag).tolist(),
                                "T_cam_from_tag": T_cam_from_tag.tolist(), "table_color": list(table_color),
                                "ambient_gain": a.tolist(), "projector_gain": b.tolist()})
            out_rows.append(row)
        for key, level in (("ambient", 0.0), ("flat", 1.0), ("dark", 0.0)):  # the projector black, white, black
            if rs[0].get(key):
                full = np.full((spec.projector.height, spec.projector.width, 3), level, np.float32)
                write_png(work / rs[0][key],
                          twin_frame(amb, projector_light(comp, projector_emission(spec.projector, full)), a, b))
        write_text(work / "scenes" / f"{si:03d}.json", spec.to_json() + "\n")
        write_text(done, "".join(json.dumps(x) + "\n" for x in out_rows))  # last: marks the sequence done
    all_rows = []
    for si in range(len(seqs)):
        all_rows += [json.loads(l) for l in (work / "sequences" / f"{si:03d}.jsonl").read_text().splitlines()]
    shutil.rmtree(work / "sequences")
    write_json(work / "capture.json", cap.to_json_dict(REAL_FORMAT, kind="twin", twin_of=str(real.resolve()),
                                                       undistorted_from=[]))
    write_text(work / "frames.jsonl", "".join(json.dumps(x) + "\n" for x in all_rows))
    man = write_manifest(work, REAL_FORMAT, {"kind": "twin", "twin_of": str(real.resolve()), "proxy": cap.proxy,
                                             "render": dataclasses.asdict(settings), "seed": seed,
                                             "counts": {"sequences": len(seqs), "frames": len(all_rows)}})
    if out.exists():
        out.rmdir()
    work.rename(out)
    return man
