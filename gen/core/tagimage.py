"""AprilTag texture for the paper, from OpenCV's own dictionary (no bpy)."""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from gen.core.spec import SPECULAR_CLAMP, TagSpec

#: sRGB level from which a pixel counts as clipped: a flat clipped area comes back from a
#: JPEG round trip at quality 60 up to about 4 levels under 255.
CLIP_LEVEL = 250

_DICTS = {"tag36h11": cv2.aruco.DICT_APRILTAG_36h11}
#: Cells across the black square (6 data bits + a 1-cell black border on each side).
CELLS = {"tag36h11": 8}


def aruco_dictionary(family: str):
    return cv2.aruco.getPredefinedDictionary(_DICTS[family])


def tag_marker(family: str, tag_id: int, px_per_cell: int = 1) -> np.ndarray:
    """(C·p, C·p) uint8: the tag's black square from OpenCV's dictionary, 255 = paper,
    0 = ink, row 0 at the tag's top; C = CELLS[family] cells across (its 1-cell black
    border included), each ``px_per_cell`` px wide. The one bit pattern the texture, the
    detector's ECC template and the tag-plane input all use."""
    cells = CELLS[family]
    return cv2.aruco.generateImageMarker(aruco_dictionary(family), int(tag_id), cells * int(px_per_cell), borderBits=1)


def tag_texture(tag: TagSpec, px_per_cell: int = 32) -> tuple[np.ndarray, float]:
    """The paper's texture (N, N) float32, 1 = paper, 0 = ink, row 0 at the tag's top.

    Returns the image and its physical side (m). The margin is rounded to the texture's
    pixel grid; the black square itself is exact.
    """
    cells = CELLS[tag.family]
    side = cells * px_per_cell
    marker = tag_marker(tag.family, tag.tag_id, px_per_cell)
    m = int(round(tag.margin_m / (tag.size_m / cells) * px_per_cell))
    img = np.pad(marker, m, constant_values=255).astype(np.float32) / 255.0
    return img, tag.size_m * img.shape[0] / side


@dataclass(frozen=True)
class TagPattern:
    """Where a rectified view (S, S) shows the tag's ink and paper, from its family and id.

    Each cell is shrunk by ``margin_px`` for the ``*_core`` maps (the camera's blur and the
    detected corners' error stay off them), and grown by it for ``near_paper``."""

    paper: np.ndarray
    """(S, S) float32: paper's share of each pixel (1 paper, 0 ink), NaN beyond half a cell
    of white margin around the black square (the tag's own paper, then the table)."""
    paper_core: np.ndarray
    """(S, S) bool: pure paper, ``margin_px`` from any ink."""
    ink_core: np.ndarray
    """(S, S) bool: pure ink, ``margin_px`` from any paper."""
    near_paper: np.ndarray
    """(S, S) bool: within ``margin_px`` of paper, inside the known area."""
    margin_px: int
    """The shrink and growth (crop px): 0.3 of a cell, at least 1."""


