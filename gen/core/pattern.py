"""Highlight pattern and the geometry of where it lands (numpy/OpenCV, no bpy).

The pattern is computed with the *believed* extrinsic: the highlight square, centred on the
tag in the tag plane, is projected into the projector image with T_proj_from_cam_believed
and K_proj and rasterised with exact-area anti-aliasing. The physical light comes from the
*true* projector, so its corners land where the true projector's rays through those pixels
meet the tag plane (:func:`highlight_corners_px`).
"""
from __future__ import annotations

import cv2
import numpy as np

from gen.core import geometry as geo
from gen.core.spec import ProjectorSpec, SceneSpec

#: Supersampling per axis of the rasteriser; the coverage error is below 1/SS px.
SS = 8


def highlight_corners_tag(size_m: float) -> np.ndarray:
    """The highlight's corners (4, 3) in the tag frame (m), in aruco corner order."""
    return geo.square_corners(size_m)


def tag_corners_px(spec: SceneSpec) -> np.ndarray:
    """Ground-truth tag corners (4, 2) in the camera image (px), OpenCV aruco order."""
    X = geo.transform_points(spec.T_cam_from_tag, geo.square_corners(spec.tag.size_m))
    return geo.project(spec.camera.K, X)


def highlight_proj_corners(spec: SceneSpec, T_proj_from_cam_believed: np.ndarray,
                           T_cam_from_tag: np.ndarray) -> np.ndarray:
    """Where the pattern puts the highlight's corners in the projector image (4, 2) px."""
    X_cam = geo.transform_points(T_cam_from_tag, highlight_corners_tag(spec.highlight.size_m))
    return geo.project(spec.projector.K, geo.transform_points(T_proj_from_cam_believed, X_cam))


def proj_pixels_to_cam_px(spec: SceneSpec, uv_proj: np.ndarray,
                          T_world_from_plane: np.ndarray | None = None) -> np.ndarray:
    """Camera pixels (N, 2) where the *true* projector's pixels ``uv_proj`` (N, 2) land.

    The rays hit the z = 0 plane of ``T_world_from_plane`` (default: the tag plane).
    """
    plane = spec.tag.T if T_world_from_plane is None else T_world_from_plane
    T_w_p = spec.T_world_from_proj
    d_world = geo.backproject_rays(spec.projector.K, uv_proj) @ T_w_p[:3, :3].T
    X_world = geo.intersect_plane(T_w_p[:3, 3], d_world, plane)
    X_cam = geo.transform_points(geo.invert_T(spec.camera.T), X_world)
    return geo.project(spec.camera.K, X_cam)


def highlight_corners_px(spec: SceneSpec, T_proj_from_cam_believed: np.ndarray,
                         T_cam_from_tag: np.ndarray | None = None) -> np.ndarray:
    """Where the highlight's corners physically land, seen by the camera (4, 2) px.

    ``T_cam_from_tag`` is the tag pose the pattern was computed from (default: truth).
    """
    if T_cam_from_tag is None:
        T_cam_from_tag = spec.T_cam_from_tag
    uv_proj = highlight_proj_corners(spec, T_proj_from_cam_believed, T_cam_from_tag)
    return proj_pixels_to_cam_px(spec, uv_proj)


