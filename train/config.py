"""Training configuration (frozen dataclass; every field can come from TOML or the CLI)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from gen.core.errors import ProcamError
from gen.core.spec import SPECULAR_CLAMP


@dataclass(frozen=True)
class TrainConfig:
    data: str = ""
    """Dataset folder made by ``procam gen``."""
    out: str = ""
    """Run folder: config.toml, metrics.csv, TensorBoard logs, last.pt, best.pt."""
    backbone: Literal["auto", "resnet50", "resnet34", "resnet18"] = "auto"
    """torchvision ResNet; the final fc is replaced by a regression head. auto: resnet50 on
    CUDA, resnet18 on CPU (the CPU recipe, docs/design.md#the-learned-corrector)."""
    weights: str = "auto"
    """imagenet (torchvision's ImageNet-1k weights), none (random init), a path to a state
    dict, or auto: imagenet on CUDA, none on CPU."""
    input: Literal["tagplane", "full", "roi"] = "tagplane"
    """tagplane: frame and ambient frame rectified to the detected tag's plane, target the
    highlight's displacement there (rig-invariant); full: the whole frame -> projector
    offset (the paper's formulation); roi: a metric crop centred on the tag -> offset."""
    tp_size: int = 160
    """tagplane: side of the rectified crop (px)."""
    tp_span: float = 2.0
    """tagplane: fine view's side in tag sides (2.0 at 160 px = 80 px per tag side)."""
    tp_coarse_span: float = 6.0
    """tagplane: coarse view's side in tag sides (the recovery step's wider view)."""
    tp_head: Literal["pooled", "centroid"] = "centroid"
    """tagplane: centroid (the default; the 60-minute CPU recipe's and the demo's head): the
    displacement read from the highlight's and the tag's footprints, segmented per pixel
    (train.model.TagPlaneNet; trained with their true masks); pooled: regressed from the
    globally pooled last stage (the earlier default; its result varies between datasets by
    more than the closed loop's bars, docs/design.md, "The learned corrector")."""
    tp_added_light: bool = True
    """tagplane: a seventh input channel, the projector's light over the ambient's per pixel
    (train.tagplane.added_light: albedo- and colour-invariant), computed from the two crops."""
    tp_specular_clamp: float = SPECULAR_CLAMP
    """tagplane, added light: where the tag's cells are known (its family and id), the ambient
    is read as at most this many times the tag's own ink or paper level, so that a lamp's
    mirror image on a glossy tag does not sink the projector's ratio to the room's light
    there (gen.core.tagimage.specular_free_ambient; docs/design.md, "Specular ambient"). A
    multiple of the level, >= 1; 0: off. Recorded in the checkpoint and used at inference."""
    tp_prior: bool = True
    """tagplane, centroid head: the footprints start from an analytic estimate (the added
    light thresholded for the highlight, the detected tag's square for the tag) and the
    decoder learns its correction (train.model.TagPlaneNet; docs/design.md, "The footprint
    prior"). Needs tp_added_light; the pooled head ignores it."""
    tp_beta: float = 0.05
    """tagplane: where the displacement loss turns from quadratic to linear (SmoothL1 beta,
    percent of the crop side; 0.05 = 0.1 mm on a 0.10 m tag at span 2, 0.5 = 1 mm). Smaller
    keeps the full L1 pull on sub-millimetre errors."""
    tp_coarse_fraction: float = 0.2
    """tagplane: fraction of training items drawn in the coarse view."""
    tp_corner_noise_px: float = 0.5
    """tagplane: largest std of the Gaussian noise on the true tag corners used to rectify
    training items (px); each item draws its std in [0, this]."""
    tp_camera_fraction: float = 0.5
    """tagplane: fraction of training items whose sensor noise, optical blur and JPEG are
    re-drawn from the tp_camera_* ranges instead of the scene's own (a rig's camera can be
    noisier, softer and more compressed than the dataset's ranges); 0 = never."""
    tp_camera_noise: float = 0.012
    """tagplane: largest shot- and read-noise std of a re-drawn camera (linear, full scale 1;
    each drawn uniformly in [0, this]). 0.012 is a small webcam sensor in a dim room."""
    tp_camera_blur_px: float = 1.3
    """tagplane: largest optical blur of a re-drawn camera (Gaussian sigma, camera px)."""
    tp_camera_jpeg_min: int = 45
    """tagplane: lowest JPEG quality of a re-drawn camera (drawn in [this, 100])."""
    tp_camera_joint: float = 0.0
    """tagplane: how far a re-drawn camera's shot noise, read noise, blur and JPEG move
    together (fraction, in [0, 1]): each is drawn at ``(1 - joint) * u + joint * q`` of its
    range, ``u`` its own uniform and ``q`` one shared by the four, as a cheap camera is noisy,
    soft and compressed at once. 0 = each on its own (the recipe; its items are as before)."""
    tp_light_level_max: float = 4.0
    """tagplane: the largest room light level (the factor on world strength and lamp power,
    gen.config.RandomizeConfig.light_level; default.toml draws 0.6-1.6) that training items
    are relit with: each item draws its level uniformly from the dataset's lowest to this,
    instead of over the dataset's own range (validation keeps the dataset's). A brighter room
    lowers the projector's light against the room's, which with a noisy camera hides the
    highlight's light on dark ink, where its edges lie when it is on the tag. 0 = the
    dataset's own range (the recipe before 12-21). docs/design.md, "Brighter rooms"."""
    tp_veil_fraction: float = 0.0
    """tagplane: fraction of training items given a veil (gen.core.transport.draw_frame's
    ``veil``): light that the projector does not change, added to both frames, as a glossy
    tag's or table's reflection of the room, or a lens's glare. It hides the highlight's light
    on dark ink, so the network must find the highlight's hidden edges from the visible ones;
    0 = never."""
    tp_veil: float = 0.3
    """tagplane: largest veil, as a fraction of the window's mean ambient light (each veiled
    item draws its own in [0, this])."""
    tp_glare_fraction: float = 0.0
    """tagplane: fraction of training items given a lamp's glare (gen.core.transport.draw_frame's
    ``glare``): a soft spot of the room's light, which the projector does not change, added to
    both frames, as a lamp's reflection on a glossy tag; the brightest clip the camera, so the
    network learns to read the highlight around what it cannot see. 0 = never (the default:
    0.25 was tried on trial seed 8 and not kept, docs/design.md, "Lamp glare")."""
    tp_glare: float = 30.0
    """tagplane: largest glare peak, as a multiple of the window's mean ambient light (each
    item draws its peak log-uniformly in [0.3, this]; tens clip the camera)."""
    tp_echo: int = 1
    """tagplane: epochs trained on each drawn epoch's items (data echoing: Choi et al., 2019).
    Epoch ``e`` trains on the items drawn for epoch ``e - e % tp_echo``, kept in memory
    (about 0.8 MB an item at 160 px: ``frames_per_epoch`` of them) and dealt out in a new
    order; an echo epoch costs only the network's share of a step (about two thirds of it on
    2 CPU cores: echo epochs ran 1.55x a drawn epoch's items/s, docs/design.md, "Data echoing
    for the demo"), so a time budget fits more steps, of fewer distinct items. 1: every epoch draws its own (the recipe). A run resumed inside a
    cycle draws its cycle's items again."""
    val_frames: int = 128
    """tagplane: validation items (drawn once from the validation scenes, through the detector)."""
    full_size: int = 700
    """Side the whole frame is resized to for ``input = full`` (px)."""
    roi_size: int = 128
    """Side of the ROI crop fed to the network (px)."""
    roi_side_m: float = 0.25
    """Metric side of the ROI on the table (m), from the tag's known size and its image."""
    source: Literal["disk", "onthefly"] = "onthefly"
    """disk: the dataset's PNG frames; onthefly: new offsets composited from the scenes' bases."""
    frames_per_epoch: int = 3200
    """On-the-fly frames per epoch (disk: all training frames). The default with ``epochs``
    is the 60-minute CPU recipe: 600 steps of 32."""
    epochs: int = 6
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
    channels_last: bool = True
    """Train the network in the NHWC memory layout (``torch.channels_last``), on CUDA (tensor
    cores) and CPU (oneDNN's convolutions: 1.16-1.27x the loop's images/s on 2 cores,
    benchmarks/train_layout.py). The same arithmetic in another order: the weights agree to
    float rounding, not bit for bit, with ``--no-channels-last``."""
    cpu_autocast: Literal["off", "bf16", "auto"] = "off"
    """Mixed precision on CPU. ``bf16``: the network's forward runs under
    ``torch.autocast("cpu", torch.bfloat16)`` (oneDNN's convolutions and matrix products in
    bfloat16, an 8-bit mantissa; the weights, AdamW's state, the loss and the footprints'
    centroids stay float32, so no loss scaling); ``auto``: bf16 where the CPU has native
    bfloat16 arithmetic (AVX512-BF16 or AMX: :func:`cpu_bf16_native`), else off; ``off``:
    float32. The trained weights are float32 and predict in float32 either way. On CUDA the
    network trains under float16 autocast whatever this says. docs/design.md, "Mixed precision
    on the CPU"."""
    scene_cache_mb: int = 4096
    """On-the-fly sources: memory (MiB) of stored scenes (bases and projector maps, about
    54 MiB a 700 x 700 scene) each data-loading process keeps between items, oldest out
    first. A scene not kept is read again (1-2 s) when next drawn; the default holds 76 such
    scenes (the CPU recipe trains on 47, configs/train_cpu.toml). Each worker holds its own."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto: CUDA when present, else CPU."""
    seed: int = 0
    """Seed of initialisation, data order and on-the-fly draws."""
    max_steps: int = 0
    """Stop after this many optimizer steps in total (0 = no limit); for smoke runs."""
    time_budget_min: float = -1.0
    """Wall-clock budget of the whole run (min), from start to its last checkpoint. The run
    times its steps 5-25 and sets its length to the steps that fit (never more than epochs x
    frames_per_epoch / batch_size), validations reserved, then again at each epoch's end; the
    cosine's phase stays continuous and reaches 0 at the last step; a hard stop catches a
    machine that slows within an epoch. -1 = auto: 59 on CPU (the
    CPU recipe's bar), none on CUDA; 0 = none. docs/design.md, "A time budget instead of a
    step count"."""
    val_fraction: float = 0.15
    """Fraction of the training split's scenes held out for validation and best.pt (by scene:
    the last ones by index, at least one when there are two or more). The test split is never
    read during training."""

    def check(self):
        out = []
        for n in ("epochs", "batch_size", "roi_size", "full_size", "frames_per_epoch", "tp_size", "val_frames"):
            if getattr(self, n) < 1:
                out.append((n, "must be >= 1", getattr(self, n)))
        for n in ("lr", "label_scale", "roi_side_m", "tp_span", "tp_coarse_span", "tp_beta"):
            if not getattr(self, n) > 0:
                out.append((n, "must be positive", getattr(self, n)))
        if self.tp_echo < 1:
            out.append(("tp_echo", "must be >= 1 (1 = no echo)", self.tp_echo))
        if not 0 <= self.tp_coarse_fraction < 1:
            out.append(("tp_coarse_fraction", "must lie in [0, 1)", self.tp_coarse_fraction))
        if self.input == "tagplane" and self.tp_head == "centroid" and self.tp_prior and not self.tp_added_light:
            out.append(("tp_prior", "needs tp_added_light (the highlight's prior is the added light); "
                                    "pass --no-tp-prior or --tp-added-light", self.tp_prior))
        if not 0 <= self.tp_light_level_max <= 100:
            out.append(("tp_light_level_max", "must lie in [0, 100] (0 = the dataset's range)", self.tp_light_level_max))
        if not 0 <= self.tp_veil_fraction <= 1:
            out.append(("tp_veil_fraction", "must lie in [0, 1]", self.tp_veil_fraction))
        if not (self.tp_specular_clamp == 0 or 1 <= self.tp_specular_clamp <= 100):
            out.append(("tp_specular_clamp", "must be 0 (off) or lie in [1, 100] (multiple of the tag's own level)",
                        self.tp_specular_clamp))
        if not 0 <= self.tp_glare_fraction <= 1:
            out.append(("tp_glare_fraction", "must lie in [0, 1]", self.tp_glare_fraction))
        if not 0.3 <= self.tp_glare <= 1000:
            out.append(("tp_glare", "must lie in [0.3, 1000] (multiple of the mean ambient)", self.tp_glare))
        if not 0 <= self.tp_veil <= 5:
            out.append(("tp_veil", "must lie in [0, 5] (fraction of the mean ambient)", self.tp_veil))
        if not 0 <= self.tp_camera_fraction <= 1:
            out.append(("tp_camera_fraction", "must lie in [0, 1]", self.tp_camera_fraction))
        if not 0 <= self.tp_camera_noise <= 0.1:
            out.append(("tp_camera_noise", "must lie in [0, 0.1]", self.tp_camera_noise))
        if not 0 <= self.tp_camera_blur_px <= 5:
            out.append(("tp_camera_blur_px", "must lie in [0, 5] px", self.tp_camera_blur_px))
        if not 1 <= self.tp_camera_jpeg_min <= 100:
            out.append(("tp_camera_jpeg_min", "must lie in [1, 100]", self.tp_camera_jpeg_min))
        if not 0 <= self.tp_camera_joint <= 1:
            out.append(("tp_camera_joint", "must lie in [0, 1]", self.tp_camera_joint))
        if not 0 <= self.tp_corner_noise_px <= 5:
            out.append(("tp_corner_noise_px", "must lie in [0, 5] px", self.tp_corner_noise_px))
        if self.tp_coarse_span < self.tp_span:
            out.append(("tp_coarse_span", f"must be at least tp_span ({self.tp_span})", self.tp_coarse_span))
        if self.input == "tagplane" and self.source != "onthefly":
            out.append(("source", "input tagplane trains on the fly (it needs the ambient frame)", self.source))
        if not (self.time_budget_min == -1 or self.time_budget_min >= 0):
            out.append(("time_budget_min", "must be -1 (auto), 0 (none) or positive minutes", self.time_budget_min))
        if not 0 <= self.val_fraction < 1:
            out.append(("val_fraction", "must lie in [0, 1)", self.val_fraction))
        for n in ("workers", "threads", "max_steps", "seed", "scene_cache_mb"):
            if getattr(self, n) < 0:
                out.append((n, "must be >= 0", getattr(self, n)))
        return out


CPU_BUDGET_MIN = 59.0
"""``time_budget_min = -1`` on CPU: 59 minutes, so that the command with its start-up fits issue 14's 60."""


def resolve_budget_s(cfg: TrainConfig, device) -> float | None:
    """The run's time budget in seconds, or None for none (``time_budget_min``, ``auto`` resolved)."""
    m = cfg.time_budget_min
    if m == -1:
        m = 0.0 if getattr(device, "type", str(device)) == "cuda" else CPU_BUDGET_MIN
    return m * 60.0 if m > 0 else None


def cpu_bf16_native() -> bool:
    """Whether this CPU has native bfloat16 arithmetic for oneDNN (AVX512-BF16 or AMX tiles).
    Without it bfloat16 is emulated and slower than float32."""
    import torch

    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # a torch without these probes: assume none
        return False


def resolve_cpu_autocast(cfg: TrainConfig, device) -> bool:
    """Whether the network trains under CPU bfloat16 autocast (``cpu_autocast``, ``auto``
    resolved); always False on CUDA (which uses float16 autocast)."""
    if getattr(device, "type", str(device)) == "cuda" or cfg.cpu_autocast == "off":
        return False
    return cfg.cpu_autocast == "bf16" or cpu_bf16_native()


def resolve_device(name: str):
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise ProcamError("--device", "CUDA is not available on this machine", "cuda", hint="use --device cpu or auto")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def resolve_recipe(cfg: TrainConfig, device) -> tuple[str, str]:
    """(backbone, weights) with ``auto`` resolved: ResNet-50 + ImageNet on CUDA, ResNet-18 from
    scratch on CPU."""
    cuda = getattr(device, "type", str(device)) == "cuda"
    backbone = cfg.backbone if cfg.backbone != "auto" else ("resnet50" if cuda else "resnet18")
    weights = cfg.weights if cfg.weights != "auto" else ("imagenet" if cuda else "none")
    return backbone, weights
