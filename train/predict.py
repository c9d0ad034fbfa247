"""Prediction for a real rig: one image -> the correction, in metres and radians."""
from __future__ import annotations

import numpy as np
import torch

from gen.core.errors import ProcamError

from .config import resolve_device
from .data import InputTransform, to_tensor
from .model import load_checkpoint, model_from_checkpoint


class Predictor:
    """A loaded checkpoint with its own input pipeline. ``__call__(img, tag_size_m) -> (n,)``.

    Returns the correction (m, rad): ``believed ⊕ correction = true`` (docs/design.md, "Frames and sign conventions").
    """

    def __init__(self, path, device: str = "cpu"):
        ck = load_checkpoint(path)
        self.meta = ck["meta"]
        self.device = resolve_device(device)
        self.model = model_from_checkpoint(ck).to(self.device)
        self.axes = self.meta["axes"]
        self.tagplane = self.meta["input"] == "tagplane"
        if self.tagplane:
            from .tagplane import TagPlaneInput

            self.inp = TagPlaneInput.from_meta(self.meta)
        else:
            self.transform = InputTransform.from_meta(self.meta, train=False)
            self.transform_given = InputTransform.from_meta(self.meta, train=False, corners="label")  # e.g. from an ambient frame

    def tagplane_input(self, img_rgb: np.ndarray, ambient_rgb: np.ndarray, tag_corners_px: np.ndarray,
                       coarse: bool = False, tag: tuple[str, int] | None = None):
        """Tag-plane models: ``(x6 (S, S, 6) uint8, x (channels, S, S) float32 tensor)``: the
        rectified frame and ambient frame, and the network's input made from them (with the
        tag's cells when ``tag`` = (family, id) is given: gen.core.tagimage.tag_pattern)."""
        x6 = self.inp.crop_pair(img_rgb, ambient_rgb, tag_corners_px, coarse)
        return x6, self.inp.tensor(x6, self.inp.pattern(*(tag or (None, None)), coarse=coarse))

    @torch.no_grad()
    def displacement(self, img_rgb: np.ndarray, ambient_rgb: np.ndarray, tag_corners_px: np.ndarray,
                     coarse: bool = False, highlight_ratio: float = 1.0,
                     highlight_rgb=None, tag: tuple[str, int] | None = None,
                     inputs=None, square_check: float = 0.0, square_reader: str | None = None
                     ) -> tuple[np.ndarray, float, float]:
        """Tag-plane models: ``(d (2,), p_visible, sigma)``: the highlight's displacement from
        the tag's centre in the tag plane in tag sides (x right, y up), the probability that
        its centre is in the view, and the expected absolute error of ``d`` (tag sides): the
        network's own, or where clipped pixels hide part of the highlight's square (side
        ``highlight_ratio`` tag sides, colour ``highlight_rgb``) the larger shift they cause
        (:func:`train.tagplane.blind_shift`). ``coarse``: the wider view (recovery step).
        ``tag``: (family, id), so the added light knows the tag's ink and paper
        (gen.core.tagimage.tag_pattern; None: not known, the ambient as it is). ``inputs``: this
        view's :meth:`tagplane_input`, when the caller has it already. ``square_check`` > 0
        (tag sides; fine view, ``tag`` known): where the network's displacement and the square
        fit's (gen.core.squarefit.read_square, the highlight's known side over the tag's known
        cells) lie farther apart than this, the fit's is returned and sigma is at least their
        distance (docs/design.md, "The square check"); ``square_reader``: the fit
        (gen.core.squarefit.SQUARE_READERS; None: its default, SQUARE_READER)."""
        from .tagplane import blind_shift

        if not self.tagplane:
            raise ProcamError("--model", "is not a tag-plane model (input tagplane)", self.meta["input"])
        x6, x = inputs if inputs is not None else self.tagplane_input(img_rgb, ambient_rgb, tag_corners_px, coarse, tag)
        o = self.model(x[None].to(self.device), coarse=coarse)[0].float().cpu().numpy().astype(np.float64)
        span = self.inp.coarse_span if coarse else self.inp.span
        d = o[:2] / 100.0 * span
        sigma = max(float(np.exp(o[3]) / 100.0 * self.inp.span),
                    blind_shift(x6[..., :3], d, span, highlight_ratio, highlight_rgb))
        p = float(1.0 / (1.0 + np.exp(-o[2])))
        if square_check > 0 and not coarse and tag is not None:
            from gen.core.squarefit import SQUARE_READER, read_square

            d_sq = read_square(x6, self.inp.pattern(*tag).paper, span, highlight_ratio,
                               (1.0, 0.0, 0.0) if highlight_rgb is None else highlight_rgb,
                               square_reader or SQUARE_READER)
            gap = float(np.linalg.norm(d - d_sq))
            if gap > square_check:
                d, sigma = d_sq, max(sigma, gap)
        return d, p, sigma

    @property
    def dof(self) -> str:
        return self.meta["dof"]

    @torch.no_grad()
    def __call__(self, img_rgb: np.ndarray, tag_size_m: float, tag_id: int | None = None,
                 tag_corners_px: np.ndarray | None = None) -> np.ndarray:
        if self.tagplane:
            raise ProcamError("--model", "a tag-plane model predicts a displacement (Predictor.displacement), "
                                         "which needs the ambient frame and the rig's pose", "tagplane")
        row = {"tag_size_m": tag_size_m}
        if tag_id is not None:
            row["tag_id"] = tag_id
        if tag_corners_px is not None:
            row["tag_corners_px"] = np.asarray(tag_corners_px).tolist()
        tf = self.transform if tag_corners_px is None else self.transform_given
        x = to_tensor(tf(img_rgb, row))[None].to(self.device)
        return self.model(x)[0].float().cpu().numpy().astype(np.float64) / self.meta["label_scale"]


