"""Network inputs from camera frames: the whole frame, or a metric crop around the tag (no torch)."""
from __future__ import annotations

import cv2
import numpy as np

from gen.core.tagimage import tag_plane_crop_matrix  # noqa: F401 (re-exported: the crop's geometry)


def roi_crop(img: np.ndarray, corners_px: np.ndarray, tag_size_m: float, side_m: float, size: int) -> np.ndarray:
    """Crop (size, size, 3) centred on the tag, covering ``side_m`` metres of the tag plane.

    The scale comes from the tag's known size and its mean edge length in the image, so a
    pixel of the crop is the same distance on the table whatever the camera distance.
    """
    c = np.asarray(corners_px, float)
    centre = c.mean(axis=0)
    edge_px = np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1))
    scale = size / (side_m * edge_px / tag_size_m)  # output px per input px
    half = (size - 1) / 2.0
    M = np.array([[scale, 0.0, half - scale * centre[0]], [0.0, scale, half - scale * centre[1]]])
    if scale < 0.7:  # pre-blur against aliasing when shrinking
        img = cv2.GaussianBlur(img, (0, 0), 0.5 / scale)
    return cv2.warpAffine(img, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def full_frame(img: np.ndarray, size: int) -> np.ndarray:
    """The whole frame resized to (size, size, 3)."""
    if img.shape[0] == size and img.shape[1] == size:
        return img
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def augment(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Photometric augmentation of an sRGB uint8 frame: colour jitter, blur, noise."""
    x = img.astype(np.float32)
    gain = rng.uniform(0.75, 1.25) * rng.uniform(0.9, 1.1, 3)
    contrast = rng.uniform(0.8, 1.2)
    mean = x.mean()
    x = (x - mean) * contrast + mean
    x = x * gain.astype(np.float32)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.2))
    sigma = rng.uniform(0.0, 5.0)
    if sigma > 0:
        x = x + rng.standard_normal(x.shape, dtype=np.float32) * np.float32(sigma)
    return np.clip(x, 0, 255).astype(np.uint8)


def tag_plane_crop(img: np.ndarray, corners_px: np.ndarray, span: float, size: int,
                   origin=(0, 0)) -> np.ndarray:
    """The frame rectified to the tag plane: (size, size, C), ``span`` tag sides across.

    ``img`` may be a window of the frame whose pixel (0, 0) is the frame's ``origin``
    (x, y); ``corners_px`` are in the frame's pixels. Where a crop pixel covers more than
    1.4 image pixels the image is low-passed first (Gaussian, sigma 0.5 per image px per
    crop px), so a coarse view does not alias. Outside the image is black.
    """
    M = tag_plane_crop_matrix(corners_px, span, size)
    if origin != (0, 0):
        M = np.array([[1.0, 0, -origin[0]], [0, 1.0, -origin[1]], [0, 0, 1.0]]) @ M
    c = np.asarray(corners_px, float)
    edge_px = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
    ratio = edge_px * span / size  # image px per crop px (mean, near the tag)
    if ratio > 1.4:
        img = cv2.GaussianBlur(img, (0, 0), 0.5 * ratio)
    return cv2.warpPerspective(img, M, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def tag_plane_window(corners_px: np.ndarray, span: float, size: int, width: int, height: int,
                     margin: int = 8) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1): the 8-aligned window of a ``width`` x ``height`` frame that the crop
    reads (with ``margin`` px for the low-pass), or None when it misses the frame."""
    M = tag_plane_crop_matrix(corners_px, span, size)
    q = np.array([[-0.5, -0.5, 1], [size - 0.5, -0.5, 1], [size - 0.5, size - 0.5, 1], [-0.5, size - 0.5, 1]], float)
    p = (M @ q.T).T
    if np.any(p[:, 2] <= 0):  # the crop reaches past the horizon: read the whole frame
        return 0, 0, width, height
    p = p[:, :2] / p[:, 2:]
    x0, y0 = (np.floor(p.min(axis=0)) - margin).astype(int)
    x1, y1 = (np.ceil(p.max(axis=0)) + margin + 1).astype(int)
    x0, y0 = max(x0 // 8 * 8, 0), max(y0 // 8 * 8, 0)
    x1, y1 = min(x1, width), min(y1, height)
    if x1 <= x0 or y1 <= y0:
        return None
    return int(x0), int(y0), int(x1), int(y1)
