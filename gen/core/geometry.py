"""Rigid transforms, pinhole projection and the offset convention (numpy only).

Frames: every camera-like frame (camera, projector) uses OpenCV's convention: x right,
y down, z forward; pixel centres at integer coordinates. The world has z up, the table top
at z = 0. ``T_b_from_a`` (4x4, metres) maps homogeneous points from frame a to frame b.

Offset convention (docs/design.md, "Frames and sign conventions"): the believed projector pose, expressed in the camera frame,
is the true one perturbed by ``offset = (dp, dr)``:

    p_believed = p_true + dp                  (projector centre in the camera frame, m)
    R_believed = exp(dr) @ R_true             (R = R_cam_from_proj, dr a rotation vector, rad)

The label a model learns is the correction, ``label = -offset``, so that
``apply_correction(believed, label) == true`` exactly.
"""
from __future__ import annotations

import numpy as np

#: The most the tag's corners found in the ambient frame may lie from those found in the
#: projector-lit frame (px, in x or y at any corner) before the latter are used
#: (gen.core.detect.checked_corners; kept here so configs read it without OpenCV). Where
#: nothing drags them, the two agreed within 0.03-0.24 px on dev seed 300 (proxy, default),
#: while a lamp's reflection across a glossy tag drags the ambient's by 0.5-3 px; kept by
#: rule 7 on seed 400 (docs/design.md, "The tag in the projector's light").
FLAT_CHECK_PX = 0.3

#: Looks averaged into each frame that shows the tag in the projector's light: the closed
#: loop's projector-white and projector-black frames (eval.closed_loop.lit_capture) and the
#: pseudo-real proxy's ``flat`` image (gen.sim2real.pseudo_real), each taken once per trial
#: or sequence, as the ambient is; a difference of two frames carries both's noise.
FLAT_CAPTURES = 8

#: Where a rig with a frame of the tag in the projector's light alone takes the tag's corners
#: from: "ambient" (the ambient frame's, checked against the lit frame's by FLAT_CHECK_PX),
#: "lit" (the lit frame's wherever it finds the tag) or "fused" (checked as "ambient"; where
#: the two agree, both frames' corners weighted by their fits' precision,
#: gen.core.detect.fuse_corners). The default of eval.config.EvalConfig.
#: tag_frame, ``procam predict --tag-frame`` and ``procam import-real`` (a capture's flat
#: column). Rule 6 kept "ambient" over "lit" (the lit frame's corners everywhere made default
#: worse); rule 15 kept "fused" over "ambient" (docs/design.md, "The tag in the projector's
#: light", "Both frames, fused").
TAG_FRAME = "fused"
#: The values TAG_FRAME may take.
TAG_FRAMES = ("ambient", "lit", "fused")

#: Blender's camera/light frame (x right, y up, looks down -z) from OpenCV's (x right,
#: y down, z forward). The one place where the two conventions meet.
T_BLENDER_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])

