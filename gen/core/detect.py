"""Detectors a real rig would run: OpenCV's AprilTag detector and the highlight's corners.

Both take camera images and return corners (4, 2) in OpenCV pixel coordinates and aruco
corner order (top-left, top-right, bottom-right, bottom-left of the marker).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from gen.core import geometry as geo
from gen.core.geometry import FLAT_CHECK_PX, TAG_FRAMES
from gen.core.camera_pipeline import linear_to_srgb_u8, srgb_to_linear
from gen.core.tagimage import (SPECULAR_CLAMP, aruco_dictionary, specular_free_ambient, tag_marker, tag_pattern,
                               tag_plane_crop_matrix)


@dataclass(frozen=True)
class Detection:
    tag_id: int
    """Tag id."""
    corners_px: np.ndarray
    """(4, 2) float64 corners (px), aruco order."""


#: CORNER_REFINE_APRILTAG reports corners in AprilTag's pixel convention (pixel centres at
#: +0.5); subtracting this moves them to OpenCV's (centres at integers). Measured in
#: tests/test_render.py: without it the corners sit +0.4 px off in x and y.
APRILTAG_PIXEL_ORIGIN = 0.5


def cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of the cross product of 2-D vectors (..., 2) x (..., 2) (numpy 2 refuses 2-D np.cross)."""
    a, b = np.asarray(a), np.asarray(b)
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


#: Rec. 709 luminance weights of linear R, G, B.
LUMA_709 = np.array([0.2126, 0.7152, 0.0722], np.float32)


def linear_luma(image_rgb_u8: np.ndarray) -> np.ndarray:
    """Linear-light Rec. 709 luminance (H, W) float32 of an sRGB uint8 image."""
    return srgb_to_linear(image_rgb_u8) @ LUMA_709


@dataclass(frozen=True)
class SensorNoise:
    """The noise in an image from a camera whose sensor noise a rig calibrated at its locked
    exposure (a photon transfer curve): each frame's linear value x (full scale 1, before its
    8-bit sRGB encoding) carries noise of std sqrt(shot * x + read**2)
    (gen.core.camera_pipeline's model), and the image is the rounded mean of ``frames`` frames."""

    shot: float
    """Shot noise: variance per unit of linear signal (full scale 1)."""
    read: float
    """Read noise: std (linear, full scale 1)."""
    frames: int = 1
    """Camera frames averaged in the image (count)."""


#: :func:`unbiased_linear`'s design grid: true linear values (full scale 1) and their count.
RESPONSE_RANGE = (0.0, 1.0)
RESPONSE_STEPS = 1024


def _phi(z: np.ndarray) -> np.ndarray:
    """The standard normal CDF, elementwise (float64)."""
    return 0.5 * (1.0 + np.vectorize(math.erf, otypes=[np.float64])(np.asarray(z, np.float64) / math.sqrt(2.0)))


@functools.lru_cache(maxsize=64)
def _unbiased_lut(shot: float, read: float, frames: int) -> np.ndarray:
    """(256,) float64: the linear value to read for each 8-bit sRGB level k of a frame that is
    the rounded mean of ``frames`` noisy frames, chosen so that its expectation is the true
    value x: sum_k P(k | x) h(k) = x over :data:`RESPONSE_RANGE` (least squares, tied weakly to
    plain linearisation where a level is rare).

    One frame's level: x plus Gaussian noise of std sqrt(shot x + read**2), clipped to [0, 1],
    8-bit sRGB: P(k | x) from the normal CDF at the linear edges of level k. The mean of
    ``frames`` of them, rounded, is taken as normal with that level's mean and variance over
    ``frames`` (JPEG left out)."""
    x = np.linspace(*RESPONSE_RANGE, RESPONSE_STEPS)
    std = np.sqrt(shot * x + read ** 2)[:, None]
    k = np.arange(256, dtype=np.float64)
    plain = srgb_to_linear(np.arange(256, dtype=np.uint8)).astype(np.float64)
    lo = srgb_to_linear(np.clip((k - 0.5) / 255.0, 0, 1).astype(np.float32)).astype(np.float64)
    lo[0] = -np.inf
    hi = np.append(lo[1:], np.inf)
    P = _phi((hi[None] - x[:, None]) / std) - _phi((lo[None] - x[:, None]) / std)
    if frames > 1:
        m = P @ k
        sd = np.sqrt(np.clip(P @ k ** 2 - m ** 2, 1e-12, None) / frames)[:, None]
        e_hi = np.append(k[:-1] + 0.5, np.inf)[None]
        e_lo = np.insert(k[1:] - 0.5, 0, -np.inf)[None]
        P = _phi((e_hi - m[:, None]) / sd) - _phi((e_lo - m[:, None]) / sd)
    lam = 1e-3
    A = np.concatenate([P, lam * np.eye(256)])
    rhs = np.concatenate([x, lam * plain])
    return np.linalg.lstsq(A, rhs, rcond=None)[0]


def unbiased_linear(image_rgb_u8: np.ndarray, noise: SensorNoise | None) -> np.ndarray:
    """Linear light (H, W, 3) float32 of an sRGB uint8 frame (the rounded mean of
    ``noise.frames`` camera frames), read so that the camera's noise leaves no bias in it.

    Each frame's noisy value is clipped at black and encoded to 8 bits of sRGB before it is
    averaged, so the plain linearisation of a dark pixel reads brighter than its light (the
    clip) and that of a mid one darker (the encoding is concave): a level-dependent bias that
    no number of frames averages out, and that moves a blurred edge. On synthetic tags whose
    paper is at 0.055 of full scale (read noise 0.01) it made the tag look 9e-4 of its side
    larger over 8 frames (tests/test_detect.py; docs/design.md, "The camera's noise floor").
    Each 8-bit level is read through :func:`_unbiased_lut`, whose expectation is the true
    value; None, or a noiseless camera: plain :func:`srgb_to_linear`."""
    if noise is None or not noise.shot > 0 and not noise.read > 0:
        return srgb_to_linear(image_rgb_u8)
    lut = _unbiased_lut(float(noise.shot), float(noise.read), int(noise.frames)).astype(np.float32)
    return lut[np.asarray(image_rgb_u8, np.uint8)]


