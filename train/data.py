"""PyTorch datasets over a procam dataset (no bpy): frames from disk, or on the fly.

Both return ``(image (3, S, S) float in [0, 1], label (n,) float)``; the label is the
correction over the dataset's dof axes in metres/radians times ``label_scale``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from gen.core.dataset_format import load_manifest, read_labels
from gen.core.errors import ProcamError
from gen.core.io import read_image_rgb

from .roi import augment, full_frame, roi_crop


def to_tensor(img_u8: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img_u8)).permute(2, 0, 1).float().div_(255.0)


class InputTransform:
    """Frame -> network input, as recorded in a checkpoint: ``full`` or ``roi``.

    ``roi`` centres a metric crop on the tag corners found by OpenCV's detector
    (``corners="detect"``, gen.core.detect.find_tag; a miss raises, it never falls back to the
    label); ``corners="label"`` uses the label's corners with ``jitter_px`` of Gaussian
    noise, standing in for the detector's error (training only).
    """

    def __init__(self, mode: str, full_size: int = 700, roi_size: int = 128, roi_side_m: float = 0.25,
                 corners: str = "detect", jitter_px: float = 0.0):
        self.mode, self.full_size, self.roi_size, self.roi_side_m = mode, full_size, roi_size, roi_side_m
        self.corners, self.jitter_px = corners, jitter_px

    @classmethod
    def from_meta(cls, meta: dict, train: bool, corners: str | None = None) -> "InputTransform":
        """The input pipeline a checkpoint's meta describes.

        Training takes the label's corners with 0.5 px jitter; inference detects them, or
        (``corners="label"``) takes corners handed in, without jitter."""
        corners = corners or ("label" if train else "detect")
        return cls(meta["input"], meta["full_size"], meta["roi_size"], meta["roi_side_m"],
                   corners=corners, jitter_px=0.5 if train else 0.0)

    @property
    def size(self) -> int:
        return self.roi_size if self.mode == "roi" else self.full_size

    def tag_corners(self, img, row, rng=None):
        """(4, 2) corners: the detector's (None when it misses: no fallback to the label), or the
        row's with jitter."""
        if self.corners == "detect":
            from gen.core.detect import find_tag

            return find_tag(img, row.get("tag_family", "tag36h11"), row.get("tag_id"), ecc=False)
        c = np.asarray(row["tag_corners_px"], float)
        if self.jitter_px > 0 and rng is not None:
            c = c + rng.normal(0.0, self.jitter_px, c.shape)
        return c

    def __call__(self, img: np.ndarray, row: dict, rng=None) -> np.ndarray:
        if self.mode == "full":
            return full_frame(img, self.full_size)
        c = self.tag_corners(img, row, rng)
        if c is None:
            raise ProcamError("image", "no AprilTag found for the ROI input")
        return roi_crop(img, c, row["tag_size_m"], self.roi_side_m, self.roi_size)


def train_val_scenes(root, val_fraction: float) -> tuple[list[str], list[str]]:
    """The training split's scene ids, divided by index into (train, validation).

    The last ``ceil(val_fraction * n)`` scenes validate (at least one when n >= 2 and
    ``val_fraction > 0``); the test split is not touched."""
    import math

    ids = sorted({r["scene_id"] for r in read_labels(root, "train")})
    k = 0 if val_fraction <= 0 or len(ids) < 2 else min(len(ids) - 1, max(1, math.ceil(val_fraction * len(ids))))
    return ids[: len(ids) - k], ids[len(ids) - k:]


class FrameDataset(Dataset):
    """The dataset's PNG frames of one split (``train``, ``test`` or ``all``).

    ``scenes``: keep only these scene ids. ``count_misses``: items are ``(x, y, found)``,
    with ``found`` False (and x zeros) where the detector missed the tag, so evaluation
    counts a miss instead of substituting the label's corners."""

    def __init__(self, root, split: str = "train", transform: InputTransform | None = None,
                 label_scale: float = 1.0, augment_seed: int | None = None, scenes=None,
                 count_misses: bool = False):
        self.root = Path(root)
        self.manifest = load_manifest(self.root)
        if split not in ("train", "test", "all"):
            raise ProcamError("split", "must be train, test or all", split)
        self.rows = read_labels(self.root, split)
        if scenes is not None:
            keep = set(scenes)
            self.rows = [r for r in self.rows if r["scene_id"] in keep]
        self.count_misses = count_misses
        self.transform = transform
        self.label_scale = label_scale
        self.augment_seed = augment_seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i):
        row = self.rows[i]
        img = read_image_rgb(self.root / row["frame"])
        rng = None if self.augment_seed is None else np.random.default_rng([self.augment_seed, self.epoch, i])
        y = torch.tensor(row["label"], dtype=torch.float32) * self.label_scale
        try:
            x = self.transform(img, row, rng) if self.transform else img
        except ProcamError:
            if not self.count_misses:
                raise
            s = self.transform.size
            return torch.zeros(3, s, s), y, False
        if rng is not None:
            x = augment(x, rng)
        return (to_tensor(x), y, True) if self.count_misses else (to_tensor(x), y)