DOF_AXES = {
    "xy": ("x", "y"),
    "xyz": ("x", "y", "z"),
    "6dof": ("x", "y", "z", "rx", "ry", "rz"),
}


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a 3-vector translation (m)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply 4x4 ``T`` to points ``X`` (N, 3) -> (N, 3)."""
    X = np.asarray(X, dtype=float).reshape(-1, 3)
    return X @ T[:3, :3].T + T[:3, 3]


def rotvec_to_R(r: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (3,) in radians -> 3x3 rotation."""
    r = np.asarray(r, dtype=float).reshape(3)
    th = float(np.linalg.norm(r))
    if th < 1e-12:
        K = skew(r)
        return np.eye(3) + K  # first order, exact to 1e-24
    k = r / th
    K = skew(k)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def R_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotvec_to_R` (3x3 -> (3,), radians), for angles below pi."""
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-8:
        return w / 2
    return w * th / (2 * np.sin(th))


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = np.asarray(v, dtype=float).reshape(3)
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def Rz(theta: float) -> np.ndarray:
    """Rotation about z by ``theta`` radians."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_from_cam`` of an OpenCV camera at ``eye`` (m) looking at ``target`` (m).

    The image's up (-y) leans towards world ``up``; looking along ``up`` itself, towards
    world +y.
    """
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


def K_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 pinhole intrinsics (px)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def project(K: np.ndarray, X_cam: np.ndarray) -> np.ndarray:
    """Pinhole projection of points (N, 3) in a camera frame (m) -> pixels (N, 2)."""
    X = np.asarray(X_cam, dtype=float).reshape(-1, 3)
    x = X @ np.asarray(K).T
    return x[:, :2] / x[:, 2:3]


def backproject_rays(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) -> ray directions (N, 3) with z = 1 in the camera frame."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    h = np.concatenate([uv, np.ones((len(uv), 1))], axis=1)
    return h @ np.linalg.inv(K).T


def intersect_plane(origin: np.ndarray, dirs: np.ndarray, T_frame_from_plane: np.ndarray) -> np.ndarray:
    """Intersect rays ``origin + s*dirs`` (all in one frame) with the z = 0 plane of a frame.

    ``T_frame_from_plane`` places the plane (its z = 0) in the rays' frame. Returns (N, 3)
    points in the rays' frame; NaN where a ray is parallel or the plane lies behind.
    """
    n = T_frame_from_plane[:3, 2]
    p0 = T_frame_from_plane[:3, 3]
    dirs = np.asarray(dirs, dtype=float).reshape(-1, 3)
    denom = dirs @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((p0 - origin) @ n) / denom
    s = np.where((np.abs(denom) > 1e-12) & (s > 0), s, np.nan)
    return origin + s[:, None] * dirs


def square_corners(size: float) -> np.ndarray:
    """Corners (4, 3) of a ``size`` x ``size`` square in its own z = 0 plane (m).

    Order is OpenCV's aruco/IPPE_SQUARE order: top-left, top-right, bottom-right,
    bottom-left, with the marker's +y as its top.
    """
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def proj_center_in_cam(T_proj_from_cam: np.ndarray) -> np.ndarray:
    """The projector's optical centre in the camera frame (3,), metres."""
    return invert_T(T_proj_from_cam)[:3, 3]


def apply_offset(T_proj_from_cam: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Perturb an extrinsic by an offset (see module doc).

    ``offset`` has 2 (x, y), 3 (x, y, z) or 6 (x, y, z in m; rx, ry, rz in rad) entries,
    all in the camera frame. Returns the new T_proj_from_cam.
    """
    o = np.zeros(6)
    off = np.asarray(offset, dtype=float).ravel()
    if off.size not in (2, 3, 6):
        raise ValueError(f"offset: expected 2, 3 or 6 values, got {off.size}")
    o[: off.size] = off
    T_cam_from_proj = invert_T(T_proj_from_cam)
    R = rotvec_to_R(o[3:]) @ T_cam_from_proj[:3, :3]
    p = T_cam_from_proj[:3, 3] + o[:3]
    return invert_T(make_T(R, p))


def apply_correction(T_proj_from_cam_believed: np.ndarray, correction: np.ndarray) -> np.ndarray:
    """``believed ⊕ correction``: the same operation as :func:`apply_offset`.

    With ``correction = -offset`` it returns the true extrinsic exactly.
    """
    return apply_offset(T_proj_from_cam_believed, correction)


def extrinsic_error(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """The offset (6,) that takes extrinsic ``T_b`` to ``T_a``: ``apply_offset(T_b, e) == T_a``.

    Translation in m (projector centre, camera frame), rotation vector in rad.
    """
    A, B = invert_T(T_a), invert_T(T_b)
    dp = A[:3, 3] - B[:3, 3]
    dr = R_to_rotvec(A[:3, :3] @ B[:3, :3].T)
    return np.concatenate([dp, dr])


def correction_from_displacement(d_tag_m: np.ndarray, T_cam_from_tag: np.ndarray, T_believed: np.ndarray,
                                 axes: str) -> np.ndarray:
    """The projector correction (len(axes),) (m; 0 for rotations) that moves the highlight by
    ``-d_tag_m``, its displacement in the tag plane (2,) m (tag frame).

    With the believed projector ray r towards the tag and the plane normal n (camera frame),
    moving the projector centre by c moves the landing point by ``Δ = (I - r nᵀ / nᵀr) c``;
    c is the least-squares (minimum-norm) solution over the dof's translation axes. One
    function for every policy that measures a displacement (geometric, tag-plane model)."""
    R = T_cam_from_tag[:3, :3]
    delta = R @ np.array([d_tag_m[0], d_tag_m[1], 0.0])
    n = R[:, 2]
    r = T_cam_from_tag[:3, 3] - proj_center_in_cam(T_believed)
    r /= np.linalg.norm(r)
    P = np.eye(3) - np.outer(r, n) / (n @ r)
    cols = [k for k, a in enumerate("xyz") if a in axes]
    c_sub, *_ = np.linalg.lstsq(P[:, cols], delta, rcond=None)
    out = np.zeros(len(axes))
    out[: len(cols)] = c_sub
    return out
