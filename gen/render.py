"""The render entry of the generation layer: Cycles through blender_scenes, imported lazily.

``render_cycles_frame`` renders one frame of a spec with a given believed extrinsic;
``frame_labels`` gives the ground truth that goes with it.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from . import geometry as geo
from . import pattern as pat
from .io import read_exr
from .spec import RenderSettings, SceneSpec


def render_exr(spec: SceneSpec, emission: np.ndarray, settings: RenderSettings, exr_path,
               data_passes: bool = False) -> dict[str, np.ndarray]:
    """Render with Cycles and return the EXR's layers (see blender_scenes.render)."""
    import blender_scenes  # the only bpy importer, loaded on first use

    blender_scenes.render(spec, emission, settings, exr_path, data_passes=data_passes)
    return read_exr(exr_path)


def render_linear(spec: SceneSpec, emission: np.ndarray, settings: RenderSettings,
                  data_passes: bool = False) -> dict[str, np.ndarray]:
    """As :func:`render_exr`, through a temporary file that is removed afterwards."""
    with tempfile.TemporaryDirectory(prefix="procam_") as d:
        return render_exr(spec, emission, settings, Path(d) / "render.exr", data_passes)


def render_cycles_frame(spec: SceneSpec, settings: RenderSettings, T_proj_from_cam_believed: np.ndarray,
                        T_cam_from_tag: np.ndarray | None = None) -> np.ndarray:
    """A full Cycles render of the highlight placed with the believed extrinsic.

    Returns the linear Combined pass (H, W, 3) float32.
    """
    pattern = pat.highlight_pattern(spec, T_proj_from_cam_believed, T_cam_from_tag)
    layers = render_linear(spec, pat.projector_emission(spec.projector, pattern), settings)
    return layers["Combined"][..., :3]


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
