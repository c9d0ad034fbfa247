"""File I/O: EXR (OpenEXR 3.5 API), PNG, JSON, all written atomically (temp + rename)."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
import OpenEXR

_CH = "RGBA"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temp path beside ``path``; rename it over ``path`` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path, obj, indent: int | None = 1) -> None:
    write_text(path, json.dumps(obj, indent=indent) + "\n")


def write_png(path, img_u8: np.ndarray) -> None:
    """Write an (H, W, 3) RGB uint8 image (or (H, W) grey) as PNG, atomically."""
    img = np.asarray(img_u8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"could not write {path}")


def read_image_rgb(path) -> np.ndarray:
    """Read an 8-bit image as (H, W, 3) RGB uint8; raises ValueError if unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"unreadable image: {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_exr(path, layers: dict[str, np.ndarray], half: tuple[str, ...] | bool = True) -> None:
    """Write named layers to a single-part ZIP-compressed EXR, atomically.

    ``layers`` maps a name to (H, W) or (H, W, C) float arrays; channels are named
    ``name.R``, ``name.G``... (the layer ``""`` gives plain R, G, B). ``half`` is True
    (all half-float), False (all float32), or the names of the layers stored as half.
    """
    chans = {}
    for name, arr in layers.items():
        arr = np.asarray(arr)
        is_half = half is True or (isinstance(half, tuple) and name in half)
        dtype = np.float16 if is_half else np.float32
        if arr.ndim == 2:
            arr = arr[..., None]
        letters = "XYZ" if name.lower() in ("position", "normal") else _CH
        for c in range(arr.shape[2]):
            key = f"{name}.{letters[c]}" if name else letters[c]
            chans[key] = np.ascontiguousarray(arr[..., c].astype(dtype))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path, suffix=".exr") as tmp:
        with OpenEXR.File(header, chans) as f:
            f.write(str(tmp))


def read_exr(path) -> dict[str, np.ndarray]:
    """Read every part of an EXR into ``{layer: (H, W, C) float32}``.

    Blender's ``ViewLayer.`` prefix is dropped; channels named ``layer.X`` are grouped.
    """
    groups: dict[str, dict[str, np.ndarray]] = {}
    with OpenEXR.File(str(path), separate_channels=True) as f:
        for part in f.parts:
            for key, ch in part.channels.items():
                name = key[len("ViewLayer."):] if key.startswith("ViewLayer.") else key
                layer, _, c = name.rpartition(".")
                if c not in "RGBAXYZ" or len(c) != 1:
                    layer, c = name, "R"
                groups.setdefault(layer, {})[c] = ch.pixels
    out = {}
    for layer, chs in groups.items():
        order = [c for c in "RGBAXYZ" if c in chs]
        out[layer] = np.stack([chs[c].astype(np.float32) for c in order], axis=-1)
    return out


def checksums(root, manifest: str = "manifest.json") -> dict[str, str]:
    """sha256 of every file under ``root`` (relative path -> hex), but the manifest and dotfiles."""
    root = Path(root)
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.name != manifest and not p.name.startswith("."))
    return {str(p.relative_to(root)): sha256_file(p) for p in files}


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
