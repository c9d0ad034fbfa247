"""Ground-truth labels of a frame (pure core)."""
from __future__ import annotations

import numpy as np

from . import geometry as geo
from . import pattern as pat
from .spec import SceneSpec


def frame_labels(spec: SceneSpec, T_proj_from_cam_believed: np.ndarray,
                 T_cam_from_tag: np.ndarray | None = None, dof: str = "xy") -> dict:
    """Ground truth of one frame, JSON-ready (units in the key names or DESIGN.md).

    ``offset`` = error of the believed extrinsic (believed = true ⊕ offset), ``label`` =
    the correction (believed ⊕ label = true), both over ``dof``'s axes, m and rad.
    """
    err = geo.extrinsic_error(T_proj_from_cam_believed, spec.projector.T)
    n = len(geo.DOF_AXES[dof])
    return {
        "dof": dof,
        "axes": list(geo.DOF_AXES[dof]),
        "offset": [float(v) for v in err[:n]],
        "label": [float(-v) for v in err[:n]],
        "offset_units": "m (x, y, z), rad (rx, ry, rz); camera frame",
        "K_cam": spec.camera.K.tolist(),
        "K_proj": spec.projector.K.tolist(),
        "proj_size": [spec.projector.width, spec.projector.height],
        "T_proj_from_cam_true": spec.projector.T.tolist(),
        "T_proj_from_cam_believed": np.asarray(T_proj_from_cam_believed).tolist(),
        "image_size": [spec.camera.width, spec.camera.height],
        "tag_family": spec.tag.family,
        "tag_id": spec.tag.tag_id,
        "tag_size_m": spec.tag.size_m,
        "highlight_size_m": spec.highlight.size_m,
        "highlight_color": list(spec.highlight.color),
        "tag_corners_px": pat.tag_corners_px(spec).tolist(),
        "highlight_corners_px": pat.highlight_corners_px(spec, T_proj_from_cam_believed, T_cam_from_tag).tolist(),
    }
