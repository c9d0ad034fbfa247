"""AprilTag texture for the paper, from OpenCV's own dictionary (no bpy)."""
from __future__ import annotations

import cv2
import numpy as np

from gen.core.spec import TagSpec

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
