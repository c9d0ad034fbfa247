"""The tag-plane formulation: rectified crops, displacement targets, on-the-fly data, loss.

What a camera observes is the highlight's displacement from the tag in the tag's plane.
The network sees the frame and the ambient frame (projector black) rectified to that plane
by the detected tag's homography, ``span`` tag sides across at ``size`` px, and predicts
the displacement in crop units, whether the highlight's centre is in the crop, and its
own expected error. The policy (eval.policies.ModelPolicy) turns the displacement into a
projector correction through the Jacobian the geometric baseline uses, so camera pose,
distance, focal length, baseline and tag size are not learned.
docs/design.md#the-learned-corrector.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gen.core.errors import ProcamError
from gen.core.tagimage import CLIP_LEVEL, TagPattern, specular_free_ambient, tag_pattern  # noqa: F401 (re-exported)

from .data import SceneItems
from .model import META_DEFAULTS, meta_value
from .roi import augment, tag_plane_crop, tag_plane_window

#: A highlight counts as visible in a crop when its centre lies at least this many
#: highlight sides inside the crop's edge (a quarter: at least a quarter of it is in view).
VIS_INSET = 0.25

#: Ambient above this many times the tag's own level for its kind of cell (ink or paper)
#: counts as a lamp's mirror image in the added light (:func:`added_light`): a matte tag's
#: room light varies across it by far less (a lamp's fall-off over one tag side), while a
#: reflection adds the lamp's image to ink and paper alike (12x the ink's level, 2.7x the
#: paper's, on the pseudo-real proxy's trial 19; docs/design.md, "Specular ambient").
SPECULAR_CLAMP = META_DEFAULTS["tp_specular_clamp"]  # 1.5; checkpoints from before the key read it too


@dataclass(frozen=True)
class TagPlaneInput:
    """How a frame becomes the network's input (recorded in the checkpoint's meta)."""

    size: int = 160
    """Side of the rectified crop (px)."""
    span: float = 2.0
    """Fine view: side of the crop in tag sides (2.0 at 160 px = 80 px per tag side, the
    default camera's own resolution at 1 m)."""
    coarse_span: float = 6.0
    """Coarse view, for the recovery step when the highlight is outside the fine view (tag sides)."""
    added_light: bool = False
    """Append a seventh channel, :func:`added_light` (the projector's light over the ambient's,
    albedo- and colour-invariant), computed from the two rectified crops."""
    specular_clamp: float = SPECULAR_CLAMP
    """Added light, where the tag's pattern is known: the ambient is read as at most this many
    times the tag's own ink or paper level (a lamp's reflection raises it, the projector's
    light does not follow; :func:`added_light`). 0: off (the ambient as it is)."""

    @classmethod
    def from_meta(cls, meta: dict) -> "TagPlaneInput":
        """The input a tag-plane checkpoint's meta describes (a checkpoint from before
        ``tp_specular_clamp`` reads the default: the same input wherever no reflection is)."""
        return cls(int(meta["tp_size"]), float(meta["tp_span"]), float(meta["tp_coarse_span"]),
                   int(meta_value(meta, "in_channels")) == 7, float(meta_value(meta, "tp_specular_clamp")))

    @property
    def channels(self) -> int:
        """The network's input channels: frame, ambient frame (3 + 3), and added light (1)."""
        return 7 if self.added_light else 6

    def tensor(self, x6: np.ndarray, pattern: "TagPattern | None" = None) -> torch.Tensor:
        """(channels, S, S) float32 in [0, 1]: the network's input from a :meth:`crop_pair`
        (after any augmentation, so the added light sees the same pixels); ``pattern``: the
        tag's own cells in that view (:meth:`pattern`; None: not known)."""
        if self.added_light:
            x6 = np.concatenate([x6, added_light(x6, pattern, self.specular_clamp)[..., None]], axis=2)
        return to_tensor6(x6)

    def pattern(self, family: str | None, tag_id: int | None, coarse: bool = False) -> "TagPattern | None":
        """The tag's cells in the fine (or coarse) view (:func:`tag_pattern`); None when the
        family or id is not known."""
        if family is None or tag_id is None:
            return None
        return tag_pattern(family, int(tag_id), self.coarse_span if coarse else self.span, self.size)

    def crop_pair(self, img: np.ndarray, amb: np.ndarray, corners_px: np.ndarray, coarse: bool = False,
                  origin=(0, 0)) -> np.ndarray:
        """(size, size, 6) uint8: frame and ambient frame, rectified (train.roi.tag_plane_crop)."""
        span = self.coarse_span if coarse else self.span
        return np.concatenate([tag_plane_crop(img, corners_px, span, self.size, origin),
                               tag_plane_crop(amb, corners_px, span, self.size, origin)], axis=2)


def displacement_tag_units(row: dict) -> np.ndarray:
    """The highlight's displacement from the tag's centre in the tag plane (2,), in tag sides,
    from a labels row's ground-truth corners (x right, y up)."""
    from gen.core.detect import highlight_displacement

    return highlight_displacement(np.asarray(row["highlight_corners_px"]), np.asarray(row["tag_corners_px"]),
                                  row["tag_size_m"]) / row["tag_size_m"]


def is_visible(d_tag: np.ndarray, span: float, highlight_ratio: float) -> bool:
    """Whether a highlight displaced by ``d_tag`` (tag sides) is in a crop of ``span`` tag sides:
    its centre at least VIS_INSET highlight sides inside the crop's edge."""
    return bool(np.max(np.abs(d_tag)) <= 0.5 * span - VIS_INSET * highlight_ratio)


def footprints(row: dict, corners_px: np.ndarray, span: float, size: int) -> np.ndarray:
    """(2, size, size) uint8: the highlight's (0) and the tag's (1) footprint in a crop
    rectified with ``corners_px`` (frame px), as pixel coverage x 255, from a labels row's
    true corners (gen.core.tagimage.tag_plane_crop_matrix). Coverage is the product over the quad's
    edges of ``clip(0.5 + signed distance of the pixel centre, 0, 1)``: exact for an
    axis-aligned rectangle, so the footprint's centroid is the quad's to well under 0.01 px
    (a pixel-centre rasteriser is off by up to half its pixel)."""
    from .roi import tag_plane_crop_matrix

    Minv = np.linalg.inv(tag_plane_crop_matrix(corners_px, span, size))
    g = np.arange(size, dtype=np.float64)
    out = np.empty((2, size, size), np.uint8)
    for k, key in enumerate(("highlight_corners_px", "tag_corners_px")):
        q = np.c_[np.asarray(row[key], float), np.ones(4)] @ Minv.T
        q = q[:, :2] / q[:, 2:]
        e = np.roll(q, -1, axis=0) - q  # edges (4, 2)
        if np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1]) < 0:
            e = -e  # inside on the left of every edge: flip a clockwise quad's normals
        n = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.linalg.norm(e, axis=1, keepdims=True)  # inward normals
        cov = np.ones((size, size))
        for j in range(4):
            d = n[j, 0] * (g[None, :] - q[j, 0]) + n[j, 1] * (g[:, None] - q[j, 1])
            cov *= np.clip(0.5 + d, 0.0, 1.0)
        out[k] = np.round(cov * 255.0)
    return out


