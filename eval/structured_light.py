"""The classical reference: Gray-code structured-light calibration of the projector, simulated.

Moreno & Taubin's procam calibration (3DIMPVT 2012), reduced to what one view of the tag
plane can give, and rendered through the same transport path as the learned loop, so both
see the same scenes, noise and degradations:

1. Capture (:func:`capture`): OpenCV's ``cv2.structured_light.GrayCodePattern`` for the
   projector's resolution: for 1024 x 768, 10 column and 10 row bits, each as a pattern and
   its inverse (40 images, in OpenCV's order pattern, inverse, pattern, inverse, ...), plus
   the white and black images of ``getImagesForShadowMasks``: 42 images. Each is
   pattern -> :func:`gen.core.pattern.projector_emission` (black level, response, blur) ->
   ``FrameRenderer.frame_emission`` (a composite of the transport bases, milliseconds) ->
   the trial's camera pipeline (exposure, vignetting, blur, noise, JPEG), with the trial's
   noise generator. The ``threshold`` decoder needs only the 20 non-inverse patterns and
   white and black: 22 images.
2. Decode (:func:`decode`): camera pixels inside a disc of the table plane around the tag
   (``region_m``, default 0.4 m: about the whole table the camera sees; the table is the
   calibration plane, the tag gives its pose), lit and unshadowed (white - black above a
   threshold), each decoded with OpenCV's ``getProjPixel`` into the integer projector
   pixel. Two modes:

   * ``inverse`` (default, robust): each bit is pattern > inverse. Invariant to the
     projector's response: v**g and (1 - v)**g cross at v = 0.5 for every gamma g, and the
     black level cancels.
   * ``threshold`` (uncompensated, fewer images): each bit is pattern > mid-grey
     (white + black) / 2. Exact for a linear projector; with a gamma g and a blurred stripe
     edge (intermediate values) the edge moves to where v**g = 1/2, i.e. towards the
     bright side. ``gamma`` compensates it by thresholding at 0.5**gamma instead (the
     normalised level of a blurred edge's midpoint), when the response is known.

   The images are normalised per pixel, (I - black) / (white - black), in linear light
   before they are quantised to the 8-bit images ``getProjPixel`` takes.
3. Local homographies (:func:`local_homographies`): on a grid of camera pixels, a
   homography camera -> projector fitted (``cv2.findHomography``, RANSAC) to the decoded
   pixels of a small patch around each, evaluated at the grid point: sub-pixel projector
   coordinates (Moreno & Taubin's step; the decoded integers are quantised to 1 projector
   px).
4. 3D points: each grid pixel's camera ray meets the tag plane (``T_cam_from_tag``): the
   table plane is known from the tag pose, as the issue states. (Paper thickness, 0.1 mm,
   is ignored for the table around the paper.)
5. Extrinsic (:func:`solve_extrinsic`): ``cv2.solvePnPRansac`` (rejects pixels that break
   the plane hypothesis: distractors, their occlusions) then ``cv2.solvePnPRefineLM`` on
   the inliers, with the projector's K known and zero distortion: T_proj_from_cam directly.
6. Plane (``plane="refine"``, default; :func:`refine_with_plane`): a joint
   Levenberg-Marquardt of the extrinsic and the plane's tilt, the plane kept through the
   tag's centre. One 4-corner tag's pose is tilted by 0.1-0.2 degrees (detector and ECC
   at 700 px), and a tilted plane moves the far points by tilt x radius: the extrinsic
   comes out 1-2 mm off (``plane="tag"``). Two calibrated devices that see one plane fix
   its orientation themselves (the plane-induced homography); only the scale needs the
   tag, through its distance. This is what stereo calibration does with a board's pose.
   The orientation is only observable over a wide patch: with ``region_m=0.15`` the
   refined plane is worse than the tag's (measured 0.5-0.9 mm with the true tag pose),
   with 0.4 m it is 0.03-0.2 mm with the detector's.

The reported error is the RMS projector reprojection error of the inliers (px), as the
field reports it.

Intrinsics are not estimated. The camera -> projector map of one plane is a homography (8
numbers); a known plane leaves 2 of them for the intrinsics (Zhang's 2 constraints per
view: at most the focal length, with the principal point held, and badly conditioned over
one small tilted patch), and with the plane's tilt refined (step 6) those 2 go into the
tilt: none is left. The full K needs 3 or more plane orientations, which is why Moreno &
Taubin move the board. The projector's K is taken as known, like the camera's.

Every random draw comes from the generator passed in.
"""
from __future__ import annotations