@functools.lru_cache(maxsize=32)
def tag_pattern(family: str, tag_id: int, span: float, size: int) -> TagPattern:
    """The tag's ink and paper in a view of ``span`` tag sides at ``size`` px (upright, as
    :func:`tag_plane_crop_matrix`: row 0 at the tag's top), by area over 8 x 8 sub-pixels.
    The bit pattern is :func:`tag_marker`'s, the black square 1 tag side across."""
    cells, sup = CELLS[family], 8
    marker = tag_marker(family, tag_id) > 127
    t = ((np.arange(size * sup) + 0.5) / (size * sup) - 0.5) * span  # sub-pixel centres, tag sides
    col = np.floor((t + 0.5) * cells).astype(int)  # x right
    row = np.floor((0.5 + t) * cells).astype(int)  # y down the crop = the tag's rows from its top
    inside = ((row >= 0) & (row < cells))[:, None] & ((col >= 0) & (col < cells))[None, :]
    v = np.where(inside, marker[row.clip(0, cells - 1)[:, None], col.clip(0, cells - 1)[None, :]], True).astype(np.float32)
    lim = 0.5 + 0.5 / cells
    known = (np.abs(t) <= lim)[:, None] & (np.abs(t) <= lim)[None, :]
    v[~known] = np.nan
    paper = v.reshape(size, sup, size, sup).mean(axis=(1, 3))
    m = max(1, int(round(0.3 * size / span / cells)))
    k = np.ones((2 * m + 1, 2 * m + 1), np.uint8)
    ok = np.isfinite(paper)
    paper_core = cv2.erode(((paper >= 1.0) & ok).astype(np.uint8), k, borderValue=0) > 0
    ink_core = cv2.erode(((paper <= 0.0) & ok).astype(np.uint8), k, borderValue=0) > 0
    near_paper = (cv2.dilate(((paper > 0.0) & ok).astype(np.uint8), k) > 0) & ok
    for a in (paper, paper_core, ink_core, near_paper):
        a.setflags(write=False)
    return TagPattern(paper, paper_core, ink_core, near_paper, m)


def specular_free_ambient(amb_lin: np.ndarray, pattern: TagPattern, clamp: float = SPECULAR_CLAMP,
                          levels_from: np.ndarray | None = None) -> np.ndarray:
    """(S, S, 3) linear: the ambient with a lamp's mirror image taken off the tag.

    A specular reflection adds the lamp's image to ink and paper alike, while the
    projector's light is scaled by the albedo, so P / A sinks there (on ink most). Where
    the pattern is known, the ambient is read as at most ``clamp`` times its cell's own
    level, per channel: the lower quartile over ``ink_core`` for pixels all ink, over
    ``paper_core`` for those within ``margin_px`` of paper (a reflection only adds light, so
    the lower quartile is the unreflected level while it covers under three quarters of
    either). Elsewhere, or with fewer than 16 pixels of either, as it is. ``levels_from``
    (S, S, 3): the view the levels are read from, when not ``amb_lin`` itself."""
    if int(pattern.paper_core.sum()) < 16 or int(pattern.ink_core.sum()) < 16:
        return amb_lin
    src = amb_lin if levels_from is None else levels_from
    lp = np.quantile(src[pattern.paper_core], 0.25, axis=0)  # (3,)
    li = np.quantile(src[pattern.ink_core], 0.25, axis=0)
    level = np.where(pattern.near_paper[..., None], lp, li)
    level = np.where(np.isfinite(pattern.paper)[..., None], clamp * level, np.inf)
    return np.minimum(amb_lin, level)


def tag_plane_crop_matrix(corners_px: np.ndarray, span: float, size: int) -> np.ndarray:
    """M (3, 3): crop px (col, row, 1) -> image px, for a crop rectified to the tag plane.

    The crop covers ``span`` tag sides on each axis, centred on the tag, upright (the tag's
    +y up, as in :func:`gen.core.geometry.square_corners`); crop pixel centres are at integers
    (OpenCV). Plane coordinates are in tag units (the tag's side = 1): crop pixel
    (c, r) <-> ``x = ((c + 0.5) / size - 0.5) * span``, ``y = (0.5 - (r + 0.5) / size) * span``.
    The homography comes from ``corners_px`` (4, 2), aruco order.
    """
    obj = (np.array([[-0.5, 0.5], [0.5, 0.5], [0.5, -0.5], [-0.5, -0.5]]))
    H = cv2.getPerspectiveTransform(obj.astype(np.float32), np.asarray(corners_px, np.float32)).astype(np.float64)
    k = span / size
    A = np.array([[k, 0.0, (0.5 / size - 0.5) * span], [0.0, -k, (0.5 - 0.5 / size) * span], [0.0, 0.0, 1.0]])
    return H @ A