def blind_shift(frame_u8: np.ndarray, d: np.ndarray, span: float, highlight_ratio: float = 1.0,
                highlight_rgb=None) -> float:
    """How far (tag sides) the pixels a camera cannot read move a highlight's centroid.

    ``frame_u8`` (S, S, 3): the frame's rectified crop (``span`` tag sides across, sRGB).
    A pixel is blind where the frame is clipped (>= CLIP_LEVEL) in every channel the
    highlight lights (``highlight_rgb`` > 0; None: all three), since added light cannot show
    there. Over the highlight's square at displacement ``d`` (2,) tag sides (x right, y up;
    side ``highlight_ratio`` tag sides), a uniform footprint with blind fraction f, whose
    blind part's centroid sits r from the square's centre, reads its visible part's centroid
    ``f |r| / (1 - f)`` off: what a centroid reader suffers, and so a floor under the
    network's own expected error. 0 where nothing is clipped; inf where all of it is."""
    S = frame_u8.shape[0]
    lit = np.ones(3, bool) if highlight_rgb is None else np.asarray(highlight_rgb, float) > 0
    blind = np.all(frame_u8[..., lit] >= CLIP_LEVEL, axis=-1)
    if not blind.any():
        return 0.0
    t = ((np.arange(S) + 0.5) / S - 0.5) * span  # pixel centres, tag sides
    x, y = np.meshgrid(t - d[0], -t - d[1])  # (S, S) each, relative to the square's centre (y up)
    h = 0.5 * highlight_ratio
    inside = (np.abs(x) <= h) & (np.abs(y) <= h)
    n = int(inside.sum())
    b = blind & inside
    nb = int(b.sum())
    if nb == 0:
        return 0.0
    if nb >= n:
        return float("inf")
    r = np.array([x[b].mean(), y[b].mean()])
    return float(nb / (n - nb) * np.linalg.norm(r))