import functools

import time
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from gen.core import geometry as geo
from gen.core.detect import linear_luma

DecodeMode = Literal["inverse", "threshold"]
DECODE_MODES = ("inverse", "threshold")


def _generator(width: int, height: int):
    """OpenCV's Gray-code object for a projector of ``width`` x ``height`` px (decoding needs
    only this; generating the 40 patterns costs ~0.2 s at 1024 x 768)."""
    return cv2.structured_light.GrayCodePattern.create(int(width), int(height))


@functools.lru_cache(maxsize=4)
def gray_code(width: int, height: int):
    """OpenCV's Gray-code generator for a projector of ``width`` x ``height`` px, and its
    patterns: (generator, tuple of (H, W) uint8 patterns in pattern/inverse pairs, white,
    black). Cached per resolution (every trial uses the same sequence); treat as read-only."""
    g = _generator(width, height)
    ok, patterns = g.generate()
    if not ok:
        raise RuntimeError("GrayCodePattern.generate failed")
    z = np.zeros((height, width), np.uint8)
    black, white = g.getImagesForShadowMasks(z.copy(), z.copy())
    return g, tuple(patterns), white, black


@dataclass
class Capture:
    """The camera's images of a structured-light sequence, linear luma (H, W) float32."""

    mode: DecodeMode
    patterns: list[np.ndarray]
    """Inverse mode: pattern, inverse, pattern, ... (OpenCV's order); threshold mode: the
    non-inverse patterns only."""
    white: np.ndarray
    black: np.ndarray
    render_s: float = 0.0
    """Seconds spent rendering (composites and camera pipeline)."""

    @property
    def n_images(self) -> int:
        return len(self.patterns) + 2


def capture(view, rig, mode: DecodeMode = "inverse") -> Capture:
    """Project the Gray-code sequence through ``rig`` (eval.rig.SimRig or a real rig with
    ``project_capture(pattern_u8) -> sRGB frame``) for the projector of ``view`` (an
    eval.rig.RigView: its resolution only)."""
    if mode not in DECODE_MODES:
        raise ValueError(f"mode: expected one of {DECODE_MODES}, got {mode!r}")
    t0 = time.perf_counter()
    p = view.projector
    _, patterns, white, black = gray_code(p.width, p.height)
    if mode == "threshold":
        patterns = patterns[0::2]

    def shot(pattern_u8):
        return linear_luma(rig.project_capture(pattern_u8))

    imgs = [shot(pt) for pt in patterns]
    w, b = shot(white), shot(black)
    return Capture(mode, imgs, w, b, time.perf_counter() - t0)