class SceneCache:
    """Objects with an ``nbytes`` (stored scenes' compositors), oldest out first, within
    ``budget`` bytes. Room for a new one is made before it loads, sized like the newest kept
    (a dataset's scenes share one frame size), so the cache does not swell past its budget
    while it reads; then again by the loaded one's own size."""

    def __init__(self, budget: float):
        self.budget, self.items, self.reads = budget, {}, 0

    def _evict(self, room: float) -> None:
        while self.items and sum(v.nbytes for v in self.items.values()) + room > self.budget:
            self.items.pop(next(iter(self.items)))

    def get(self, key, load):
        """The object under ``key``, from ``load()`` (counted in ``reads``) if not kept."""
        if key not in self.items:
            if self.items:
                self._evict(next(reversed(self.items.values())).nbytes)
            v = load()
            self.reads += 1
            self._evict(v.nbytes)
            self.items[key] = v
        return self.items[key]


class SceneItems(Dataset):
    """Base of the on-the-fly datasets: ``n`` items per epoch (``set_epoch``) over stored
    scenes, with a per-process cache of their compositors of at most ``cache_mb`` MiB
    (TrainConfig.scene_cache_mb; the oldest scene goes first)."""

    root: Path
    n: int
    epoch: int = 0
    cache_mb: float = 4096.0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.n

    def _compositor(self, sid):
        from gen.core.transport import load_compositor

        cache = self.__dict__.setdefault("_cache", SceneCache(self.cache_mb * 2**20))  # one per process
        return cache.get(sid, lambda: load_compositor(self.root / "scenes" / sid))


class OnTheFlyDataset(SceneItems):
    """Unlimited frames: each item draws a new offset for a stored scene and composites it.

    Item ``i`` of epoch ``e`` is drawn from ``default_rng([seed, e, i])``, so an epoch is
    reproducible (also across workers and after ``--resume``). Half of the offsets are
    uniform over the dataset's range, half over a fifth of it (the loop's endgame). The
    scene's own camera pipeline is applied, then photometric augmentation.
    """

    def __init__(self, root, split: str, frames_per_epoch: int, seed: int, transform: InputTransform,
                 label_scale: float = 1.0, do_augment: bool = True, scenes=None, relight: bool = True):
        self.root = Path(root)
        man = load_manifest(self.root)
        rows = read_labels(self.root, split)
        if scenes is not None:
            keep = set(scenes)
            rows = [r for r in rows if r["scene_id"] in keep]
        self.scene_ids = sorted({r["scene_id"] for r in rows})
        if not self.scene_ids:
            raise ProcamError("--data", f"has no {split} scenes", str(root))
        if man["renderer"] != "transport":
            missing = [s for s in self.scene_ids if not (self.root / "scenes" / s / "bases.exr").is_file()]
            if missing:
                raise ProcamError("--source", "onthefly needs transport bases (scenes/<id>/bases.exr)",
                                  str(root), hint="generate with --renderer transport or use --source disk")
        self.pipelines = {r["scene_id"]: r["camera_pipeline"] for r in rows}
        seq = man["config"]["sequence"]
        self.dof, self.range_m, self.rot_rad = seq["dof"], seq["offset_range_m"], seq["rot_range_rad"]
        self.n, self.seed, self.transform = frames_per_epoch, seed, transform
        self.label_scale, self.do_augment = label_scale, do_augment
        from gen.core.transport import relight_ranges  # relight: lamps and world re-drawn per frame

        self.relight = relight_ranges(man["config"]) if relight else None
        self.epoch = 0

    def _region(self, comp):
        """For ROI input: the 8-aligned window of the frame that the crop can reach."""
        from gen.core.pattern import tag_corners_px

        if self.transform.mode != "roi":
            return None
        spec = comp.spec
        c = tag_corners_px(spec)
        edge = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
        half = 0.5 * self.transform.roi_side_m * edge / spec.tag.size_m * 1.15 + 16  # margin: jitter, blur
        (cx, cy), W, H = c.mean(axis=0), spec.camera.width, spec.camera.height
        x0, y0 = max(int(cx - half) // 8 * 8, 0), max(int(cy - half) // 8 * 8, 0)
        return x0, y0, min(int(np.ceil(cx + half)), W), min(int(np.ceil(cy + half)), H)

    def draw(self, i):
        """(sRGB frame or its ROI window, labels row in that window's pixels, rng) of item ``i``."""
        from gen.core.camera_pipeline import CameraPipeline
        from gen.core.transport import draw_frame

        rng = np.random.default_rng([self.seed, self.epoch, i])
        sid = self.scene_ids[int(rng.integers(len(self.scene_ids)))]
        shrink = 1.0 if rng.random() < 0.5 else 0.2
        pipe = CameraPipeline(**{k: tuple(v) if isinstance(v, list) else v for k, v in self.pipelines[sid].items()})
        comp = self._compositor(sid)
        region = self._region(comp)
        img, row = draw_frame(comp, rng, self.range_m * shrink, self.dof, self.rot_rad * shrink,
                              pipeline=pipe, region=region, relight=self.relight)
        if region is not None:
            for k in ("tag_corners_px", "highlight_corners_px"):
                row[k] = (np.asarray(row[k]) - region[:2]).tolist()
        return img, row, rng

    def __getitem__(self, i):
        img, row, rng = self.draw(i)
        x = self.transform(img, row, rng)
        if self.do_augment:
            x = augment(x, rng)
        return to_tensor(x), torch.tensor(row["label"], dtype=torch.float32) * self.label_scale


def manifest_hash(root) -> str:
    import hashlib

    return hashlib.sha256((Path(root) / "manifest.json").read_bytes()).hexdigest()[:16]


def dataset_dof(root) -> tuple[str, list[str]]:
    man = load_manifest(root)
    dof = man["config"]["sequence"]["dof"]
    from gen.core.geometry import DOF_AXES

    return dof, list(DOF_AXES[dof])