def added_light(x6: np.ndarray, pattern: TagPattern | None = None, clamp: float = SPECULAR_CLAMP) -> np.ndarray:
    """(S, S) uint8: how much light the projector adds over the ambient, ``255 g / (1 + g)``.

    ``x6`` (S, S, 6) uint8: frame and ambient frame (sRGB). In linear light a surface of
    albedo a under ambient A and projector light P reads a (A + P) in the frame and a A in
    the ambient one, so per channel g_c = (I_c - A_c) / A_c = P_c / A_c is the same on ink
    and paper (the quantity gen.core.detect.redness thresholds); g is its largest channel,
    so any highlight colour counts. Where the ambient is darker than the difference's noise
    the denominator is 3 sigma of that noise (per channel, 1.4826 MAD over the crop).
    ``g / (1 + g)`` keeps every ratio of projector to room light in [0, 1). With the tag's
    ``pattern`` the denominator is :func:`specular_free_ambient`'s: under a lamp's
    reflection the ink and paper keep the ratio they have elsewhere (``clamp`` <= 0: off)."""
    from gen.core.camera_pipeline import srgb_to_linear

    lin, amb = srgb_to_linear(x6[..., :3]), srgb_to_linear(x6[..., 3:])
    d = lin - amb
    if pattern is not None and clamp > 0:
        amb = specular_free_ambient(amb, pattern, clamp)
    med = np.median(d.reshape(-1, 3), axis=0)
    sigma = 1.4826 * np.median(np.abs(d.reshape(-1, 3) - med), axis=0)
    g = np.max(d / np.maximum(amb, np.maximum(2e-3, 3.0 * sigma)), axis=2).clip(min=0.0)
    return np.round(255.0 * g / (1.0 + g)).astype(np.uint8)


def to_tensor6(x: np.ndarray) -> torch.Tensor:
    """(H, W, C) uint8 -> (C, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(x)).permute(2, 0, 1).float().div_(255.0)


def augment_pair(x6: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """train.roi.augment with the same photometric draw on frame and ambient (one camera)."""
    s = x6.shape[1]
    both = augment(np.concatenate([x6[..., :3], x6[..., 3:]], axis=1), rng)
    return np.concatenate([both[:, :s], both[:, s:]], axis=2)


@dataclass(frozen=True)
class CameraRedraw:
    """Per-item re-draw of the camera's sensor noise, optical blur and JPEG (training only)."""

    fraction: float = 0.0
    """Fraction of items re-drawn; the rest keep the scene's own pipeline."""
    noise: float = 0.0
    """Largest shot- and read-noise std (linear, full scale 1), each drawn in [0, this]."""
    blur_px: float = 0.0
    """Largest Gaussian blur sigma (camera px), drawn in [0, this]."""
    jpeg_min: int = 100
    """Lowest JPEG quality, drawn in [this, 100]."""
    joint: float = 0.0
    """How far the four move together (fraction): each at ``(1 - joint) u + joint q`` of its
    range, ``q`` shared (TrainConfig.tp_camera_joint)."""

    @classmethod
    def from_config(cls, cfg) -> "CameraRedraw":
        return cls(cfg.tp_camera_fraction, cfg.tp_camera_noise, cfg.tp_camera_blur_px, cfg.tp_camera_jpeg_min,
                   cfg.tp_camera_joint)

    def __call__(self, pipe, rng: np.random.Generator):
        """``pipe`` (CameraPipeline), re-drawn with probability ``fraction``; always 5 draws
        from ``rng`` (6 with ``joint`` > 0) so the rest of an item's stream does not depend on
        the outcome."""
        u = rng.random(5)
        if self.joint > 0:  # one draw more, only when set (else the stream is as before)
            q = rng.random()  # the camera's badness: noisier, softer and lower JPEG quality together
            u[1:] = (1.0 - self.joint) * u[1:] + self.joint * np.array([q, q, q, 1.0 - q])
        if not u[0] < self.fraction:
            return pipe
        return dataclasses.replace(pipe, shot_noise=float(u[1] * self.noise), read_noise=float(u[2] * self.noise),
                                   blur_px=float(u[3] * self.blur_px),
                                   jpeg_quality=int(round(self.jpeg_min + u[4] * (100 - self.jpeg_min))))


