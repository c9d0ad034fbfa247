"""Training configuration (frozen dataclass; every field can come from TOML or the CLI)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from gen.errors import ProcamError


@dataclass(frozen=True)
class TrainConfig:
    data: str = ""
    """Dataset folder made by ``procam gen``."""
    out: str = ""
    """Run folder: config.toml, metrics.csv, TensorBoard logs, last.pt, best.pt."""
    backbone: Literal["resnet50", "resnet34", "resnet18"] = "resnet50"
    """torchvision ResNet; the final fc is replaced by a regression head."""
    weights: str = "imagenet"
    """imagenet (torchvision's ImageNet-1k weights), none (random init) or a path to a state dict."""
    input: Literal["full", "roi"] = "full"
    """full: the whole frame; roi: a crop centred on the detected AprilTag."""
    full_size: int = 700
    """Side the whole frame is resized to for ``input = full`` (px)."""
    roi_size: int = 128
    """Side of the ROI crop fed to the network (px)."""
    roi_side_m: float = 0.25
    """Metric side of the ROI on the table (m), from the tag's known size and its image."""
    source: Literal["disk", "onthefly"] = "onthefly"
    """disk: the dataset's PNG frames; onthefly: new offsets composited from the scenes' bases."""
    frames_per_epoch: int = 2048
    """On-the-fly frames per epoch (disk: all training frames)."""
    epochs: int = 10
    """Training epochs."""
    batch_size: int = 32
    """Batch size per process."""
    lr: float = 1e-3
    """Peak AdamW learning rate (cosine decay to 0 over the run, 1 epoch-% warm-up)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    label_scale: float = 1000.0
    """Labels are learned in m * label_scale (mm, mrad by default)."""
    augment: bool = True
    """Photometric augmentation (colour jitter, blur, noise) on training frames."""
    workers: int = 2
    """DataLoader worker processes."""
    threads: int = 0
    """Torch CPU threads in the main process; 0 = torch's default."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto: CUDA when present, else CPU."""
    seed: int = 0
    """Seed of initialisation, data order and on-the-fly draws."""
    max_steps: int = 0
    """Stop after this many optimizer steps in total (0 = no limit); for smoke runs."""
    val_fraction: float = 0.15
    """Fraction of the training split's scenes held out for validation and best.pt (by scene:
    the last ones by index, at least one when there are two or more). The test split is never
    read during training."""

    def check(self):
        out = []
        for n in ("epochs", "batch_size", "roi_size", "full_size", "frames_per_epoch"):
            if getattr(self, n) < 1:
                out.append((n, "must be >= 1", getattr(self, n)))
        for n in ("lr", "label_scale", "roi_side_m"):
            if not getattr(self, n) > 0:
                out.append((n, "must be positive", getattr(self, n)))
        if not 0 <= self.val_fraction < 1:
            out.append(("val_fraction", "must lie in [0, 1)", self.val_fraction))
        for n in ("workers", "threads", "max_steps", "seed"):
            if getattr(self, n) < 0:
                out.append((n, "must be >= 0", getattr(self, n)))
        return out


def resolve_device(name: str):
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise ProcamError("--device", "CUDA is not available on this machine", "cuda", hint="use --device cpu or auto")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)