def _read(path, field):
    from gen.core.io import read_image_rgb

    try:
        return read_image_rgb(path)
    except (ValueError, FileNotFoundError, OSError):
        raise ProcamError(field, "unreadable image", str(path)) from None


def _rig_json(path) -> dict:
    """--rig: JSON with K_cam (3x3, px) and T_proj_from_cam_believed (4x4, m)."""
    import json
    from pathlib import Path

    try:
        d = json.loads(Path(path).read_text())
        K = np.asarray(d["K_cam"], float).reshape(3, 3)
        T = np.asarray(d["T_proj_from_cam_believed"], float).reshape(4, 4)
    except FileNotFoundError:
        raise ProcamError("--rig", "no such file", str(path)) from None
    except (ValueError, KeyError, TypeError):
        raise ProcamError("--rig", "needs JSON with K_cam (3x3) and T_proj_from_cam_believed (4x4)", str(path)) from None
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(T))):
        raise ProcamError("--rig", "K_cam and T_proj_from_cam_believed must be finite", str(path))
    return {"K": K, "T": T}


def predict_image(model_path, image_path, tag_size_m=None, device="auto", ambient_path=None, rig_path=None,
                  tag_id=None, tag_family="tag36h11", square_check_m: float | None = None,
                  square_reader: str | None = None, flat_path=None, flat_check_px: float | None = None,
                  tag_frame: str | None = None, sensor_noise: tuple[float, float] | None = None,
                  frames: int = 1) -> dict:
    """One image -> JSON-ready dict. Paper-formulation models: the correction. Tag-plane
    models (need ``ambient_path``, the same view with the projector black): the highlight's
    displacement in the tag plane (m), its visibility and the expected error; with
    ``rig_path`` (K_cam, believed T_proj_from_cam) also the correction, through the
    geometric Jacobian (gen.core.geometry.correction_from_displacement). ``square_check_m``:
    the fine view's square check (:meth:`Predictor.displacement`; m, 0 = off; None:
    gen.core.squarefit.SQUARE_CHECK_M), for a highlight the tag's size (red), with the fit
    ``square_reader`` (gen.core.squarefit.SQUARE_READERS; None: SQUARE_READER). ``flat_path``:
    the same view with the projector white, against which the ambient's tag corners are
    checked (gen.core.detect.find_tag_checked; ``flat_check_px`` px, None: FLAT_CHECK_PX, 0 = off),
    or with ``tag_frame`` "lit" (None: gen.core.geometry.TAG_FRAME) taken from the lit frame
    wherever it finds the tag, or with "fused" both frames' corners weighted by their fits'
    precision where they agree (gen.core.detect.fuse_corners). ``sensor_noise`` (shot, read: the camera's calibrated noise,
    gen.core.detect.SensorNoise; None: plain linearisation) with ``frames`` (camera frames
    averaged in each image): the tag's frames are read without the bias that noise leaves
    (gen.core.detect.unbiased_linear; docs/design.md, "The camera's noise floor")."""
    from gen.core.detect import SensorNoise
    from gen.core.geometry import FLAT_CHECK_PX, TAG_FRAME, TAG_FRAMES
    from gen.core.squarefit import SQUARE_CHECK_M, SQUARE_READER, reader_problem

    flat_check_px = FLAT_CHECK_PX if flat_check_px is None else flat_check_px
    if not flat_check_px >= 0:
        raise ProcamError("--flat-check", "must be >= 0 (px; 0 = off)", flat_check_px)
    tag_frame = TAG_FRAME if tag_frame is None else tag_frame
    if tag_frame not in TAG_FRAMES:
        raise ProcamError("--tag-frame", f"must be one of {', '.join(TAG_FRAMES)}", tag_frame)
    if not (isinstance(frames, int) and frames >= 1):
        raise ProcamError("--frames", "must be an integer >= 1", frames)
    noise = None
    if sensor_noise is not None:
        shot, read = (float(v) for v in sensor_noise)
        if not (shot >= 0 and read >= 0 and shot + read > 0):
            raise ProcamError("--sensor-noise", "must be SHOT READ, both >= 0 and not both 0 "
                              "(linear, full scale 1)", f"{shot:g} {read:g}")
        noise = SensorNoise(shot, read, frames)

    square_check_m = SQUARE_CHECK_M if square_check_m is None else square_check_m
    square_reader = SQUARE_READER if square_reader is None else square_reader
    if not square_check_m >= 0:
        raise ProcamError("--square-check", "must be >= 0 (m; 0 = off)", square_check_m)
    if reader_problem(square_reader):  # before the model loads: a bad flag costs nothing
        raise ProcamError("--square-reader", reader_problem(square_reader), square_reader)
    pred = Predictor(model_path, device)
    img = _read(image_path, "--image")
    tag_size_given = tag_size_m
    if tag_size_m is None:
        tag_size_m = pred.meta.get("tag_size_m", 0.10)
    if not pred.tagplane:
        c = pred(img, tag_size_m)
        return {"correction": dict(zip(pred.axes, map(float, c))), "dof": pred.dof,
                "units": "m for x, y, z; rad for rx, ry, rz; camera frame",
                "convention": "believed ⊕ correction = true: move the believed projector centre by (x, y, z)",
                "model": str(model_path), "image": str(image_path)}
    if ambient_path is None:
        raise ProcamError("--ambient", "is required for a tag-plane model (the same view, projector black)")
    amb = _read(ambient_path, "--ambient")
    if amb.shape != img.shape:
        raise ProcamError("--ambient", f"must have the image's size {img.shape[1]}x{img.shape[0]}",
                          f"{amb.shape[1]}x{amb.shape[0]}")
    from gen.core.detect import checked_corners, find_tag_detection, flat_field_frame, lit_frame_needed

    lit = None  # the tag in the projector's light alone
    if flat_path is not None:
        flat = _read(flat_path, "--flat")
        if flat.shape != img.shape:
            raise ProcamError("--flat", f"must have the image's size {img.shape[1]}x{img.shape[0]}",
                              f"{flat.shape[1]}x{flat.shape[0]}")
        lit = flat_field_frame(flat, amb, noise)
    fits = ({}, {}) if tag_frame == "fused" else (None, None)  # each frame's refinement fit (gen.core.detect.fuse_corners)
    det = find_tag_detection(amb, tag_family, tag_id, noise=noise, fit=fits[0])  # tag_id None: the first found, whose id tells its cells
    lit_det = (find_tag_detection(lit, tag_family, tag_id if det is None else det.tag_id, fit=fits[1])
               if lit is not None and lit_frame_needed(tag_frame, flat_check_px) else None)
    if det is None and lit_det is None:
        raise ProcamError("--ambient", "no AprilTag found in it" if tag_id is None else f"no AprilTag {tag_id} found in it",
                          str(ambient_path))
    tag_id = (det or lit_det).tag_id
    corners, source = checked_corners(None if det is None else det.corners_px,
                                      None if lit_det is None else lit_det.corners_px, flat_check_px, tag_frame,
                                      fits)
    out = {"model": str(model_path), "image": str(image_path), "ambient": str(ambient_path), "dof": pred.dof,
           "tag_family": tag_family, "tag_id": int(tag_id), "tag_corners_px": corners.tolist(), "tag_source": source}
    for view, coarse in (("fine", False), ("coarse", True)):
        d, p, sigma = pred.displacement(img, amb, corners, coarse=coarse, tag=(tag_family, tag_id),
                                        square_check=square_check_m / tag_size_m, square_reader=square_reader)
        out[view] = {"displacement_m": [float(v) * tag_size_m for v in d], "p_visible": p,
                     "expected_error_m": sigma * tag_size_m}
    out["units"] = "displacement of the highlight from the tag centre in the tag plane, m (tag frame: x right, y up)"
    use = "fine" if out["fine"]["p_visible"] >= 0.5 else "coarse" if out["coarse"]["p_visible"] >= 0.5 else None
    out["view_used"] = use
    if rig_path is not None and tag_size_given is None:
        raise ProcamError("--tag-size", "is required with --rig (the correction scales with the tag's size)")
    if rig_path is not None and use is not None:
        from gen.core.geometry import correction_from_displacement
        from gen.core.detect import tag_pose_from_corners

        rig = _rig_json(rig_path)
        c = correction_from_displacement(np.asarray(out[use]["displacement_m"]),
                                         tag_pose_from_corners(corners, rig["K"], tag_size_m), rig["T"], pred.axes)
        out["correction"] = dict(zip(pred.axes, map(float, c)))
        out["convention"] = "believed ⊕ correction = true: move the believed projector centre by (x, y, z), camera frame, m"
    return out