class TagPlaneDataset(SceneItems):
    """On-the-fly tag-plane items from stored scenes (transport bases); no bpy.

    Item ``i`` of epoch ``e`` is drawn from ``default_rng([seed, e, i])``: a scene, the
    fine view (or, with probability ``coarse_fraction``, the coarse one), an offset whose
    size is drawn in tag sides (mostly the loop's endgame, some past the fine view so that
    the visibility output learns both answers), re-lit lamps and world, the scene's camera
    pipeline (or a re-drawn one: ``camera``; lamps and world relit up to ``light_level_max``
    when set, else over the dataset's range), a veil with probability ``veil[0]`` (its
    strength drawn in [0, ``veil[1]``]: gen.core.transport.draw_frame), a lamp's glare with
    probability ``glare[0]`` (centred anywhere in the window, radius 0.1-0.5 of the window's
    side, peak log-uniform in [0.3, ``glare[1]``] x the mean ambient), then the frame and the
    ambient frame. ``corners``: ``"jitter"`` rectifies with
    the true tag corners plus Gaussian noise of a std drawn in ``[0, corner_noise_px]``
    (the detector's error, so the network learns to read the tag's own position in the
    crop); ``"detect"`` finds the tag in the ambient frame as a rig does (validation).

    Returns ``(x (inp.channels, S, S), target (2,) crop units x 100, visible (), coarse (), found ())``,
    and with ``masks`` the true footprints (2, S, S) uint8 of :func:`footprints` last.
    """

    #: Offset sizes of fine items (tag sides, uniform per axis) and their probabilities.
    FINE_RANGES = ((0.03, 0.35), (0.15, 0.35), (0.5, 0.2), (1.2, 0.1))
    COARSE_RANGE = 1.6

    def __init__(self, root, scenes, n: int, seed: int, inp: TagPlaneInput, coarse_fraction: float = 0.2,
                 corner_noise_px: float = 0.5, do_augment: bool = True, corners: str = "jitter",
                 relight: bool = True, camera: CameraRedraw | None = None, masks: bool = False,
                 veil: tuple[float, float] = (0.0, 0.0), light_level_max: float = 0.0,
                 glare: tuple[float, float] = (0.0, 0.0)):
        from gen.core.dataset_format import load_manifest, read_labels

        self.root = Path(root)
        man = load_manifest(self.root)
        if man["renderer"] != "transport":
            missing = [s for s in scenes if not (self.root / "scenes" / s / "bases.exr").is_file()]
            if missing:
                raise ProcamError("--input", "tagplane trains on the fly and needs transport bases (scenes/<id>/bases.exr)",
                                  str(root), hint="generate with --renderer transport")
        rows = {r["scene_id"]: r for r in read_labels(self.root, "train")}
        self.scene_ids = [s for s in scenes if s in rows]
        if not self.scene_ids:
            raise ProcamError("--data", "has no training scenes for the tag-plane input", str(root))
        self.pipelines = {s: rows[s]["camera_pipeline"] for s in self.scene_ids}
        seq = man["config"]["sequence"]
        self.dof, self.rot_rad = seq["dof"], seq["rot_range_rad"]
        from gen.core.transport import relight_ranges

        self.relight = relight_ranges(man["config"]) if relight else None
        if self.relight is not None and light_level_max > 0:  # a wider range of rooms than the dataset's
            lo = self.relight.light_level[0]
            self.relight = dataclasses.replace(self.relight, light_level=(lo, max(lo, float(light_level_max))))
        self.n, self.seed, self.inp = n, seed, inp
        self.coarse_fraction, self.corner_noise_px = coarse_fraction, corner_noise_px
        self.do_augment, self.corners = do_augment, corners
        self.camera, self.masks = camera, masks
        self.veil_fraction, self.veil_max = veil
        self.glare_fraction, self.glare_max = glare
        self.epoch = 0

    def draw_scene(self, rng: np.random.Generator) -> str:
        """The scene id of an item: the first draw from the item's generator."""
        return self.scene_ids[int(rng.integers(len(self.scene_ids)))]

    def draw(self, i, epoch: int | None = None):
        """(frame window, ambient window, window origin, labels row, coarse, rng) of item ``i``
        of ``epoch`` (default: the one set by :meth:`set_epoch`)."""
        from gen.core.camera_pipeline import CameraPipeline
        from gen.core.pattern import tag_corners_px
        from gen.core.transport import draw_frame

        rng = np.random.default_rng([self.seed, self.epoch if epoch is None else epoch, i])
        sid = self.draw_scene(rng)
        coarse = bool(rng.random() < self.coarse_fraction)
        if coarse:
            r_tag = self.COARSE_RANGE
        else:
            sizes, p = zip(*self.FINE_RANGES)
            r_tag = sizes[int(rng.choice(len(sizes), p=np.asarray(p) / sum(p)))]
        pipe = CameraPipeline(**{k: tuple(v) if isinstance(v, list) else v for k, v in self.pipelines[sid].items()})
        if self.camera is not None:
            pipe = self.camera(pipe, rng)
        veil = 0.0
        if self.veil_fraction > 0:  # two draws, only when veiling is on (else the stream is as before)
            u = rng.random(2)
            veil = float(u[1] * self.veil_max) if u[0] < self.veil_fraction else 0.0
        comp = self._compositor(sid)
        spec = comp.spec
        span = self.inp.coarse_span if coarse else self.inp.span
        region = tag_plane_window(tag_corners_px(spec), span * 1.05, self.inp.size, spec.camera.width,
                                  spec.camera.height, margin=12) or (0, 0, spec.camera.width, spec.camera.height)
        shrink = min(1.0, r_tag)
        glare = None
        if self.glare_fraction > 0:  # five draws, only when glare is on (else the stream is as before)
            u = rng.random(5)
            if u[0] < self.glare_fraction:
                x0, y0, x1, y1 = region
                glare = (x0 + u[1] * (x1 - x0), y0 + u[2] * (y1 - y0), (0.1 + 0.4 * u[3]) * max(x1 - x0, y1 - y0),
                         float(0.3 * (self.glare_max / 0.3) ** u[4]))
        img, row, amb = draw_frame(comp, rng, r_tag * spec.tag.size_m, self.dof, self.rot_rad * shrink, pipeline=pipe,
                                   region=region, relight=self.relight, ambient=True, veil=veil, glare=glare)
        return img, amb, region[:2], row, coarse, rng

    def __getitem__(self, i):
        e, i = divmod(i, self.n) if i >= self.n else (self.epoch, i)  # a global index (EpochSampler)
        img, amb, origin, row, coarse, rng = self.draw(i, e)
        inp = self.inp
        c_true = np.asarray(row["tag_corners_px"], float)
        found = True
        if self.corners == "detect":
            from gen.core.detect import find_tag

            c = find_tag(amb, row["tag_family"], row["tag_id"], ecc=False)
            if c is None:
                found, c = False, c_true
            else:
                c = c + np.asarray(origin, float)
        else:
            sigma = rng.uniform(0.0, self.corner_noise_px)
            c = c_true + rng.normal(0.0, 1.0, c_true.shape) * sigma
        x = inp.crop_pair(img, amb, c, coarse, origin=tuple(int(v) for v in origin))
        if self.do_augment:
            x = augment_pair(x, rng)
        d = displacement_tag_units(row)
        span = inp.coarse_span if coarse else inp.span
        vis = is_visible(d, span, row["highlight_size_m"] / row["tag_size_m"])
        t = torch.tensor(d / span * 100.0, dtype=torch.float32)
        item = (inp.tensor(x, inp.pattern(row["tag_family"], row["tag_id"], coarse)), t, torch.tensor(float(vis)), torch.tensor(float(coarse)), torch.tensor(found))
        if self.masks:
            item += (torch.from_numpy(footprints(row, c, span, inp.size)),)
        return item