def linear_gray(image_rgb_u8: np.ndarray) -> np.ndarray:
    """sRGB uint8 -> linear-light grey uint8, stretched so the 99.5th percentile is 255.

    Edge fits on sRGB-encoded blur are pulled towards the dark side (the OETF is concave),
    which shrinks a black square: about 0.1 px here, a +3 mm depth bias at 1 m. In linear
    light a symmetric blur keeps the edge where it is.
    """
    lin = linear_luma(image_rgb_u8)
    hi = max(float(np.percentile(lin, 99.5)), 1e-4)
    return np.clip(lin * (255.0 / hi), 0, 255).astype(np.uint8)


def detect_tags(image_rgb: np.ndarray, family: str = "tag36h11", refine: str = "apriltag",
                linear: bool = True, until: Callable[[list[Detection]], bool] | None = None) -> list[Detection]:
    """Detect AprilTags in an (H, W, 3) uint8 sRGB image with cv2.aruco.

    ``refine``: "apriltag" (CORNER_REFINE_APRILTAG, edge fits, corrected to OpenCV's
    pixel origin), "subpix" (CORNER_REFINE_SUBPIX; biased on a tag's L-shaped corners,
    about 1 px here) or "none". ``linear``: detect on :func:`linear_gray` (default), adding
    the tags that only the sRGB grey shows. ``until``: when it holds for the linear grey's
    detections, those are returned without the sRGB pass (the same first detections, one
    detector run fewer).
    """
    srgb_gray = cv2.cvtColor(np.asarray(image_rgb), cv2.COLOR_RGB2GRAY)
    if linear:
        found = _detect(linear_gray(image_rgb), family, refine)
        if until is not None and until(found):
            return found
        have = {d.tag_id for d in found}
        # small or dark tags: the sRGB grey finds some that the linear one misses
        return found + [d for d in _detect(srgb_gray, family, refine) if d.tag_id not in have]
    return _detect(srgb_gray, family, refine)


def _detect(gray: np.ndarray, family: str, refine: str) -> list[Detection]:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = {
        "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
        "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
        "none": cv2.aruco.CORNER_REFINE_NONE,
    }[refine]
    if refine == "subpix":
        params.cornerRefinementWinSize = 3
        params.cornerRefinementMinAccuracy = 0.01
        params.cornerRefinementMaxIterations = 50
    det = cv2.aruco.ArucoDetector(aruco_dictionary(family), params)
    corners, ids, _ = det.detectMarkers(gray)
    if ids is None:
        return []
    shift = APRILTAG_PIXEL_ORIGIN if refine == "apriltag" else 0.0
    return [Detection(int(i), c.reshape(4, 2).astype(np.float64) - shift) for i, c in zip(ids.ravel(), corners)]


def tag_pose_from_corners(corners_px: np.ndarray, K: np.ndarray, size_m: float,
                          dist: np.ndarray | None = None) -> np.ndarray:
    """T_cam_from_tag (4x4, m) from detected corners with solvePnP(IPPE_SQUARE)."""
    obj = geo.square_corners(size_m).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, np.asarray(corners_px, np.float64), K,
                                  np.zeros(5) if dist is None else dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise RuntimeError("solvePnP failed")
    return geo.make_T(cv2.Rodrigues(rvec)[0], tvec.ravel())


def tag_depth_error(corners_px: np.ndarray, spec) -> tuple[float, float]:
    """(δz, b/Z): the depth error (m) of the tag pose found from ``corners_px`` (4, 2) px
    (IPPE, :func:`tag_pose_from_corners`) along the camera ray to the true tag centre, + is
    farther; and the ratio of the camera-projector baseline b to that distance Z, so that
    δz·b/Z (m) is what the error leaves in the closed loop's final error (docs/design.md,
    "The closed loop's error budget", term 2). ``spec`` (SceneSpec) gives the truth: for
    benchmarks and tests, never for a policy."""
    t_true = spec.T_cam_from_tag[:3, 3]
    Z = float(np.linalg.norm(t_true))
    t_est = tag_pose_from_corners(corners_px, spec.camera.K, spec.tag.size_m)[:3, 3]
    b = float(np.linalg.norm(geo.proj_center_in_cam(spec.projector.T)))
    return float((t_est - t_true) @ t_true) / Z, b / Z


def tag_pose_on_plane(corners_px: np.ndarray, K: np.ndarray, size_m: float,
                      plane_cam: tuple[np.ndarray, float]) -> np.ndarray:
    """T_cam_from_tag (4x4, m) of a tag lying on a known plane: its depth from the plane,
    not from its apparent size.

    ``plane_cam`` (n (3,), d): the table's plane in the camera frame, ``n · X = d`` (m), as a
    rig calibrates it once (a board lying on the table, e.g. the last view of the camera's
    own intrinsic calibration). The tag's centre is where the camera ray through its image,
    the crossing of the corners' diagonals (exact under perspective), meets the plane; its
    z axis is the plane's normal, on the side of the IPPE pose's; its x axis is the IPPE
    pose's, projected onto the plane. One tag seen by one camera gives its depth only from
    its size, so a corner fit that shrinks it by δs/s puts it δs/s · Z farther
    (docs/design.md, "The closed loop's error budget", term 2); here that term becomes the
    plane's own error. Corners (4, 2) px in aruco order; ``size_m`` the tag's side (m).
    """
    T = tag_pose_from_corners(corners_px, K, size_m)
    n = np.asarray(plane_cam[0], np.float64)
    n_norm = float(np.linalg.norm(n))
    if not n_norm > 0:
        raise ValueError("plane_cam: the normal must be non-zero")
    n, d = n / n_norm, float(plane_cam[1]) / n_norm
    h = np.c_[np.asarray(corners_px, np.float64), np.ones(4)]
    c = np.cross(np.cross(h[0], h[2]), np.cross(h[1], h[3]))  # the diagonals' crossing
    ray = geo.backproject_rays(K, c[:2] / c[2])[0]
    if abs(float(n @ ray)) < 1e-9:
        raise ValueError("plane_cam: the tag's ray is parallel to the plane")
    t = ray * d / float(n @ ray)
    z = n if float(n @ T[:3, 2]) >= 0 else -n
    x = T[:3, 0] - float(T[:3, 0] @ z) * z
    x /= np.linalg.norm(x)
    return geo.make_T(np.stack([x, np.cross(z, x), z], axis=1), t)


