"""OpenImageDenoise on the transport bases' light groups (through pyoidn, OIDN 2.5).

Cycles denoises only its Combined pass; the bases need every light group denoised on its
own, so that each can be re-lit. Each group is denoised as HDR colour by OIDN's RT filter,
guided by the render's Denoising Albedo and Normal passes, which are prefiltered once per
scene (OIDN's path for noisy guides; ``prefilter=False`` hands them over noisy, two filter
runs fewer). Blender's compositor Denoise node at its default does the same work but
prefilters the guides again for every group. docs/design.md, "Render once, relight many",
has the fidelity and speed of each setting.
"""
from __future__ import annotations

import numpy as np

from gen.core.spec import DENOISE_QUALITIES

#: The render passes that guide the denoiser (blender_scenes.render writes them).
ALBEDO, NORMAL = "Denoising Albedo", "Denoising Normal"

_device = None
_filters: dict = {}


def _oidn():
    """pyoidn and the process's OIDN CPU device (created once; it threads over all cores)."""
    global _device
    import pyoidn

    if _device is None:
        _device = pyoidn.Device(pyoidn.OIDN_DEVICE_TYPE_CPU)
        _device.commit()
        _check(_device, "device")
    return pyoidn, _device


def _check(device, what: str) -> None:
    err = device.get_error()
    if err:
        raise RuntimeError(f"OpenImageDenoise ({what}): {err}")


def _filter(shape, quality: str, kind: str = "color", clean_aux: bool = False):
    """An RT filter for images of ``shape``: ``kind`` color (HDR, guided; ``clean_aux``:
    the guides were prefiltered), or albedo / normal (prefilter that guide alone). Kept per
    (shape, quality, kind, clean_aux): building one lays out the network's weights, which
    costs more than running it."""
    pyoidn, dev = _oidn()
    key = (shape, quality, kind, clean_aux)
    if key not in _filters:
        flt = pyoidn.Filter(dev, pyoidn.OIDN_FILTER_TYPE_RT)
        if kind == "color":
            flt.set_bool("hdr", True)
            flt.set_bool("cleanAux", clean_aux)
        flt.set_quality({"high": pyoidn.OIDN_QUALITY_HIGH, "balanced": pyoidn.OIDN_QUALITY_BALANCED,
                         "fast": pyoidn.OIDN_QUALITY_FAST}[quality])
        _filters[key] = flt
    return pyoidn, dev, _filters[key]


def _rgb(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a[..., :3], dtype=np.float32)


def _execute(flt, dev, pyoidn, images: dict, what: str) -> None:
    for name, img in images.items():
        flt.set_image(name, img, pyoidn.OIDN_FORMAT_FLOAT3)
    flt.commit()
    flt.execute()
    _check(dev, what)


def prefiltered(img: np.ndarray, kind: str, quality: str) -> np.ndarray:
    """The albedo or normal guide (H, W, 3) denoised alone (OIDN's prefilter)."""
    pyoidn, dev, flt = _filter(img.shape, quality, kind)
    out = np.empty_like(img)
    _execute(flt, dev, pyoidn, {kind: img, "output": out}, f"prefilter of {kind}")
    return out


def denoise_groups(layers: dict[str, np.ndarray], groups: list[str], quality: str,
                   prefilter: bool) -> dict[str, np.ndarray]:
    """Denoised ``Combined_<group>`` layers, (H, W, 3) float32 linear, for each of ``groups``.

    ``layers`` is a bases render (gen.core.io.read_exr) with the ALBEDO and NORMAL passes;
    it is left untouched. Non-finite or negative radiance is set to 0 first (OIDN wants HDR
    colour >= 0). ``quality``: OIDN's network (DENOISE_QUALITIES); ``prefilter``: denoise
    the guides once first (RenderSettings.bases_denoise_quality, bases_denoise_prefilter)."""
    if quality not in DENOISE_QUALITIES:
        raise ValueError(f"quality must be one of {DENOISE_QUALITIES}, not {quality!r}")
    missing = [k for k in (ALBEDO, NORMAL) if k not in layers]
    if missing:
        raise KeyError(f"the render has no {', '.join(missing)} pass (render the bases with bases_denoise)")
    albedo, normal = _rgb(layers[ALBEDO]), _rgb(layers[NORMAL])
    if prefilter:
        albedo, normal = prefiltered(albedo, "albedo", quality), prefiltered(normal, "normal", quality)
    pyoidn, dev, flt = _filter(albedo.shape, quality, "color", clean_aux=prefilter)
    out = {}
    for g in groups:
        c = np.nan_to_num(_rgb(layers[f"Combined_{g}"]), nan=0.0, posinf=0.0, neginf=0.0)
        np.maximum(c, 0.0, out=c)
        res = np.empty_like(c)
        _execute(flt, dev, pyoidn, {"color": c, "albedo": albedo, "normal": normal, "output": res}, f"filter on {g}")
        out[f"Combined_{g}"] = res
    return out
