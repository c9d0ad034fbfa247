"""Camera pipeline in linear light, then sRGB (numpy/OpenCV, no bpy).

Order: metered gain, exposure compensation and white balance -> vignetting -> optical blur -> sensor noise (shot +
read, in linear units of full scale) -> clip -> sRGB OETF -> 8 bit -> optional JPEG.
The same function serves Cycles frames and composited frames.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from gen.core.spec import Vec3


@dataclass(frozen=True)
class CameraPipeline:
    exposure_ev: float = 0.0
    """Exposure compensation (stops): linear values are scaled by 2**ev."""
    white_balance: Vec3 = (1.0, 1.0, 1.0)
    """Per-channel gains applied in linear RGB."""
    vignetting: float = 0.0
    """Relative fall-off at the image corner, [0, 1): gain = 1 - v * (r / r_corner)**2."""
    blur_px: float = 0.0
    """Optical blur, Gaussian sigma (camera px); 0 = none."""
    shot_noise: float = 0.0
    """Shot noise: std = sqrt(shot_noise * value) (linear, full scale = 1)."""
    read_noise: float = 0.0
    """Read noise std (linear, full scale = 1)."""
    jpeg_quality: int = 0
    """JPEG quality 1-100 applied to the 8-bit frame; 0 = lossless (no JPEG)."""
    meter_gain: float = 1.0
    """Auto-exposure (linear factor) from metering the scene once (:func:`meter`), locked
    for every frame of the scene or trial; the exposure compensation applies on top."""

    @property
    def is_noisy(self) -> bool:
        return self.shot_noise > 0 or self.read_noise > 0

    def check(self):
        out = []
        if not 0 <= self.vignetting < 1:
            out.append(("vignetting", "must lie in [0, 1)", self.vignetting))
        for n in ("blur_px", "shot_noise", "read_noise"):
            if getattr(self, n) < 0:
                out.append((n, "must be >= 0", getattr(self, n)))
        if not 0 <= self.jpeg_quality <= 100:
            out.append(("jpeg_quality", "must lie in [0, 100]", self.jpeg_quality))
        if not self.meter_gain > 0:
            out.append(("meter_gain", "must be positive", self.meter_gain))
        if any(g <= 0 for g in self.white_balance):
            out.append(("white_balance", "gains must be positive", list(self.white_balance)))
        return out


#: Rec. 709 luma weights of linear RGB.
LUMA = (0.2126, 0.7152, 0.0722)
#: Limits of the metered gain (linear factor): a black or a blown-out metering frame
#: stays within 6 stops of the rendered level.
METER_LIMITS = (1.0 / 64.0, 64.0)


#: Highlight protection of the meter: the brightest 0.1 % of the metering frame (the
#: projected highlight on white paper) is kept at or below this fraction of full scale, so
#: the +0.5 EV of randomized exposure compensation still leaves it unclipped (0.7 * 2**0.5
#: = 0.99). Clipped highlights lose the edge profile the offset is read from.
METER_HEADROOM = 0.7


def meter(linear_rgb: np.ndarray, target: float = 0.18, headroom: float | None = METER_HEADROOM) -> float:
    """Average metering with highlight protection: the linear gain that brings the frame's
    mean linear luma to ``target`` (0.18: mid grey), lowered where needed so that the 99.9th
    percentile of the brightest channel stays at ``headroom`` of full scale (None: no
    protection), within :data:`METER_LIMITS`."""
    x = np.asarray(linear_rgb, np.float64)[..., :3]
    m = float(np.mean(x @ np.asarray(LUMA)))
    if not m > 0:
        return METER_LIMITS[1]
    g = target / m
    if headroom is not None:
        hi = float(np.percentile(x.max(axis=-1), 99.9))
        if hi > 0:
            g = min(g, headroom / hi)
    return float(np.clip(g, *METER_LIMITS))


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB OETF on linear values in [0, 1] (float32)."""
    x = np.clip(np.asarray(x, np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def srgb_to_linear(y: np.ndarray) -> np.ndarray:
    """Inverse of :func:`linear_to_srgb`; accepts uint8 (0-255) or float in [0, 1]."""
    y = np.asarray(y)
    y = y.astype(np.float32) / 255.0 if y.dtype == np.uint8 else y.astype(np.float32)
    return np.where(y <= 0.04045, y / 12.92, np.power((y + 0.055) / 1.055, 2.4)).astype(np.float32)


def to_u8(srgb: np.ndarray) -> np.ndarray:
    return np.clip(np.round(srgb * 255.0), 0, 255).astype(np.uint8)


_LUT_N = 1 << 16
#: linear (quantised to 16 bits) -> 8-bit sRGB; at the dark end a step is 0.05 of an output level
_SRGB_LUT = to_u8(linear_to_srgb((np.arange(_LUT_N, dtype=np.float64) / (_LUT_N - 1)).astype(np.float32)))


def linear_to_srgb_u8(x: np.ndarray) -> np.ndarray:
    """Linear float -> 8-bit sRGB through a 16-bit lookup table (about 10x faster)."""
    idx = np.empty(x.shape, np.uint16)
    np.multiply(np.clip(x, 0.0, 1.0), _LUT_N - 1, out=idx, casting="unsafe")
    return _SRGB_LUT[idx]


@functools.lru_cache(maxsize=16)
def _vignette_r2(h: int, w: int, x0: int, y0: int, fw: int, fh: int) -> np.ndarray:
    yy, xx = np.mgrid[y0:y0 + h, x0:x0 + w].astype(np.float32)
    return ((xx - (fw - 1) / 2) ** 2 + (yy - (fh - 1) / 2) ** 2) / (((fw - 1) / 2) ** 2 + ((fh - 1) / 2) ** 2)


def _optics(linear_rgb: np.ndarray, cam: CameraPipeline, origin: tuple[int, int],
            frame_size: tuple[int, int] | None) -> np.ndarray:
    """The noise-free part of :func:`apply`: gain, vignetting and optical blur, linear
    (H, W, 3) float32 (a new array)."""
    x = np.asarray(linear_rgb, np.float32)[..., :3]
    gain = cam.meter_gain * (2.0 ** cam.exposure_ev) * np.asarray(cam.white_balance, np.float32)
    x = x * gain  # a new array: the steps below work in place (the same values, fewer passes)
    h, w = x.shape[:2]
    fw, fh = frame_size or (w, h)
    if cam.vignetting > 0:
        r2 = _vignette_r2(h, w, int(origin[0]), int(origin[1]), int(fw), int(fh))
        x *= (1.0 - cam.vignetting * r2)[..., None]
    if cam.blur_px > 0:
        x = cv2.GaussianBlur(x, (0, 0), cam.blur_px, borderType=cv2.BORDER_REFLECT)
    return x


def _noise_std(x: np.ndarray, cam: CameraPipeline, rng: np.random.Generator | None) -> np.ndarray | None:
    """Per-pixel sensor noise std sqrt(shot * max(x, 0) + read**2) of the optics' output ``x``
    (linear, full scale 1), float32 like ``x``; None when ``cam`` has no noise. Noise needs an
    explicit ``rng`` to draw it."""
    if not cam.is_noisy:
        return None
    if rng is None:
        raise ValueError("camera pipeline: sensor noise needs an explicit np.random.Generator")
    std = np.clip(x, 0, None)
    std *= cam.shot_noise
    std += cam.read_noise ** 2
    np.sqrt(std, out=std)
    return std


def _sense(x: np.ndarray, std: np.ndarray | None, cam: CameraPipeline, rng: np.random.Generator | None) -> np.ndarray:
    """One frame from the optics' output ``x`` (left unchanged): noise of std ``std`` (None:
    none) drawn from ``rng``, then 8-bit sRGB and the JPEG round trip; (H, W, 3) uint8."""
    if std is not None:
        n = rng.standard_normal(x.shape, dtype=np.float32)
        n *= std
        n += x
        x = n
    out = linear_to_srgb_u8(x)
    if cam.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(cam.jpeg_quality)])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    return out