class EpochSampler(torch.utils.data.Sampler):
    """Shuffled item indices of one epoch as global indices ``epoch * n + i``, so persistent
    DataLoader workers (which keep their scene caches) draw the epoch's items without being
    told the epoch. The order is ``torch.randperm`` under ``seed * 1000003 + epoch``, with or
    without workers."""

    def __init__(self, n: int, seed: int):
        self.n, self.seed, self.epoch = n, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        g = torch.Generator()
        g.manual_seed(self.seed * 1000003 + self.epoch)
        return iter((torch.randperm(self.n, generator=g) + self.epoch * self.n).tolist())


def tagplane_loss(out: torch.Tensor, target: torch.Tensor, vis: torch.Tensor, coarse: torch.Tensor,
                  span_ratio: float, coarse_weight: float = 0.2, logits: torch.Tensor | None = None,
                  masks: torch.Tensor | None = None, seg_weight: float = 1.0,
                  beta: float = 0.5) -> tuple[torch.Tensor, dict]:
    """Loss of a batch: SmoothL1 (``beta``, TrainConfig.tp_beta) on the displacement of visible
    items, in fine-view percent (coarse items' errors scaled by ``span_ratio`` = coarse_span /
    span and weighted by ``coarse_weight``), BCE on visibility, and a Laplace NLL that fits ``log_sigma`` to the
    (detached) displacement error; with footprint ``logits`` (B, 2, S, S) and their true
    ``masks`` (B, 2, S, S) uint8, plus ``seg_weight`` x their per-pixel BCE."""
    import torch.nn.functional as F

    scale = 1.0 + coarse * (span_ratio - 1.0)
    w = vis * (1.0 + coarse * (coarse_weight - 1.0))
    e = (out[:, :2] - target) * scale[:, None]
    reg = (F.smooth_l1_loss(e, torch.zeros_like(e), beta=beta, reduction="none").sum(1) * w).sum() / w.sum().clamp(min=1e-6)
    bce = F.binary_cross_entropy_with_logits(out[:, 2], vis)
    ls = out[:, 3]
    err = e.detach().abs().sum(1)
    nll = ((torch.exp(-ls) * err + ls) * w).sum() / w.sum().clamp(min=1e-6)
    loss = reg + 0.5 * bce + 0.05 * nll
    parts = {"reg": float(reg.detach()), "bce": float(bce.detach()), "nll": float(nll.detach())}
    if logits is not None:  # the centroid head's footprints, per pixel (soft targets: coverage)
        seg = F.binary_cross_entropy_with_logits(logits.float(), masks.float() / 255.0)
        loss = loss + seg_weight * seg
        parts["seg"] = float(seg.detach())
    return loss, parts