def region_mask(view, T_cam_from_tag: np.ndarray, radius_m: float, shape) -> np.ndarray:
    """Camera pixels (H, W) bool whose ray meets the tag plane within ``radius_m`` of the tag's centre."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    uv = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(float)
    X = geo.intersect_plane(np.zeros(3), geo.backproject_rays(view.camera.K, uv), T_cam_from_tag)
    d = np.linalg.norm(X - T_cam_from_tag[:3, 3], axis=1)
    return (d <= radius_m).reshape(h, w)  # NaN (no hit) compares False


@dataclass
class Decoded:
    cam_px: np.ndarray
    """(N, 2) int camera pixels (x, y) that decoded."""
    proj_px: np.ndarray
    """(N, 2) int projector pixels (x, y) getProjPixel assigned them."""
    shape: tuple[int, int]
    """Camera image (H, W)."""
    n_candidates: int = 0
    """Pixels in the region that were lit (before getProjPixel's own checks)."""


def decode(cap: Capture, view, mask: np.ndarray, gamma: float | None = None,
           shadow_threshold: float = 0.03, white_threshold: int = 4) -> Decoded:
    """Decode the camera -> projector correspondences of the pixels in ``mask``.

    ``shadow_threshold``: a pixel is lit when white - black exceeds this fraction of the
    region's 99th percentile of white - black and 0.005 (linear, full scale 1: about the
    camera's read noise at its worst). ``white_threshold``: getProjPixel's minimum |pattern - reference| on the
    normalised 8-bit images (of 255). ``gamma`` (threshold mode only): compensate a known
    projector gamma by thresholding at 0.5**gamma instead of 0.5.
    """
    p = view.projector
    g = _generator(p.width, p.height)
    g.setWhiteThreshold(int(white_threshold))
    contrast = cap.white - cap.black
    if not mask.any():
        return Decoded(np.zeros((0, 2), int), np.zeros((0, 2), int), mask.shape)
    hi = float(np.percentile(contrast[mask], 99))
    lit = mask & (contrast > max(shadow_threshold * hi, 5e-3))
    ys, xs = np.nonzero(lit)
    if len(xs) == 0:
        return Decoded(np.zeros((0, 2), int), np.zeros((0, 2), int), mask.shape)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    den = np.maximum(contrast[y0:y1, x0:x1], 1e-6)
    blk = cap.black[y0:y1, x0:x1]

    def norm_u8(img):
        return np.clip(np.rint((img[y0:y1, x0:x1] - blk) / den * 255.0), 0, 255).astype(np.uint8)

    if cap.mode == "inverse":
        imgs = [norm_u8(im) for im in cap.patterns]
    else:  # each pattern against the mid-grey, the same getProjPixel comparison
        level = 0.5 if gamma is None else 0.5 ** float(gamma)
        ref = np.full((y1 - y0, x1 - x0), np.uint8(np.clip(np.rint(level * 255.0), 0, 255)))
        imgs = []
        for im in cap.patterns:
            imgs += [norm_u8(im), ref]
    cam, proj = [], []
    for x, y in zip(xs - x0, ys - y0):
        err, pp = g.getProjPixel(imgs, int(x), int(y))
        if not err:
            cam.append((x + x0, y + y0))
            proj.append(pp)
    cam = np.array(cam, int).reshape(-1, 2)
    proj = np.array(proj, int).reshape(-1, 2)
    return Decoded(cam, proj, mask.shape, int(len(xs)))


def local_homographies(dec: Decoded, stride: int, half: int = 5, min_frac: float = 0.5,
                       ransac_px: float = 2.0):
    """Moreno & Taubin's local homographies on a grid of camera pixels.

    For every grid pixel (multiples of ``stride``) with enough decoded neighbours in the
    (2 half + 1)^2 patch around it (``min_frac`` of the patch), fit a
    homography camera -> projector to the patch's decoded pixels and evaluate it at the grid
    pixel. A patch needs half of its pixels to be RANSAC inliers (``ransac_px``), and the
    grid pixel's own decoded value to agree with the fit. Returns (cam (M, 2) float,
    proj (M, 2) float sub-pixel).
    """
    h, w = dec.shape
    lut = np.full((h, w, 2), -1, np.int64)
    lut[dec.cam_px[:, 1], dec.cam_px[:, 0]] = dec.proj_px
    ok = lut[..., 0] >= 0
    need = int(np.ceil(min_frac * (2 * half + 1) ** 2))
    # number of decoded pixels in each patch, from an integral image
    cnt = cv2.boxFilter(ok.astype(np.float32), -1, (2 * half + 1, 2 * half + 1), normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    gy, gx = np.mgrid[half:h - half:stride, half:w - half:stride]
    sel = ok[gy, gx] & (cnt[gy, gx] >= need - 0.5)
    out_c, out_p = [], []
    dy, dx = np.mgrid[-half:half + 1, -half:half + 1]
    for x, y in zip(gx[sel], gy[sel]):
        patch_ok = ok[y - half:y + half + 1, x - half:x + half + 1]
        src = np.stack([x + dx[patch_ok], y + dy[patch_ok]], axis=1).astype(np.float64)
        dst = lut[y - half:y + half + 1, x - half:x + half + 1][patch_ok].astype(np.float64)
        H, inl = cv2.findHomography(src, dst, cv2.RANSAC, ransac_px)
        if H is None or inl.sum() < max(8, 0.5 * len(src)):
            continue
        q = H @ np.array([x, y, 1.0])
        uv = q[:2] / q[2]
        if np.abs(uv - lut[y, x]).max() > ransac_px:  # the point itself is an outlier of its patch
            continue
        out_c.append((x, y))
        out_p.append(uv)
    return np.array(out_c, float).reshape(-1, 2), np.array(out_p, float).reshape(-1, 2)


def solve_extrinsic(X_cam: np.ndarray, uv_proj: np.ndarray, K_proj: np.ndarray, ransac_px: float = 1.5):
    """T_proj_from_cam from 3D points in the camera frame and their projector pixels.

    solvePnPRansac (planar-safe minimal solver inside), then Levenberg-Marquardt on the
    inliers; returns (T, inlier mask, RMS reprojection error of the inliers in px).
    """
    X = np.ascontiguousarray(X_cam, np.float64).reshape(-1, 1, 3)
    uv = np.ascontiguousarray(uv_proj, np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, K_proj, None, iterationsCount=200,
                                             reprojectionError=ransac_px, confidence=0.999,
                                             flags=cv2.SOLVEPNP_IPPE)
    if not ok or inl is None or len(inl) < 6:
        return None, None, float("nan")
    mask = np.zeros(len(X), bool)
    mask[inl.ravel()] = True
    for _ in range(2):
        rvec, tvec = cv2.solvePnPRefineLM(X[mask], uv[mask], K_proj, None, rvec, tvec)
        T = geo.make_T(geo.rotvec_to_R(rvec.ravel()), tvec.ravel())
        r = np.linalg.norm(geo.project(K_proj, geo.transform_points(T, X.reshape(-1, 3))) - uv.reshape(-1, 2), axis=1)
        if (r < ransac_px).sum() < 6:
            break
        mask = r < ransac_px
    rms = float(np.sqrt(np.mean(r[mask] ** 2)))
    return T, mask, rms


def _tilted_normal(R_tag: np.ndarray, ab) -> np.ndarray:
    n = R_tag @ np.array([ab[0], ab[1], 1.0])
    return n / np.linalg.norm(n)


def _lm(resid, p: np.ndarray, iters: int = 20, h: float = 1e-6) -> np.ndarray:
    """Levenberg-Marquardt with central-difference Jacobians (a few parameters, many residuals)."""
    r = resid(p)
    cost, lam = r @ r, 1e-3
    for _ in range(iters):
        J = np.stack([(resid(p + h * e) - resid(p - h * e)) / (2 * h) for e in np.eye(p.size)], axis=1)
        A, g = J.T @ J, J.T @ r
        while lam < 1e8:
            step = -np.linalg.solve(A + lam * np.diag(np.diag(A)), g)
            r_new = resid(p + step)
            if r_new @ r_new < cost:
                break
            lam *= 10
        else:
            break
        gain = cost - r_new @ r_new
        p, r, cost, lam = p + step, r_new, r_new @ r_new, lam * 0.3
        if gain <= 1e-12 * max(cost, 1e-12):
            break
    return p


def refine_with_plane(cam_px: np.ndarray, uv_proj: np.ndarray, K_cam: np.ndarray, K_proj: np.ndarray,
                      T_cam_from_tag: np.ndarray, T0: np.ndarray, inliers: np.ndarray, ransac_px: float = 1.5):
    """Joint Levenberg-Marquardt of the extrinsic (6) and the plane's orientation (2).

    The plane keeps passing through the tag's centre (its scale: one plane seen by two
    calibrated devices fixes everything but the scale, which the tag's distance gives);
    its normal starts at the tag's and is free to tilt, so the tilt error of the tag's pose
    (0.1-0.2 degrees with one 4-corner tag) does not enter the extrinsic. This is what
    stereo calibration does with a board's pose (Moreno & Taubin's last step): both
    devices' observations fix it. Fitted on ``inliers``, which are then re-selected on all
    points (residual < ``ransac_px``) and fitted once more. Returns (T_proj_from_cam,
    normal (3,), inlier mask, residuals of all points (M,) px).
    """
    c = T_cam_from_tag[:3, 3]
    R_tag = T_cam_from_tag[:3, :3]
    rays = geo.backproject_rays(K_cam, cam_px)
    uv = np.asarray(uv_proj, float)
    f, pp = np.array([K_proj[0, 0], K_proj[1, 1]]), K_proj[:2, 2]

    def errors(p, sel):
        n = _tilted_normal(R_tag, p[6:])
        X = rays[sel] * ((n @ c) / (rays[sel] @ n))[:, None]
        Xp = X @ geo.rotvec_to_R(p[:3]).T + p[3:6]
        return (Xp[:, :2] / Xp[:, 2:3]) * f + pp - uv[sel]

    p = np.concatenate([geo.R_to_rotvec(T0[:3, :3]), T0[:3, 3], [0.0, 0.0]])
    inl = np.asarray(inliers, bool)
    for _ in range(2):
        p = _lm(lambda q: errors(q, inl).ravel(), p)
        r = np.linalg.norm(errors(p, slice(None)), axis=1)
        if np.array_equal(r < ransac_px, inl) or (r < ransac_px).sum() < 6:
            break
        inl = r < ransac_px
    T = geo.make_T(geo.rotvec_to_R(p[:3]), p[3:6])
    return T, _tilted_normal(R_tag, p[6:]), inl, r


@dataclass
class Calibration:
    """One structured-light calibration: the result and what it cost."""

    T_proj_from_cam: np.ndarray | None
    """The recovered extrinsic; None when decoding or PnP failed."""
    rms_px: float
    """RMS projector reprojection error of the inliers (px)."""
    images: int
    """Images captured."""
    n_decoded: int = 0
    """Camera pixels decoded."""
    n_points: int = 0
    """Grid points with a local homography (PnP inputs)."""
    n_inliers: int = 0
    render_s: float = 0.0
    """Rendering seconds (composites and camera pipeline)."""
    decode_s: float = 0.0
    """Decoding and calibration seconds."""
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.T_proj_from_cam is not None


def calibrate(view, rig, T_cam_from_tag: np.ndarray,
              mode: DecodeMode = "inverse", gamma: float | None = None,
              plane: Literal["refine", "tag"] = "refine", region_m: float = 0.4, samples: int = 1500,
              half: int | None = None, min_points: int = 30) -> Calibration:
    """Capture, decode and solve: the projector extrinsic from one structured-light capture.

    ``mode``: the decoder (module doc); ``gamma``: threshold mode's known projector gamma
    (None: uncompensated). ``plane``: ``refine`` (default) fits the plane's tilt with the
    extrinsic, ``tag`` keeps the tag's plane. ``region_m``: radius of the disc of the tag
    plane that is decoded (m). ``samples``: about how many grid points get a local
    homography (the grid stride follows from the decoded area). ``half``: patch half-size
    (camera px), default max(4, stride). ``extra`` of the result holds, for ``refine``, the
    tag-plane solution of the same capture (``T_tag_plane``, ``rms_tag_plane_px``) and the
    refined plane's tilt from the tag's (``plane_tilt_rad``).
    """
    if plane not in ("refine", "tag"):
        raise ValueError(f"plane: expected 'refine' or 'tag', got {plane!r}")
    cap = capture(view, rig, mode)
    t0 = time.perf_counter()
    mask = region_mask(view, T_cam_from_tag, region_m, cap.white.shape)
    dec = decode(cap, view, mask, gamma=gamma)
    n_dec = len(dec.cam_px)
    res = Calibration(None, float("nan"), cap.n_images, n_dec, render_s=cap.render_s)
    if n_dec >= min_points:
        stride = max(1, int(round(np.sqrt(n_dec / samples))))
        cam, proj = local_homographies(dec, stride, half if half is not None else max(4, stride))
        res.n_points = len(cam)
        if len(cam) >= min_points:
            X = geo.intersect_plane(np.zeros(3), geo.backproject_rays(view.camera.K, cam), T_cam_from_tag)
            T, inl, rms = solve_extrinsic(X, proj, view.projector.K)
            if T is not None and plane == "refine":
                res.extra["T_tag_plane"], res.extra["rms_tag_plane_px"] = T, rms
                T, n, inl, r = refine_with_plane(cam, proj, view.camera.K, view.projector.K, T_cam_from_tag, T, inl)
                rms = float(np.sqrt(np.mean(r[inl] ** 2)))
                res.extra["plane_tilt_rad"] = float(np.arccos(np.clip(n @ T_cam_from_tag[:3, 2], -1, 1)))
            if T is not None:
                res.T_proj_from_cam, res.rms_px, res.n_inliers = T, rms, int(inl.sum())
    res.decode_s = time.perf_counter() - t0
    return res


class StructuredLightPolicy:
    """A one-shot policy for eval.closed_loop: one Gray-code capture recovers the extrinsic.

    It returns the full 6-DoF extrinsic it measures, whatever the dof being evaluated (a
    classical calibration does not know which axes were disturbed). When decoding fails
    (too few points) it returns None: the trial is lost (the images still count).
    ``history`` keeps each call's :class:`Calibration` (timings, reprojection error).
    """

    name = "structured-light"

    def __init__(self, dof: str, mode: DecodeMode = "inverse", gamma: float | None = None, **kw):
        self.dof, self.mode, self.gamma, self.kw = dof, mode, gamma, kw
        self.history: list[Calibration] = []

    def calibrate(self, view, rig, T_cam_from_tag):
        """-> (T_proj_from_cam or None when decoding failed, images used)."""
        c = calibrate(view, rig, T_cam_from_tag, self.mode, self.gamma, **self.kw)
        self.history.append(c)
        return (c.T_proj_from_cam if c.ok else None), c.images