def rasterize_polygon(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Anti-aliased coverage (height, width) float32 in [0, 1] of a convex polygon.

    ``uv`` (N, 2) in OpenCV pixel coordinates (pixel i covers [i - 0.5, i + 0.5]). Each
    pixel's coverage is the fraction of its SS x SS sub-pixel centres inside every edge's
    half-plane (exact area to within 1/SS of an edge pixel).
    """
    out = np.zeros((height, width), np.float32)
    uv = np.asarray(uv, dtype=np.float64)
    x0 = int(max(np.floor(uv[:, 0].min()), 0))
    y0 = int(max(np.floor(uv[:, 1].min()), 0))
    x1 = int(min(np.ceil(uv[:, 0].max()) + 1, width))
    y1 = int(min(np.ceil(uv[:, 1].max()) + 1, height))
    if x1 <= x0 or y1 <= y0:
        return out
    area2 = np.sum(uv[:, 0] * np.roll(uv[:, 1], -1) - np.roll(uv[:, 0], -1) * uv[:, 1])
    a = uv
    b = np.roll(uv, -1, axis=0)
    n = np.stack([-(b[:, 1] - a[:, 1]), b[:, 0] - a[:, 0]], axis=1) * (1.0 if area2 > 0 else -1.0)
    n /= np.linalg.norm(n, axis=1, keepdims=True)  # inward unit normals
    c = -(n * a).sum(axis=1)

    def signed(X, Y):  # (E, ...) distance to each edge line, positive inside
        return n[:, 0, None] * X.ravel()[None] + n[:, 1, None] * Y.ravel()[None] + c[:, None]

    Y, X = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    d = signed(X, Y)
    cov = (d.min(axis=0) >= 0).astype(np.float32)
    # only pixels within half a diagonal of an edge need sub-pixel sampling
    band = np.flatnonzero((np.abs(d) < 0.7072).any(axis=0) & (d > -0.7072).all(axis=0))
    if band.size:
        sub = (np.arange(SS) + 0.5) / SS - 0.5
        sx, sy = np.meshgrid(sub, sub)
        BX = X.ravel()[band][:, None] + sx.ravel()[None]
        BY = Y.ravel()[band][:, None] + sy.ravel()[None]
        inside = (signed(BX, BY) >= 0).all(axis=0).reshape(band.size, SS * SS)
        cov[band] = inside.mean(axis=1)
    out[y0:y1, x0:x1] = cov.reshape(y1 - y0, x1 - x0)
    return out


def highlight_pattern(spec: SceneSpec, T_proj_from_cam_believed: np.ndarray,
                      T_cam_from_tag: np.ndarray | None = None) -> np.ndarray:
    """The projector image (H_p, W_p, 3) float32 in [0, 1]: the highlight on black.

    Pattern *values* (what is sent to the projector), before its response curve.
    """
    if T_cam_from_tag is None:
        T_cam_from_tag = spec.T_cam_from_tag
    p = spec.projector
    cov = rasterize_polygon(highlight_proj_corners(spec, T_proj_from_cam_believed, T_cam_from_tag), p.width, p.height)
    return cv2.merge([cov * np.float32(c) for c in spec.highlight.color])


def highlight_emission(spec: SceneSpec, T_proj_from_cam_believed: np.ndarray,
                       T_cam_from_tag: np.ndarray | None = None) -> np.ndarray:
    """What the projector emits for the highlight: :func:`highlight_pattern` through
    :func:`projector_emission` (H_p, W_p, 3) float32."""
    return projector_emission(spec.projector, highlight_pattern(spec, T_proj_from_cam_believed, T_cam_from_tag))


def highlight_support(spec: SceneSpec, T_proj_from_cam_believed: np.ndarray,
                      T_cam_from_tag: np.ndarray | None = None):
    """The projector-pixel box (u0, v0, u1, v1) outside which :func:`highlight_emission`
    is exactly 0, or None when it is nowhere 0 (a black level above 0). Lets the compositor
    resample only what the highlight can light."""
    p = spec.projector
    if p.black_level > 0.0:
        return None
    if T_cam_from_tag is None:
        T_cam_from_tag = spec.T_cam_from_tag
    uv = highlight_proj_corners(spec, T_proj_from_cam_believed, T_cam_from_tag)
    if not np.all(np.isfinite(uv)):
        return None
    r = 1.0 + (4.0 * p.blur_px if p.blur_px > 0 else 0.0)  # the polygon's pixels, the blur's reach
    return (float(uv[:, 0].min() - r), float(uv[:, 1].min() - r), float(uv[:, 0].max() + r), float(uv[:, 1].max() + r))


def projector_emission(proj: ProjectorSpec, pattern: np.ndarray) -> np.ndarray:
    """Pattern values -> emitted linear fraction (H_p, W_p[, C]) float32.

    Order: the blur first (Gaussian of ``blur_px`` projector px on the pattern values),
    then the black level and response: ``black + (1 - black) * v**gamma``. Both the Cycles
    renderer and the compositor go through this one function.

    Why blur before the response: ``blur_px`` stands for what gives a stripe's edge
    intermediate *values* before the response acts (the projector's scaler and keystone
    resampling, filtering of its input, a pattern that is not pixel-aligned), not for an
    optical spread of the emitted light. For binary patterns (0/1) the response alone
    changes nothing (0**g = 0, 1**g = 1), and a blur applied after it would give the same
    edges for every gamma, so gamma could not disturb Gray-code decoding at all, which is
    a known failure of real rigs. With this order an edge carries intermediate values v,
    which the response maps to v**gamma: a decoder that thresholds each pattern at the
    mid-grey (white + black) / 2 moves every edge towards the bright side (by 0.61 sigma
    at gamma 2.2: where Phi(x / sigma)**2.2 = 1/2), while a decoder that compares each
    pattern with its inverse stays exact (v**g and (1 - v)**g cross at v = 0.5 for every g).
    The order only matters when both ``blur_px > 0`` and ``gamma != 1``; the defaults are
    0 and 1.
    """
    v = np.asarray(pattern, np.float32)
    if v.min() < 0.0 or v.max() > 1.0:
        v = np.clip(v, 0.0, 1.0)
    if proj.black_level == 0.0 and proj.gamma == 1.0 and proj.blur_px == 0.0:
        return v  # an ideal projector: emitted = value
    if proj.blur_px > 0:
        v = cv2.GaussianBlur(v, (0, 0), proj.blur_px, borderType=cv2.BORDER_CONSTANT)
        if v.ndim < np.ndim(pattern):  # OpenCV drops a single channel axis
            v = v[..., None]
        v = np.clip(v, 0.0, 1.0)
    if proj.gamma != 1.0:
        v = v ** np.float32(proj.gamma)
    e = proj.black_level + (1.0 - proj.black_level) * v
    return e.astype(np.float32)
