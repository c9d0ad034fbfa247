"""Prediction for a real rig: one image -> the correction, in metres and radians."""
from __future__ import annotations

import numpy as np
import torch

from gen.errors import ProcamError

from .config import resolve_device
from .data import to_tensor
from .model import load_checkpoint, model_from_checkpoint


class Predictor:
    """A loaded checkpoint with its own input pipeline. ``__call__(img, tag_size_m) -> (n,)``.

    Returns the correction (m, rad): ``believed ⊕ correction = true`` (DESIGN.md).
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
            from .loop import input_transform

            self.transform = input_transform(self.meta, train=False)
            self.transform_given = input_transform(self.meta, train=False, corners="label")  # e.g. from an ambient frame

    @torch.no_grad()
    def displacement(self, img_rgb: np.ndarray, ambient_rgb: np.ndarray, tag_corners_px: np.ndarray,
                     coarse: bool = False) -> tuple[np.ndarray, float, float]:
        """Tag-plane models: ``(d (2,), p_visible, sigma)``: the highlight's displacement from
        the tag's centre in the tag plane in tag sides (x right, y up), the probability that
        its centre is in the view, and the expected absolute error of ``d`` (tag sides).
        ``coarse``: the wider view (recovery step)."""
        from .tagplane import to_tensor6

        if not self.tagplane:
            raise ProcamError("--model", "is not a tag-plane model (input tagplane)", self.meta["input"])
        x = to_tensor6(self.inp.crop_pair(img_rgb, ambient_rgb, tag_corners_px, coarse))[None].to(self.device)
        o = self.model(x)[0].float().cpu().numpy().astype(np.float64)
        span = self.inp.coarse_span if coarse else self.inp.span
        return o[:2] / 100.0 * span, float(1.0 / (1.0 + np.exp(-o[2]))), float(np.exp(o[3]) / 100.0 * self.inp.span)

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


def predict_image(model_path, image_path, tag_size_m=None, device="auto") -> dict:
    from gen.io import read_image_rgb

    pred = Predictor(model_path, device)
    try:
        img = read_image_rgb(image_path)
    except ValueError:
        raise ProcamError("--image", "unreadable image", str(image_path)) from None
    if tag_size_m is None:
        tag_size_m = pred.meta.get("tag_size_m", 0.10)
    c = pred(img, tag_size_m)
    return {"correction": dict(zip(pred.axes, map(float, c))), "dof": pred.dof,
            "units": "m for x, y, z; rad for rx, ry, rz; camera frame",
            "convention": "believed ⊕ correction = true: move the believed projector centre by (x, y, z)",
            "model": str(model_path), "image": str(image_path)}



