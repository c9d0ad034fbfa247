"""Policies of the closed loop: each maps a camera frame to a correction (m, rad).

All return the correction over the dof axes, ``believed ⊕ correction ≈ true``.
"""
from __future__ import annotations

import numpy as np

from gen.core import geometry as geo
from gen.core.geometry import correction_from_displacement
from gen.core.camera_pipeline import srgb_to_linear
from gen.core.detect import (highlight_corners, highlight_displacement, highlight_region, specular_free_ambient_frame,
                             tag_plane_points, tag_pose_from_corners)
from gen.core.tagimage import SPECULAR_CLAMP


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

    The highlight's strength is a ratio to the ambient, which a lamp's mirror image on a
    glossy tag raises under part of the highlight; as for the tag-plane model, the tag's own
    cells (the rig's family and id, placed by the detected corners) bound the ambient there
    to ``specular_clamp`` times its ink's or paper's level (gen.core.detect.
    specular_free_ambient_frame; 0 = off). docs/design.md, "Specular ambient".
    """

    name = "geometric"

    def __init__(self, dof: str, specular_clamp: float = SPECULAR_CLAMP):
        self.axes = geo.DOF_AXES[dof]
        self.specular_clamp = specular_clamp
        self._level = (None, None)  # ((ambient frame, corners), ambient level) of the last trial

    def ambient_level(self, ctx) -> np.ndarray | None:
        """(H, W, 3) linear: the ambient to divide by (the tag's level under a reflection), or
        None (no clamp); once per ambient frame and tag corners."""
        if self.specular_clamp <= 0 or ctx.ambient is None or ctx.tag_corners_px is None:
            return None
        key = (ctx.ambient, np.asarray(ctx.tag_corners_px, float).tobytes())  # holds the frame: its id stays its own
        if self._level[0] is None or self._level[0][0] is not key[0] or self._level[0][1] != key[1]:
            tag = ctx.rig.tag
            self._level = (key, specular_free_ambient_frame(srgb_to_linear(ctx.ambient), ctx.tag_corners_px,
                                                            tag.family, tag.tag_id, self.specular_clamp))
        return self._level[1]

    def __call__(self, ctx) -> np.ndarray | None:
        rig = ctx.rig
        tag_px = ctx.tag_corners_px
        level = self.ambient_level(ctx)
        hl = highlight_corners(ctx.image, tag_px, rig.highlight.color, ambient_rgb_u8=ctx.ambient, ambient_level=level)
        if hl is not None:
            d_tag = highlight_displacement(hl, tag_px, rig.tag.size_m)  # the target is (0, 0)
        else:
            # no clean quadrilateral (cut by the image's edge or an object): step towards the
            # centroid, in the tag plane, of the part that is in view; the next frames refine it
            seg = highlight_region(ctx.image, rig.highlight.color, ctx.ambient, level)
            if seg is None:
                return None  # nothing in view is lit by the highlight: lost
            ys, xs = np.nonzero(seg[1])
            d_tag = tag_plane_points(np.stack([xs, ys], axis=1), tag_px, rig.tag.size_m).mean(axis=0)
        return correction_from_displacement(d_tag, _tag_pose(ctx), ctx.T_believed, self.axes)


def _tag_pose(ctx) -> np.ndarray:
    """The Context's tag pose, or (when it has none) the pose of its detected corners."""
    if ctx.T_cam_from_tag is not None:
        return ctx.T_cam_from_tag
    return tag_pose_from_corners(ctx.tag_corners_px, ctx.rig.camera.K, ctx.rig.tag.size_m)


class ModelPolicy:
    """The trained network (train.predict.Predictor), in either formulation.

    Tag-plane models (docs/design.md#the-learned-corrector): the fine view's displacement,
    through :func:`correction_from_displacement`; when the network says the highlight is
    not in the fine view, one step from the coarse view; when it is in neither, lost (no
    small prediction, so no false stop). Paper-formulation models (``full``/``roi``): the
    predicted projector offset as it is."""

    name = "model"

    def __init__(self, predictor, name: str = "model", p_visible: float = 0.5, square_check_m: float = 0.0,
                 square_reader: str | None = None):
        self.predictor = predictor
        self.name = name
        self.p_visible = p_visible
        self.square_check_m = square_check_m
        """Tag-plane models: where the network's displacement and the square fit's lie farther
        apart than this (m, in the tag plane), the fit's is used and the stop is refused
        (train.predict.Predictor.displacement's ``square_check``); 0 = off."""
        self.square_reader = square_reader
        """The square check's fit (gen.core.squarefit.SQUARE_READERS; None: SQUARE_READER)."""
        self.axes = geo.DOF_AXES[predictor.dof]
        self.last_sigma_m: float | None = None
        """The network's expected absolute error of its last displacement (m; tag-plane models)."""

    def __call__(self, ctx) -> np.ndarray | None:
        tag = ctx.rig.tag
        self.last_sigma_m = None
        if self.predictor.tagplane:
            for coarse in (False, True):
                d, p, sigma = self.predictor.displacement(ctx.image, ctx.ambient, ctx.tag_corners_px, coarse=coarse,
                                                          highlight_ratio=ctx.rig.highlight.size_m / tag.size_m,
                                                          highlight_rgb=ctx.rig.highlight.color,
                                                          tag=(tag.family, tag.tag_id),
                                                          square_check=self.square_check_m / tag.size_m,
                                                          square_reader=self.square_reader)
                if p >= self.p_visible:  # rig-invariant: the trial's own dof
                    self.last_sigma_m = sigma * tag.size_m
                    return correction_from_displacement(d * tag.size_m, _tag_pose(ctx), ctx.T_believed,
                                                        geo.DOF_AXES[ctx.rig.dof])
            return None  # the highlight is in neither view: lost
        try:
            return self.predictor(ctx.image, tag.size_m, tag_id=tag.tag_id, tag_corners_px=ctx.tag_corners_px)
        except Exception as e:  # no tag found for the ROI
            from gen.core.errors import ProcamError

            if isinstance(e, ProcamError):
                return None
            raise
