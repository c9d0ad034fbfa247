"""Policies of the closed loop: each maps a camera frame to a correction (m, rad).

All return the correction over the dof axes, ``believed ⊕ correction ≈ true``.
"""
from __future__ import annotations

import numpy as np

from gen import geometry as geo
from gen.detect import highlight_corners, highlight_region, tag_pose_from_corners


class OraclePolicy:
    """The ground-truth correction: checks the loop itself."""

    name = "oracle"
    needs_truth = True
    """The only policy the loop hands the true extrinsic (``set_truth``, once per trial)."""

    def __init__(self, dof: str):
        self.n = len(geo.DOF_AXES[dof])
        self.T_true = None

    def set_truth(self, T_true: np.ndarray) -> None:
        self.T_true = np.array(T_true, float)

    def __call__(self, ctx) -> np.ndarray:
        return geo.extrinsic_error(self.T_true, ctx.T_believed)[: self.n]


class GeometricPolicy:
    """No learning: the highlight's offset from the tag, measured on the table.

    Detects the tag (cv2.aruco) and the highlight's corners (by colour), maps both into
    the tag plane with the homography the tag gives (the highlight is segmented against the
    trial's ambient frame, projector black, which a rig captures once), and converts the metric offset Δ of
    the highlight's centre into a projector-position correction c. With the believed
    projector ray r towards the tag and the plane normal n (camera frame), moving the
    projector centre by c moves the landing point by ``Δ = (I - r nᵀ / nᵀr) c``; c is the
    least-squares (minimum-norm) solution over the dof's translation axes. Rotations are
    not observable from one square and are left at 0 for 6dof.
    """

    name = "geometric"

    def __init__(self, dof: str):
        self.axes = geo.DOF_AXES[dof]

    def __call__(self, ctx) -> np.ndarray | None:
        import cv2

        rig = ctx.rig
        tag_px = ctx.tag_corners_px
        obj = geo.square_corners(rig.tag.size_m)[:, :2]
        H = cv2.getPerspectiveTransform(tag_px.astype(np.float32), obj.astype(np.float32))
        hl = highlight_corners(ctx.image, tag_px, rig.highlight.color, ambient_rgb_u8=ctx.ambient)
        if hl is not None:
            hl_tag = cv2.perspectiveTransform(hl.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
            d_tag = hl_tag.mean(axis=0)  # highlight centre in the tag plane; the target is (0, 0)
        else:
            # no clean quadrilateral (cut by the image's edge or an object): step towards the
            # centroid, in the tag plane, of the part that is in view; the next frames refine it
            seg = highlight_region(ctx.image, rig.highlight.color, ctx.ambient)
            if seg is None:
                return None  # nothing in view is lit by the highlight: lost
            ys, xs = np.nonzero(seg[1])
            pts = np.stack([xs, ys], axis=1).astype(np.float64).reshape(-1, 1, 2)
            d_tag = cv2.perspectiveTransform(pts, H).reshape(-1, 2).mean(axis=0)
        T_cam_from_tag = ctx.T_cam_from_tag
        if T_cam_from_tag is None:
            T_cam_from_tag = tag_pose_from_corners(tag_px, rig.camera.K, rig.tag.size_m)
        R = T_cam_from_tag[:3, :3]
        delta = R @ np.array([d_tag[0], d_tag[1], 0.0])
        n = R[:, 2]
        p_b = geo.proj_center_in_cam(ctx.T_believed)
        r = T_cam_from_tag[:3, 3] - p_b
        r /= np.linalg.norm(r)
        P = np.eye(3) - np.outer(r, n) / (n @ r)
        cols = [k for k, a in enumerate("xyz") if a in self.axes]
        c_sub, *_ = np.linalg.lstsq(P[:, cols], delta, rcond=None)
        out = np.zeros(len(self.axes))
        out[: len(cols)] = c_sub
        return out


class ModelPolicy:
    """The trained network (train.predict.Predictor)."""

    name = "model"

    def __init__(self, predictor):
        self.predictor = predictor

    def __call__(self, ctx) -> np.ndarray | None:
        tag = ctx.rig.tag
        try:
            return self.predictor(ctx.image, tag.size_m, tag_id=tag.tag_id, tag_corners_px=ctx.tag_corners_px)
        except Exception as e:  # no tag found for the ROI
            from gen.errors import ProcamError

            if isinstance(e, ProcamError):
                return None
            raise
