"""Seeded draws shared by every layer. Each takes the ``np.random.Generator`` it draws from."""
from __future__ import annotations

import numpy as np

from gen.core import geometry as geo


def uniform(rng: np.random.Generator, r) -> float:
    """One value uniform in the range ``r = (min, max)``; equal ends fix it (no draw)."""
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def draw_offset(rng: np.random.Generator, dof: str, offset_range_m: float, rot_range_rad: float = 0.0) -> np.ndarray:
    """A uniform extrinsic error over ``dof``'s axes (gen.core.geometry.DOF_AXES):
    translations in ±offset_range_m (m), rotations in ±rot_range_rad (rad). Returns (n,),
    n = 2, 3 or 6, in the offset convention of gen.core.geometry.apply_offset."""
    axes = geo.DOF_AXES[dof]
    lim = np.array([offset_range_m if a in "xyz" else rot_range_rad for a in axes])
    return rng.uniform(-1.0, 1.0, len(axes)) * lim