@torch.no_grad()
def evaluate_tagplane(model, loader, device, inp: TagPlaneInput, tag_size_m_nominal: float = 0.1) -> dict:
    """Validation of a tag-plane model on items through the detector.

    Reports, on fine-view items whose highlight is visible, the displacement error in tag
    sides x 1000 ("per mille"; 1 ‰ is 0.1 mm on a 0.10 m tag): mean, median and p95; the visibility
    accuracy over all items; and the detector's misses (left out)."""
    model.eval()
    errs, vis_ok, n_vis, misses = [], 0, 0, 0
    for x, t, vis, coarse, found, *_ in loader:
        misses += int((~found).sum())
        keep = found
        if not keep.any():
            continue
        x, t, vis, coarse = x[keep], t[keep], vis[keep], coarse[keep]
        o = model(x.to(device), coarse=coarse.to(device)).float().cpu()
        vis_ok += int(((o[:, 2] > 0).float() == vis).sum())
        n_vis += len(x)
        fine = (vis > 0.5) & (coarse < 0.5)
        if fine.any():
            errs.append(torch.linalg.norm(o[fine, :2] - t[fine], dim=1) * inp.span * 10.0)  # percent of crop -> per mille of tag
    out = {"val_frames": n_vis, "val_tag_misses": misses,
           "val_visibility_acc": vis_ok / n_vis if n_vis else float("nan")}
    if errs:
        e = torch.cat(errs).numpy()
        out.update(val_l2_mean_permille=float(e.mean()), val_l2_median_permille=float(np.median(e)),
                   val_l2_p95_permille=float(np.percentile(e, 95)))
    return out
