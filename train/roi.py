"""Network inputs from camera frames: the whole frame, or a metric crop around the tag (no torch)."""
from __future__ import annotations

import cv2
import numpy as np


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
