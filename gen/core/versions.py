"""Package versions for manifests, read from metadata (nothing heavy is imported)."""
from __future__ import annotations

import platform
from importlib import metadata

PACKAGES = ("procam", "bpy", "numpy", "opencv-contrib-python-headless", "OpenEXR", "pyoidn", "torch", "torchvision")


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "absent"
    return out