def apply(linear_rgb: np.ndarray, cam: CameraPipeline, rng: np.random.Generator | None,
          origin: tuple[int, int] = (0, 0), frame_size: tuple[int, int] | None = None) -> np.ndarray:
    """Linear (H, W, 3) float -> sRGB (H, W, 3) uint8 through ``cam``.

    ``rng`` draws the sensor noise; it may be None only when the pipeline has no noise.
    The input may be a region of a larger frame: ``origin`` (x0, y0) is its top-left pixel
    and ``frame_size`` (W, H) the frame's size (vignetting is centred on the frame; JPEG
    blocks line up with the frame's when x0, y0 are multiples of 8).
    """
    x = _optics(linear_rgb, cam, origin, frame_size)
    return _sense(x, _noise_std(x, cam, rng), cam, rng)


def capture(linear_rgb: np.ndarray, cam: CameraPipeline, rng: np.random.Generator | None,
            frames: int = 1) -> np.ndarray:
    """``frames`` camera frames of a static scene, averaged: sRGB uint8 (H, W, 3).

    Each frame is :func:`apply` with its own noise draw (and its own JPEG round trip); their
    sRGB values are averaged and rounded, as a rig averages the frames a camera streams to
    beat sensor noise (noise std / sqrt(frames) where it dominates; fixed effects, the
    vignette, blur and the JPEG's blocking of the clean image, do not average out).
    ``frames`` 1 is :func:`apply` itself, the same draws. The optics and the noise's std,
    the same for every frame of a static scene, are computed once: the result is that of
    ``frames`` calls of :func:`apply` bit for bit, in less time (each frame's noise draw, 8-bit
    conversion and JPEG remain; benchmarks/camera_capture.py).
    """
    if frames < 1:
        raise ValueError(f"capture: frames must be >= 1, got {frames}")
    x = _optics(linear_rgb, cam, (0, 0), None)
    std = _noise_std(x, cam, rng)
    if frames == 1:
        return _sense(x, std, cam, rng)
    acc = _sense(x, std, cam, rng).astype(np.float32)
    for _ in range(frames - 1):
        acc += _sense(x, std, cam, rng)
    acc *= np.float32(1.0 / frames)
    return np.clip(np.rint(acc), 0, 255).astype(np.uint8)


def kelvin_to_rgb(t: float) -> tuple[float, float, float]:
    """Approximate linear RGB of a black body at ``t`` kelvin, max channel 1."""
    t = t / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0, 1)
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    return tuple(float(v) for v in lin / lin.max())