def tag_plane_points(points_px: np.ndarray, tag_corners_px: np.ndarray, tag_size_m: float) -> np.ndarray:
    """Image points (N, 2) px -> the tag plane (N, 2), metres in the tag's own frame (x right,
    y up, origin at its centre; :func:`gen.core.geometry.square_corners`), through the homography
    the tag's corners (4, 2, aruco order) give. Exact for points on the tag's plane."""
    obj = geo.square_corners(tag_size_m)[:, :2]
    H = cv2.getPerspectiveTransform(np.asarray(tag_corners_px, np.float32), obj.astype(np.float32))
    pts = np.asarray(points_px, np.float64).reshape(-1, 1, 2)
    return cv2.perspectiveTransform(pts, H.astype(np.float64)).reshape(-1, 2)


def highlight_displacement(highlight_corners_px: np.ndarray, tag_corners_px: np.ndarray,
                           tag_size_m: float) -> np.ndarray:
    """The highlight's displacement from the tag's centre in the tag plane (2,), metres: the
    mean of its corners mapped by :func:`tag_plane_points` (the target is (0, 0)). What the
    geometric baseline measures and the tag-plane network learns."""
    return tag_plane_points(highlight_corners_px, tag_corners_px, tag_size_m).mean(axis=0)


def _order_like(quad: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Cyclically shift ``quad`` (4, 2) so that its corners best match ``reference``'s order."""
    def angles(q):
        c = q.mean(axis=0)
        return np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0])
    a_ref = angles(reference)
    # Same winding as the reference
    def winding(q):
        return np.sign(cross2(q[1] - q[0], q[2] - q[1]))
    if winding(quad) != winding(reference):
        quad = quad[::-1]
    a = angles(quad)
    best = min(range(4), key=lambda k: np.sum(np.abs(np.angle(np.exp(1j * (np.roll(a, -k) - a_ref))))))
    return np.roll(quad, -best, axis=0)


