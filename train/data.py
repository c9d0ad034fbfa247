"""PyTorch datasets over a procam dataset (no bpy): frames from disk, or on the fly."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from gen.dataset import load_manifest, read_labels
from gen.io import read_image_rgb


def to_tensor(img_u8: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img_u8)).permute(2, 0, 1).float().div_(255.0)


class FrameDataset(Dataset):
    """The dataset's PNG frames of one split: ``(image (3, H, W) float, label (n,) float, row)``.

    ``label`` is the correction (m, rad) over the dataset's dof axes; ``transform`` maps
    ``(img_u8, row) -> tensor`` (default: the whole frame).
    """

    def __init__(self, root, split: str = "train", transform=None):
        self.root = Path(root)
        self.manifest = load_manifest(self.root)
        if split not in ("train", "test", "all"):
            from gen.errors import ProcamError

            raise ProcamError("split", "must be train, test or all", split)
        self.rows = read_labels(self.root, split)
        self.transform = transform

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i):
        row = self.rows[i]
        img = read_image_rgb(self.root / row["frame"])
        x = self.transform(img, row) if self.transform else to_tensor(img)
        return x, torch.tensor(row["label"], dtype=torch.float32)