def specular_free_ambient_frame(amb_lin: np.ndarray, corners_px: np.ndarray, family: str, tag_id: int,
                                clamp: float = SPECULAR_CLAMP) -> np.ndarray:
    """(H, W, 3) linear: a frame's ambient with a lamp's mirror image taken off the tag, by the
    tag-plane model's own rule (gen.core.tagimage.specular_free_ambient) laid on the frame.

    The tag's pattern (family, id) is placed by the homography of its corners (4, 2) px: the
    ambient is rectified to a view of 1.25 tag sides at about the frame's own resolution, the
    lower-quartile levels of ink and paper are read over the pattern's cores there, and in the
    frame every pixel the pattern knows (the black square and half a cell of margin) is read
    as at most ``clamp`` times its kind's level (paper's within 0.3 cell of paper, else ink's);
    the rest of the frame as it is. Cores the frame does not show (a tag at its edge) do not
    count towards the levels. ``clamp`` <= 0: ``amb_lin`` unchanged."""
    if clamp <= 0:
        return amb_lin
    c = np.asarray(corners_px, float)
    edge = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
    span = 1.25  # the known area reaches 0.5 + 0.5 / cells tag sides from the centre
    size = int(np.clip(round(edge * span), 32, 1024))
    pat = tag_pattern(family, int(tag_id), span, size)
    M = tag_plane_crop_matrix(c, span, size)  # crop px -> frame px
    H, W = amb_lin.shape[:2]
    crop = cv2.warpPerspective(amb_lin.astype(np.float32), M, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    seen = cv2.warpPerspective(np.ones((H, W), np.float32), M, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP) > 0.999
    pat = dataclasses.replace(pat, paper_core=pat.paper_core & seen, ink_core=pat.ink_core & seen)  # levels from the frame only
    level = specular_free_ambient(np.full_like(crop, np.inf), pat, clamp, levels_from=crop)  # (S, S, 3) clamp x level, inf unknown
    big = np.float32(np.finfo(np.float32).max)
    frame_level = cv2.warpPerspective(np.minimum(level, big), M, (W, H), flags=cv2.INTER_NEAREST,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=(float(big),) * 3)
    return np.minimum(amb_lin, frame_level.reshape(amb_lin.shape))


def redness(image_rgb_u8: np.ndarray, color=(1.0, 0.0, 0.0), ambient_rgb_u8: np.ndarray | None = None,
            ambient_level: np.ndarray | None = None) -> np.ndarray:
    """Albedo-invariant highlight strength (H, W) float32 from an sRGB uint8 image.

    In linear light, a neutral surface of albedo a under ambient A and highlight P in
    channel c gives I_c = a (A + P), I_other = a A; so I_c / I_other - 1 = P / A is the
    same on ink and paper, and linear in the highlight's pixel coverage. With a reference
    frame of the projector showing black (``ambient_rgb_u8``), I_c / I_ambient,c - 1 is
    used instead: it also cancels coloured surfaces (a table that is itself reddish). Where
    the ambient is darker than the frames' noise the ratio would be noise alone (a dark
    floor, ink, under strong sensor noise), so the denominator is at least 3 σ, σ being the
    noise of the frame difference measured where the highlight adds nothing: the other
    channels (robust σ, 1.4826 MAD). There the strength is the added light over the noise.
    ``ambient_level`` (H, W, 3) linear: the ambient to divide by instead of the reference
    frame's own (:func:`specular_free_ambient_frame`: the tag's level under a lamp's mirror
    image); the difference is still taken against ``ambient_rgb_u8``.
    """
    lin = srgb_to_linear(image_rgb_u8)
    c = int(np.argmax(color))
    others = [i for i in range(3) if i != c and color[i] < 0.5 * color[c]]
    if ambient_rgb_u8 is not None:
        amb_rgb = srgb_to_linear(ambient_rgb_u8)
        floor = 2e-3
        if others:
            d = (lin[..., others] - amb_rgb[..., others]).ravel()
            floor = max(floor, 3.0 * 1.4826 * float(np.median(np.abs(d - np.median(d)))))
        den = (amb_rgb if ambient_level is None else ambient_level)[..., c]
        return (lin[..., c] - amb_rgb[..., c]) / np.maximum(den, floor)
    denom = np.max(lin[..., others], axis=-1) if others else lin.mean(axis=-1)
    return lin[..., c] / np.maximum(denom, 2e-3) - 1.0


def highlight_region(image_rgb_u8: np.ndarray, color=(1.0, 0.0, 0.0),
                     ambient_rgb_u8: np.ndarray | None = None, ambient_level: np.ndarray | None = None):
    """(strength (H, W) float32, mask (H, W) bool of the highlight's largest piece), or None.

    The whole frame is segmented (:func:`redness`, against the ambient frame when given), so
    a highlight that lies partly on the paper and partly on the table, or is cut by an
    object, is still found; None only when nothing in view is lit by it. ``ambient_level``:
    as :func:`redness`."""
    s = cv2.medianBlur(redness(image_rgb_u8, color, ambient_rgb_u8, ambient_level).astype(np.float32), 3)
    # the pieces are chosen on a smoothed copy (σ 1 px: sensor noise averaged over ~6 px, so
    # noise specks do not outgrow a faint highlight); the strength returned, which corners
    # are fitted on, stays unsmoothed (smoothing moves an edge that lies on ink/paper)
    seg = cv2.GaussianBlur(s, (0, 0), 1.0)
    hi = np.percentile(seg, 99.5)
    if hi <= 0.2:
        return None
    mask = (seg > 0.5 * hi).astype(np.uint8)
    # one highlight can fall apart into pieces (over ink, paper and table its strength is
    # noisier where the ambient is dark): join pieces a few px apart before choosing one
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((7, 7), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask)
    if n < 2:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return s, lab == k


def highlight_corners(image_rgb_u8: np.ndarray, reference_corners: np.ndarray,
                      color=(1.0, 0.0, 0.0), upsample: int = 8,
                      ambient_rgb_u8: np.ndarray | None = None,
                      ambient_level: np.ndarray | None = None) -> np.ndarray | None:
    """Corners (4, 2) of the projected highlight quadrilateral, ordered like ``reference_corners``.

    The highlight strength (:func:`redness`) is thresholded at half of its robust
    maximum on an ``upsample``-times bilinear grid around the region; each side is a
    least-squares line through the contour points away from the corners, and the corners
    are the sides' intersections. Returns None when no quadrilateral is found.
    ``ambient_rgb_u8``: optional frame with the projector black, ``ambient_level`` the
    ambient to divide by (see :func:`redness`).
    """
    seg = highlight_region(image_rgb_u8, color, ambient_rgb_u8, ambient_level)
    if seg is None:
        return None
    s, comp = seg
    ys, xs = np.nonzero(comp)
    x, y, w, h = xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1
    pad = 4
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + w + pad, s.shape[1]), min(y + h + pad, s.shape[0])
    roi = s[y0:y1, x0:x1]
    # robust plateau level: median of the strong component's pixels
    level = float(np.median(s[comp]))
    big = cv2.resize(roi, ((x1 - x0) * upsample, (y1 - y0) * upsample), interpolation=cv2.INTER_LINEAR)
    # INTER_LINEAR's grid: big pixel j centre maps to roi coordinate (j + 0.5)/up - 0.5
    bm = (big > 0.5 * level).astype(np.uint8)
    bm = cv2.morphologyEx(bm, cv2.MORPH_CLOSE, np.ones((upsample * 3, upsample * 3), np.uint8))
    contours, _ = cv2.findContours(bm, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    cnt = max(contours, key=cv2.contourArea)
    hull = cv2.convexHull(cnt)
    quad = cv2.approxPolyDP(hull, 0.02 * cv2.arcLength(hull, True), True).reshape(-1, 2).astype(np.float64)
    if len(quad) != 4:
        return None
    pts = cnt.reshape(-1, 2).astype(np.float64)
    lines = []
    for i in range(4):
        a, b = quad[i], quad[(i + 1) % 4]
        d = b - a
        L = np.linalg.norm(d)
        t = (pts - a) @ d / L**2
        dist = np.abs(cross2(d / L, pts - a))
        sel = (t > 0.15) & (t < 0.85) & (dist < 2.0 * upsample)
        if sel.sum() < 5:
            return None
        vx, vy, px, py = cv2.fitLine(pts[sel].astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
        lines.append((np.array([px, py]), np.array([vx, vy])))
    corners = []
    for i in range(4):
        (p1, d1), (p2, d2) = lines[i - 1], lines[i]
        A = np.array([d1, -d2]).T
        s1, _ = np.linalg.solve(A, p2 - p1)
        corners.append(p1 + s1 * d1)
    corners = np.array(corners)
    corners = (corners + 0.5) / upsample - 0.5 + [x0, y0]
    return _order_like(corners, np.asarray(reference_corners, float))


def refine_corners_ecc(image_rgb_u8: np.ndarray, det: Detection, family: str = "tag36h11",
                       max_shift_px: float | None = None, max_shift_glare_px: float = 4.0,
                       mask_glare: bool = True, image_model: bool = True,
                       noise: SensorNoise | None = None, fit: dict | None = None) -> np.ndarray:
    """Sub-pixel tag corners from all of the tag's edges: ECC alignment of its own pattern.

    The tag's known bit pattern (with half a cell of white margin) is warped onto the image by
    the homography of the detected corners, and cv2.findTransformECC refines that
    homography over every pixel of the tag, in linear light (invariant to gain and
    offset). Where a specular reflection brightens part of the tag (:func:`glare_mask`),
    ECC runs again without those pixels (``mask_glare``).

    ``image_model`` (default): a sharp template against a blurred, unevenly lit tag is a
    biased fit, so the template is then made to look like the image (:func:`_fit_image_model`):
    the tag's illumination is fitted as an affine gain and offset across it and divided out,
    the optics' blur as a Gaussian whose σ maximises ECC's correlation, and ECC aligns the
    blurred template with the evened-out tag. Without it (the previous release's plain ECC) a
    blur of σ 1.1 px shrinks an 80 px tag by 7e-4 of its side (+0.9 mm of depth at 1.3 m), and
    a light fall-off of 30 % across it moves its corners by 0.3 px towards the dark side
    (tests/test_detect.py; docs/design.md, "The closed loop's error budget", term 2).

    Returns the refined (4, 2) corners, or the detected ones when ECC does not converge or
    moves a corner by more than ``max_shift_px`` (default a quarter of a cell and at least
    1 px: a homography that slips a whole cell is a wrong alignment, while the detector's own
    corners on a dark, noisy frame were measured up to 1.2 px off; ``max_shift_glare_px``
    with glare: the reflection drags the detector's own corners, by up to about 4 px on the
    pseudo-real domain's glossy tags). ``noise``: the camera's calibrated sensor noise; the
    fit then runs on :func:`unbiased_linear` light (None: plain linearisation). ``fit``: a
    dict that, with the image model, receives the final fit's ``residual`` (RMS of the tag's
    pixels about the fitted template, in units of the tag's black-to-white contrast),
    ``pixels`` (how many) and ``sigma_px`` (the blur), when the refined corners are returned:
    their precision goes as ``residual / sqrt(pixels)`` (:func:`fuse_corners`).
    """
    from gen.core.tagimage import CELLS

    cells = CELLS[family]
    c0 = np.asarray(det.corners_px, float)
    edge = float(np.mean(np.linalg.norm(c0 - np.roll(c0, -1, axis=0), axis=1)))
    if max_shift_px is None:
        max_shift_px = max(1.0, 0.25 * edge / cells)
    # the image model's blurred template is sampled twice as finely as the image
    ppc = int(np.clip(round((2 if image_model else 1) * edge / cells), 4, 32 if image_model else 16))
    marker = tag_marker(family, det.tag_id, ppc)
    m = max(ppc // 2, 2)  # half a cell of margin: the paper's own edge must stay outside
    tmpl = np.pad(marker, m, constant_values=255).astype(np.float32) / 255.0
    a, b = m - 0.5, m + cells * ppc - 0.5  # the black square's edges in template pixels
    sq = np.array([[a, a], [b, a], [b, b], [a, b]], np.float32)
    H0 = cv2.getPerspectiveTransform(sq, c0.astype(np.float32))
    # ECC on a crop around the tag keeps it fast
    x0, y0 = np.floor(c0.min(axis=0) - 3 * edge / cells).astype(int).clip(0)
    x1, y1 = np.ceil(c0.max(axis=0) + 3 * edge / cells).astype(int)
    crop = np.ascontiguousarray(unbiased_linear(np.asarray(image_rgb_u8)[y0:y1, x0:x1], noise) @ LUMA_709)
    T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    warp = (T @ H0).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6)
    glare = None
    try:
        _, warp = cv2.findTransformECC(tmpl, crop, warp, cv2.MOTION_HOMOGRAPHY, crit, None, 3)
        glare = glare_mask(crop, tmpl, warp) if mask_glare else None
        if glare is not None:
            max_shift_px = max_shift_glare_px  # a lamp's reflection on glossy paper: align on the rest of the tag
            _, warp = cv2.findTransformECC(tmpl, crop, warp, cv2.MOTION_HOMOGRAPHY, crit,
                                           (~glare).astype(np.uint8) * 255, 3)
    except cv2.error:
        return c0
    quality = {} if fit is not None and image_model else None  # only a caller that asks pays for the residual
    if image_model:
        warp = _fit_image_model(crop, tmpl, warp, ppc / (edge / cells), c0 - [x0, y0], edge, glare, crit, quality)
    H = np.linalg.inv(T) @ warp.astype(np.float64)
    c1 = cv2.perspectiveTransform(sq.reshape(-1, 1, 2).astype(np.float64), H).reshape(4, 2)
    if not np.all(np.isfinite(c1)) or np.abs(c1 - c0).max() > max_shift_px:
        return c0
    if quality:
        fit.update(quality)
    return c1


#: The image model's blur search (:func:`_fit_image_model`): Gaussian σ (camera px) between
#: these, by golden-section search in this many steps (the bracket shrinks to 1 % of itself).
BLUR_SEARCH_PX = (0.15, 3.0)
BLUR_SEARCH_STEPS = 10


def _fit_image_model(crop: np.ndarray, tmpl: np.ndarray, warp: np.ndarray, tmpl_per_px: float,
                     corners_crop: np.ndarray, edge_px: float, glare: np.ndarray | None, crit,
                     quality: dict | None = None) -> np.ndarray:
    """ECC's warp (3, 3; template px -> crop px) re-fitted with a model of the image.

    The tag is modelled as ``g(x) · (G_σ * template)(x) + o(x)`` over the crop (linear luma,
    (H, W)): g and o affine in the crop's coordinates (a light's fall-off, a broad sheen), G_σ
    a Gaussian of σ camera px (optics, pixel area, the renderer's filter). g and o are fitted
    by linear least squares under the current warp and divided out; σ is the one whose
    blurred template correlates best with the evened-out tag (golden-section search over
    :data:`BLUR_SEARCH_PX`); the warp is that σ's ECC alignment after a last photometric fit.
    These alignments run without ECC's own Gaussian pre-smoothing (``gaussFiltSize`` 1): the
    blur is modelled in the template, and a 3 × 3 pre-smoothing of a sharp template's fit
    was the largest single term of plain ECC's depth bias on Cycles frames (docs/design.md).
    ``tmpl_per_px``: template px per camera px. ``glare`` (H, W) bool: pixels left out.
    ``quality``: a dict that receives the final alignment's ``residual`` (RMS of the evened
    tag about ``a`` · template + ``b``, least squares over the tag's pixels, divided by ``a``:
    in units of the tag's contrast), ``pixels`` and ``sigma_px``, when every step succeeds.
    Returns ``warp`` unchanged when a fit fails (no positive gain, ECC does not converge).
    """
    h, w = crop.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    cx, cy = np.asarray(corners_crop, float).mean(axis=0)
    phi = np.stack([np.ones_like(xx), (xx - cx) / edge_px, (yy - cy) / edge_px], axis=-1)
    if glare is not None:
        # a reflection's soft tail reaches beyond the glare mask, and neither the affine light
        # nor the blur can explain it: leave out a rim as wide as the reflection itself
        r = max(int(np.ceil(np.sqrt(glare.sum() / np.pi))), 1)
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        glare = cv2.dilate(glare.astype(np.uint8), disk).astype(bool)
    ecc_mask = None if glare is None else (~glare).astype(np.uint8) * 255
    blurred: dict[float, np.ndarray] = {}

    def template(sigma: float) -> np.ndarray:
        if sigma * tmpl_per_px < 0.05:
            return tmpl
        if sigma not in blurred:
            blurred[sigma] = cv2.GaussianBlur(tmpl, (0, 0), sigma * tmpl_per_px, borderType=cv2.BORDER_REPLICATE)
        return blurred[sigma]

    def evened(sigma: float, wp: np.ndarray) -> np.ndarray | None:
        pred = cv2.warpPerspective(template(sigma), wp, (w, h), flags=cv2.INTER_LINEAR, borderValue=-1.0)
        use = pred >= 0
        if glare is not None:
            use &= ~glare
        A = np.concatenate([phi[use] * pred[use][:, None], phi[use]], axis=1)
        coef, *_ = np.linalg.lstsq(A, crop[use].astype(np.float64), rcond=None)
        g, o = phi @ coef[:3], phi @ coef[3:]
        if not np.all(g[pred >= 0] > 0):
            return None
        return np.ascontiguousarray(((crop - o) / np.where(g > 0, g, 1.0)).astype(np.float32))

    def align(sigma: float, image: np.ndarray, wp: np.ndarray) -> tuple[float, np.ndarray]:
        return cv2.findTransformECC(template(sigma), image, wp.copy(), cv2.MOTION_HOMOGRAPHY, crit, ecc_mask, 1)

    try:
        image = evened(0.0, warp)  # the sharp template's alignment is close enough to fit the light
        if image is None:
            return warp
        fits: dict[float, tuple[float, np.ndarray]] = {}

        def rho(sigma: float) -> float:
            if sigma not in fits:
                fits[sigma] = align(sigma, image, warp)
            return fits[sigma][0]

        lo, hi = BLUR_SEARCH_PX
        k = (np.sqrt(5.0) - 1.0) / 2.0
        p1, p2 = hi - k * (hi - lo), lo + k * (hi - lo)
        for _ in range(BLUR_SEARCH_STEPS):
            if rho(p1) > rho(p2):
                hi, p2 = p2, p1
                p1 = hi - k * (hi - lo)
            else:
                lo, p1 = p1, p2
                p2 = lo + k * (hi - lo)
        sigma = max(fits, key=lambda s: fits[s][0])
        image = evened(sigma, fits[sigma][1])
        if image is None:
            return fits[sigma][1]
        final = align(sigma, image, fits[sigma][1])[1]
        if quality is not None:
            pred = cv2.warpPerspective(template(sigma), final, (w, h), flags=cv2.INTER_LINEAR, borderValue=-1.0)
            use = pred >= 0
            if glare is not None:
                use &= ~glare
            A = np.stack([pred[use], np.ones(int(use.sum()), np.float32)], axis=1).astype(np.float64)
            (a, b), *_ = np.linalg.lstsq(A, image[use].astype(np.float64), rcond=None)
            if a > 0:
                r = image[use] - (a * pred[use] + b)
                quality.update(residual=float(np.sqrt(np.mean(r * r)) / a), pixels=int(use.sum()),
                               sigma_px=float(sigma))
        return final
    except cv2.error:
        return warp


def glare_mask(crop: np.ndarray, tmpl: np.ndarray, warp: np.ndarray, k: float = 0.5) -> np.ndarray | None:
    """Pixels of ``crop`` (linear luma, (H, W)) that a specular reflection brightened, or None.

    ``tmpl`` (h, w) is the tag's binary template in [0, 1] and ``warp`` (3, 3) maps template
    px to crop px (ECC's convention). The image is fitted as gain * template + offset over
    the tag; a blurred binary pattern stays between its black and white levels, so a pixel
    more than ``k`` * gain above white, or above black by that much deep inside an ink cell,
    is glare, where it forms a blob of at least 3 x 3 px (single pixels over the bar are
    noise). The mask is dilated by 2 px (a reflection's soft rim) and returned as bool
    (H, W) in crop px; None when no pixel qualifies, so a matte tag takes the plain path.
    """
    h, w = crop.shape
    pred = cv2.warpPerspective(tmpl, warp, (w, h), flags=cv2.INTER_LINEAR, borderValue=-1.0)
    inside = pred >= 0
    if inside.sum() < 16:
        return None
    A = np.stack([pred[inside], np.ones(int(inside.sum()), np.float32)], axis=1)
    (gain, off), *_ = np.linalg.lstsq(A, crop[inside], rcond=None)
    if not gain > 0:
        return None
    ink = cv2.erode((inside & (pred < 0.05)).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    bright = inside & (crop > off + gain * (1 + k))
    bright |= ink & (crop > off + gain * k)
    # a reflection is a blob; single pixels over the bar are sensor noise
    bright = cv2.morphologyEx(bright.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)
    if not bright.any():
        return None
    return cv2.dilate(bright.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2).astype(bool)


def _metered(lin: np.ndarray, q: float) -> list[np.ndarray]:
    """Linear light (H, W) scaled so its ``q``-th percentile is white, as uint8: linear, and
    encoded with the sRGB-like curve (more levels in the shadows)."""
    g = np.clip(lin * (255.0 / max(float(np.percentile(lin, q)), 1e-4)), 0, 255)
    return [np.round(g).astype(np.uint8), np.round(255.0 * (g / 255.0) ** (1 / 2.2)).astype(np.uint8)]


def _metered_grays(image_rgb_u8: np.ndarray) -> list[np.ndarray]:
    """Grey images (uint8) of one frame at the exposures a rig's auto-exposure could pick.

    The frame's linear luma is scaled so that a bright percentile (99.5, 97, 90) maps to
    white, each linear and encoded (:func:`_metered`): a dark frame then spreads its tag over
    the detector's thresholds instead of a few grey levels; a final CLAHE pass evens out a
    light fall-off across the tag."""
    lin = linear_luma(image_rgb_u8)
    out = [g for q in (99.5, 97.0, 90.0) for g in _metered(lin, q)]
    g = cv2.cvtColor(np.asarray(image_rgb_u8), cv2.COLOR_RGB2GRAY)
    out.append(cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(g))
    return out


def find_tag(image_rgb_u8: np.ndarray, family: str, tag_id: int | None, ecc: bool = True,
             scales: tuple[float, ...] = (1.0, 2.0, 0.5), mask_glare: bool = True,
             image_model: bool = True, channels: bool = True, max_shift_px: float | None = None,
             noise: SensorNoise | None = None, fit: dict | None = None) -> np.ndarray | None:
    """Corners (4, 2) px of tag ``tag_id`` (None: the first tag found) in an sRGB uint8 frame,
    as a rig finds it; or None. :func:`find_tag_detection`'s corners."""
    det = find_tag_detection(image_rgb_u8, family, tag_id, ecc=ecc, scales=scales, mask_glare=mask_glare,
                             image_model=image_model, channels=channels, max_shift_px=max_shift_px, noise=noise,
                             fit=fit)
    return None if det is None else det.corners_px


def find_tag_detection(image_rgb_u8: np.ndarray, family: str, tag_id: int | None, ecc: bool = True,
                       scales: tuple[float, ...] = (1.0, 2.0, 0.5), mask_glare: bool = True,
                       image_model: bool = True, channels: bool = True,
                       max_shift_px: float | None = None, noise: SensorNoise | None = None,
                       fit: dict | None = None) -> Detection | None:
    """Tag ``tag_id`` (None: the first tag found, whichever pass finds it) in an sRGB uint8
    frame as a rig finds it: its id and corners (4, 2) px; or None.

    Tries :func:`detect_tags` on the frame as it is, then metered exposures of it
    (:func:`_metered_grays`, made once), each at ``scales`` (2: small, far tags get cells of
    several pixels; 0.5: averaging beats noise in a dark room), and stops at the first that
    finds the tag. Last (``channels``), each colour channel alone (R, G, B of the linear frame,
    metered at the 99.5th percentile, at each scale): a glossy tag under a coloured lamp
    carries the lamp's colour where it reflects it, and that reflection, uneven across the
    tag, can drown the code in the luma while a channel the lamp is weak in still shows it
    (docs/design.md, "Tags under a coloured reflection"). A tag the luma finds is found
    exactly as before.
    Corners found at scale s map back by ``(x + 0.5) / s - 0.5`` (pixel centres at integers).
    ``ecc``: refine at full resolution with :func:`refine_corners_ecc`, on the luma whichever
    pass found the tag (``mask_glare``: without the pixels a reflection brightened;
    ``image_model``: against a template blurred and lit like the image; ``max_shift_px``: the
    most ECC may move a detected corner, default a quarter of a cell; ``noise``: the camera's
    calibrated sensor noise, whose bias ECC's light then leaves out, :func:`unbiased_linear`;
    ``fit``: receives the image model's fit quality, :func:`refine_corners_ecc`).
    """
    def hit(dets, s):
        for d in dets:
            if tag_id is None or d.tag_id == tag_id:
                return Detection(d.tag_id, (d.corners_px + 0.5) / s - 0.5)
        return None

    def tries():  # (scale, grey image), in the order they are tried
        grays = _metered_grays(image_rgb_u8)
        yield from ((s, g) for s in scales for g in grays)
        if channels:  # after every luma pass: a tag the luma finds is found as before
            lin = srgb_to_linear(image_rgb_u8)
            per_channel = [g for c in range(3) for g in _metered(lin[..., c], 99.5)]
            yield from ((s, g) for s in scales for g in per_channel)

    det = hit(detect_tags(image_rgb_u8, family, until=lambda dets: hit(dets, 1.0) is not None), 1.0)
    if det is None:
        for s, g in tries():
            if s != 1.0:
                g = cv2.resize(g, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC if s > 1 else cv2.INTER_AREA)
            det = hit(_detect(g, family, "apriltag"), s)
            if det is not None:
                break
    if det is None or not ecc:
        return det
    return Detection(det.tag_id, refine_corners_ecc(image_rgb_u8, det, family, max_shift_px=max_shift_px,
                                                    mask_glare=mask_glare, image_model=image_model,
                                                    noise=noise, fit=fit))


#: :func:`flat_field_frame` with a noise model: the linear level (full scale 1) its black is
#: lifted to, so the difference's noise around the ink is kept rather than clipped at 0 (which
#: lifts the ink's mean, the bias :func:`unbiased_linear` removes from each frame).
LIT_PEDESTAL = 0.05


def flat_field_frame(flat_rgb_u8: np.ndarray, dark_rgb_u8: np.ndarray, noise: SensorNoise | None = None) -> np.ndarray:
    """(H, W, 3) sRGB uint8: the scene in the projector's light alone.

    ``flat_rgb_u8`` is a frame with the projector showing white, ``dark_rgb_u8`` one with it
    black (both sRGB uint8, the same exposure; the ambient, or better several looks of it
    averaged, since the difference carries both's noise); their difference in linear light
    holds what the projector added and nothing the room lit or a glossy tag mirrored (the
    projector's own mirror image lies far from the tag: docs/design.md, "The tag's gloss, not
    the table's"). It is scaled so its 99.5th percentile is half of full scale: the tag's
    paper is among the brightest things the projector lights, and clipping it (the 99.5th
    percentile at full scale) moved the corners 0.2 px inwards, +1 mm of δz·b/Z
    (docs/design.md, "The tag in the projector's light").

    ``noise`` (the camera's calibrated sensor noise): each frame is linearised by
    :func:`unbiased_linear`, and the scaled difference is lifted by :data:`LIT_PEDESTAL` before
    it is clipped, so that neither frame's noise floor nor the difference's clip biases the
    ink's level (docs/design.md, "The camera's noise floor"). None: as before, bit for bit."""
    d = unbiased_linear(flat_rgb_u8, noise) - unbiased_linear(dark_rgb_u8, noise)
    s = float(np.quantile(d, 0.995))
    pedestal = 0.0 if noise is None else LIT_PEDESTAL
    return linear_to_srgb_u8(np.clip(pedestal + (0.5 * d / s if s > 0 else d), 0.0, None))


def fuse_corners(ambient_px: np.ndarray, lit_px: np.ndarray, ambient_fit: dict | None,
                 lit_fit: dict | None) -> np.ndarray:
    """(4, 2) px: the tag's corners from two frames that agree, each weighted by its
    refinement's precision (:func:`refine_corners_ecc`'s ``fit``: ``pixels / residual²``, the
    inverse of its corners' variance up to a factor both share, since both fit the same tag's
    pattern at the same resolution). A frame without a fit (its ECC did not converge, so its
    corners are the detector's own, which are coarser) gives way to the other; with neither,
    the ambient's."""
    def weight(fit):
        return fit["pixels"] / max(fit["residual"], 1e-6) ** 2 if fit and fit.get("pixels") else None

    wa, wl = weight(ambient_fit), weight(lit_fit)
    if wa is None or wl is None:
        return np.asarray(lit_px if wa is None and wl is not None else ambient_px, float)
    return (wa * np.asarray(ambient_px, float) + wl * np.asarray(lit_px, float)) / (wa + wl)


def lit_frame_needed(frame: str, check_px: float) -> bool:
    """Whether the tag is searched in the projector's light alone at all: for the check
    (``check_px`` > 0) or because ``frame`` (gen.core.geometry.TAG_FRAMES) takes it first."""
    return check_px > 0 or frame == "lit"


def checked_corners(ambient_px: np.ndarray | None, lit_px: np.ndarray | None,
                    check_px: float = FLAT_CHECK_PX, frame: str = "ambient",
                    fits: tuple[dict | None, dict | None] | None = None) -> tuple[np.ndarray | None, str]:
    """``(corners (4, 2) px or None, source)`` from the tag's corners found in the ambient frame
    and in the projector's light alone (either None where that frame misses it), by ``frame``
    (gen.core.geometry.TAG_FRAMES; the closed loop's is EvalConfig.tag_frame):

    - ``"ambient"``: the ambient's (``"ambient"``) unless the lit frame's lie farther than
      ``check_px`` from them in x or y at some corner, or the ambient missed the tag: then the
      lit frame's (``"flat"``). ``check_px`` 0: the ambient's alone.
    - ``"fused"``: as ``"ambient"``, but where the check passes the two frames' corners are
      two measurements of the same corners, fused by :func:`fuse_corners` with ``fits`` (the
      ambient's and the lit frame's refinement fits, :func:`refine_corners_ecc`'s ``fit``;
      source ``"fused"``). Without fits, or ``check_px`` 0, as ``"ambient"``.
    - ``"lit"``: the lit frame's wherever it found the tag, the ambient's elsewhere
      (``check_px`` unused).

    Neither frame: ``(None, "none")``."""
    if not check_px >= 0:
        raise ValueError(f"check_px: must be >= 0 (px; 0 = off), got {check_px}")
    if frame not in TAG_FRAMES:
        raise ValueError(f"frame: must be one of {', '.join(TAG_FRAMES)}, got {frame!r}")
    if lit_px is not None and (frame == "lit" or check_px > 0 and (
            ambient_px is None or float(np.abs(ambient_px - lit_px).max()) > check_px)):
        return lit_px, "flat"
    if (frame == "fused" and fits is not None and any(fits) and ambient_px is not None and lit_px is not None
            and check_px > 0):
        return fuse_corners(ambient_px, lit_px, *fits), "fused"
    return ambient_px, "ambient" if ambient_px is not None else "none"


def find_tag_checked(ambient_rgb_u8: np.ndarray, lit_rgb_u8: np.ndarray | None, family: str,
                     tag_id: int | None, check_px: float = FLAT_CHECK_PX, frame: str = "ambient",
                     noise: SensorNoise | None = None, **kw) -> tuple[np.ndarray | None, str]:
    """``(corners (4, 2) px or None, source)``: the tag found in the ambient frame, checked
    against the same tag found in the projector's light alone (``lit_rgb_u8``, a
    :func:`flat_field_frame`), or taken from it, or both fused, by :func:`checked_corners`
    with ``frame`` (gen.core.geometry.TAG_FRAMES; ``"fused"``: each frame's refinement reports
    its fit, so the two are weighted by their precision, :func:`fuse_corners`).

    Each frame's corners come from :func:`find_tag` (``kw``: its options); the lit frame is
    searched only when there is one and :func:`lit_frame_needed`. A lamp's reflection
    across a glossy tag drags the ambient's corners by pixels and is absent from the lit frame.
    ``noise`` (the camera's calibrated sensor noise) refines the ambient's corners on
    :func:`unbiased_linear` light; the lit frame, a difference already made without that bias
    (:func:`flat_field_frame`'s ``noise``), is refined as it is."""
    fits = ({}, {}) if frame == "fused" else (None, None)
    amb = find_tag(ambient_rgb_u8, family, tag_id, noise=noise, fit=fits[0], **kw)
    lit = (find_tag(lit_rgb_u8, family, tag_id, fit=fits[1], **kw)
           if lit_rgb_u8 is not None and lit_frame_needed(frame, check_px) else None)
    return checked_corners(amb, lit, check_px, frame, fits)  # fits unused but for "fused"
