"""ResNet offset regressor and checkpoints.

Checkpoints and ``--weights`` files are read with ``torch.load(weights_only=True)`` only
(tensors and plain values; docs/design.md#loading-shared-files-safely)."""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torchvision

from gen.core.errors import ProcamError
from gen.core.spec import SPECULAR_CLAMP

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_KEYS = {"model", "optimizer", "scheduler", "epoch", "step", "meta", "best"}  # what save_checkpoint writes
META_DEFAULTS = {"tp_head": "pooled", "tp_prior": False, "in_channels": 6, "tp_specular_clamp": SPECULAR_CLAMP}
"""What a key means when a checkpoint's meta lacks it (one written before the key existed, or a
full/roi run, which has none of them)."""


def meta_value(meta: dict, key: str):
    """``meta[key]``, or :data:`META_DEFAULTS`'s value when it is absent (None if it has none)."""
    return meta.get(key, META_DEFAULTS.get(key))
_WEIGHTS = {"resnet18": "ResNet18_Weights", "resnet34": "ResNet34_Weights", "resnet50": "ResNet50_Weights"}


def _pooled_features(model, x):
    """Pooled backbone features (B, C) before the head (both networks)."""
    n = model.net
    x = (x - model.mean) / model.std
    x = n.maxpool(n.relu(n.bn1(n.conv1(x))))
    x = n.layer4(n.layer3(n.layer2(n.layer1(x))))
    return torch.flatten(n.avgpool(x), 1)


class OffsetRegressor(nn.Module):
    """torchvision ResNet with its fc replaced by ``Linear(features, n_out)``.

    Input (B, 3, H, W) float in [0, 1] (normalised inside with ImageNet statistics);
    output (B, n_out): the correction in label units (m * label_scale).
    """

    def __init__(self, backbone: str, n_out: int):
        super().__init__()
        net = getattr(torchvision.models, backbone)(weights=None)
        net.fc = nn.Linear(net.fc.in_features, n_out)
        nn.init.zeros_(net.fc.bias)
        nn.init.normal_(net.fc.weight, std=1e-3)
        self.net = net
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def forward(self, x):
        return self.net((x - self.mean) / self.std)

    def features(self, x):
        return _pooled_features(self, x)


class TagPlaneNet(nn.Module):
    """The rig-invariant network: a tag-plane crop (and its ambient twin) -> displacement.

    Input (B, 6, S, S) float in [0, 1]: the frame and the ambient frame (projector black),
    both rectified to the tag plane (train.roi.tag_plane_crop). Output (B, 4):
    ``[dx, dy]`` the highlight's displacement from the tag's centre in crop units x 100
    (percent of the crop's side; x right, y up), ``vis`` a logit that the highlight's
    centre is in the crop, ``log_sigma`` the log of the expected absolute error of
    ``[dx, dy]`` (same units). docs/design.md#the-learned-corrector.

    ``head``: ``pooled`` regresses all four from the globally pooled last stage.
    ``centroid`` adds a small feature-pyramid decoder (layers 1-3 to stride 4, upsampled and
    joined with a two-layer full-resolution branch on the input) that segments the
    highlight's and the tag's footprints in the crop (:meth:`maps`, logits at (S, S));
    ``[dx, dy]`` is then the difference of the two footprints' centroids plus the pooled
    head's residual (which carries the highlight clipped by the crop's edge), so the
    position is read where it is seen instead of being regressed through global pooling.

    ``prior`` (centroid head with the added-light channel): the footprints' logits start
    from an analytic estimate, and the decoder learns its correction (its output convolution
    starts at zero). The highlight's prior is the thresholded added light,
    ``gain x (L - level)`` (L the raw seventh channel in [0, 1); gain and level learned); the
    tag's is ``k x (2 coverage - 1)`` of the square the rectification puts the detected tag
    on (``S / span`` px across, centred; ``spans`` = (fine, coarse) tag sides across the crop,
    the view given per item as ``coarse``), so at the start the displacement is the added
    light's centroid from the detector's tag centre. docs/design.md, "The footprint prior".
    """

    OUT = 4
    HEADS = ("pooled", "centroid")
    PRIOR_INIT = (12.0, 0.45, 6.0)
    """The prior's starting values: the highlight's gain (logit per unit of added light) and
    level (the added light at logit 0; inside a highlight it reads 0.5-0.95 on the demo's
    data, outside 0.1 in the median and up to 0.5 on black ink), and the tag's logit k."""

    def __init__(self, backbone: str, in_channels: int = 6, head: str = "pooled", prior: bool = False,
                 spans: tuple[float, float] = (2.0, 6.0)):
        super().__init__()
        if head not in self.HEADS:
            raise ValueError(f"head must be one of {self.HEADS}, not {head!r}")
        if prior and (head != "centroid" or in_channels != 7):
            raise ValueError("the footprint prior needs the centroid head and the added-light channel (7 inputs)")
        net = getattr(torchvision.models, backbone)(weights=None)
        net.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        net.fc = nn.Linear(net.fc.in_features, self.OUT)
        nn.init.zeros_(net.fc.bias)
        nn.init.normal_(net.fc.weight, std=1e-3)
        self.net, self.head = net, head
        reps, extra = divmod(in_channels, 3)  # frame, ambient (ImageNet statistics), added light (0.25 +- 0.25)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN * reps + (0.25,) * extra).view(1, -1, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD * reps + (0.25,) * extra).view(1, -1, 1, 1))
        if head == "centroid":
            chans = [getattr(net, f"layer{k}")[-1].conv1.in_channels for k in (1, 2, 3)]  # what layers 1-3 put out
            w = 64
            self.lat = nn.ModuleList(nn.Conv2d(c, w, 1) for c in chans)
            self.seg = nn.Sequential(nn.Conv2d(w, w, 3, padding=1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True),
                                     nn.Conv2d(w, w // 4, 1))
            f = w // 4  # a full-resolution branch on the input, so edges land to a fraction of a pixel
            self.full = nn.Sequential(nn.Conv2d(in_channels, f, 3, padding=1, bias=False), nn.BatchNorm2d(f),
                                      nn.ReLU(inplace=True), nn.Conv2d(f, f, 3, padding=1, bias=False),
                                      nn.BatchNorm2d(f), nn.ReLU(inplace=True))
            self.out = nn.Conv2d(2 * f, 2, 3, padding=1)
        self.prior, self.spans = prior, tuple(float(v) for v in spans)
        if prior:
            g, level, k = self.PRIOR_INIT
            self.prior_hl = nn.Parameter(torch.tensor([g, level]))
            self.prior_tag = nn.Parameter(torch.tensor(k))
            nn.init.zeros_(self.out.weight)  # the decoder's correction starts at zero: logits = the prior
            nn.init.zeros_(self.out.bias)

    def prior_logits(self, x, coarse=None) -> torch.Tensor:
        """(B, 2, S, S) the footprints' prior logits from the raw input ``x`` (B, 7, S, S) in
        [0, 1]; ``coarse``: None or a bool (every item) or (B,) (per item): the coarse view."""
        B, _, S, _ = x.shape
        hl = self.prior_hl[0] * (x[:, 6].float() - self.prior_hl[1])
        c = torch.as_tensor(False if coarse is None else coarse, device=x.device).reshape(-1).bool().expand(B)
        span = torch.where(c, self.spans[1], self.spans[0])
        r = (torch.arange(S, device=x.device, dtype=torch.float32) + 0.5 - S / 2).abs()  # pixel centre to crop centre, px
        cov = (0.5 + S / (2 * span)[:, None] - r[None]).clamp(0.0, 1.0)  # (B, S): per axis, exact for the square
        tag = self.prior_tag * (2.0 * cov[:, :, None] * cov[:, None, :] - 1.0)
        return torch.stack([hl, tag], dim=1)

    def _trunk(self, x):
        n = self.net
        x = n.maxpool(n.relu(n.bn1(n.conv1(x))))
        f1 = n.layer1(x)
        f2 = n.layer2(f1)
        f3 = n.layer3(f2)
        return f1, f2, f3, n.layer4(f3)

    def maps(self, x, coarse=None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(out (B, 4), logits (B, 2, S, S) or None): the output and, for ``centroid``, the
        highlight's (channel 0) and the tag's (channel 1) footprint logits per crop pixel.
        ``coarse`` (None, a bool or (B,)): which view each item is, for the prior's tag square."""
        import torch.nn.functional as F

        raw, x = x, (x - self.mean) / self.std
        f1, f2, f3, f4 = self._trunk(x)
        o = self.net.fc(torch.flatten(self.net.avgpool(f4), 1))
        if self.head == "pooled":
            return o, None
        p = self.lat[2](f3)
        p = F.interpolate(p, size=f2.shape[-2:], mode="bilinear", align_corners=False) + self.lat[1](f2)
        p = F.interpolate(p, size=f1.shape[-2:], mode="bilinear", align_corners=False) + self.lat[0](f1)
        p = F.interpolate(self.seg(p), size=x.shape[-2:], mode="bilinear", align_corners=False)
        logits = self.out(torch.cat([p, self.full(x)], dim=1))
        if self.prior:
            logits = logits + self.prior_logits(raw, coarse)
        return torch.cat([o[:, :2] + footprint_displacement(logits), o[:, 2:]], dim=1), logits

    def forward(self, x, with_maps: bool = False, coarse=None):
        """(B, 4); with ``with_maps``, :meth:`maps`'s pair (for training through DDP).
        ``coarse``: as :meth:`maps` (only the prior reads it)."""
        if with_maps:
            return self.maps(x, coarse)
        if self.head == "pooled":
            return self.net((x - self.mean) / self.std)
        return self.maps(x, coarse)[0]

    def features(self, x):
        return _pooled_features(self, x)


def footprint_displacement(logits: torch.Tensor) -> torch.Tensor:
    """(B, 2): centroid of footprint 0 minus centroid of footprint 1, percent of the crop
    (x right, y up), from logits (B, 2, S, S) weighted by their sigmoid. Crop pixel
    (c, r) sits at ``x = ((c + 0.5) / S - 0.5) * 100``, ``y = (0.5 - (r + 0.5) / S) * 100``
    (gen.core.tagimage.tag_plane_crop_matrix)."""
    S = logits.shape[-1]
    t = (torch.arange(S, device=logits.device, dtype=torch.float32) + 0.5) / S - 0.5
    p = torch.sigmoid(logits.float())
    m = p.sum((2, 3)).clamp(min=1e-3)  # (B, 2)
    cx = (p * t.view(1, 1, 1, S)).sum((2, 3)) / m
    cy = -(p * t.view(1, 1, S, 1)).sum((2, 3)) / m
    return torch.stack([cx[:, 0] - cx[:, 1], cy[:, 0] - cy[:, 1]], dim=1) * 100.0


def build_model(meta: dict) -> nn.Module:
    """The (untrained) network a checkpoint's meta describes."""
    if meta["input"] == "tagplane":
        return TagPlaneNet(meta["backbone"], int(meta_value(meta, "in_channels")), meta_value(meta, "tp_head"),
                           bool(meta_value(meta, "tp_prior")), (float(meta["tp_span"]), float(meta["tp_coarse_span"])))
    return OffsetRegressor(meta["backbone"], len(meta["axes"]))


def load_backbone_weights(model: nn.Module, backbone: str, weights: str, field: str = "--weights") -> None:
    """imagenet | none | PATH (a torchvision state dict, or a procam checkpoint); the fc stays new.

    PATH is read by :func:`load_plain` (tensors and plain values only, no code runs); errors
    name ``field`` (the flag that gave ``weights``)."""
    if weights == "none":
        return
    if weights == "imagenet":
        enum = getattr(torchvision.models, _WEIGHTS[backbone]).IMAGENET1K_V1
        import contextlib
        import io

        try:
            with contextlib.redirect_stdout(io.StringIO()):  # torch prints "Downloading: ..." first
                state = enum.get_state_dict(progress=False)
        except Exception as e:  # no network and no cached copy
            raise ProcamError(field, f"ImageNet weights for {backbone} are not available offline ({type(e).__name__})",
                              "imagenet", hint="pass --weights none or --weights PATH to a local state dict") from None
    else:
        if not Path(weights).is_file():
            raise ProcamError(field, "no such file", weights, hint="use imagenet, none or a path")
        state = load_plain(weights, field, "weights file")
        if isinstance(state, dict) and "model" in state and "meta" in state:
            state = check_checkpoint(state, field, weights)["model"]
            state = {k[len("net."):]: v for k, v in state.items() if k.startswith("net.")}
        elif not _is_state_dict(state):
            raise ProcamError(field, "not a state dict (names -> tensors) or a procam checkpoint", weights)
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    w1 = model.net.conv1.weight
    if "conv1.weight" in state and state["conv1.weight"].shape[1] != w1.shape[1] and w1.shape[1] >= 6 \
            and state["conv1.weight"].shape[1] == 3:  # RGB filters onto (frame, ambient): halved on each
        reps, extra = divmod(w1.shape[1], 3)
        w = state["conv1.weight"].repeat(1, reps, 1, 1) / reps
        state["conv1.weight"] = torch.cat([w, torch.zeros(w.shape[0], extra, *w.shape[2:])], 1)  # added light: from 0
    try:
        missing, unexpected = model.net.load_state_dict(state, strict=False)
    except RuntimeError:  # a key of the right name with the wrong shape
        raise ProcamError(field, f"does not fit {backbone} (tensor shapes differ)", weights) from None
    if unexpected or [m for m in missing if not m.startswith("fc.")]:
        raise ProcamError(field, f"does not fit {backbone} (missing {len(missing)}, unexpected {len(unexpected)} keys)", weights)


def _is_plain(v) -> bool:
    """JSON-like values only: dict (str keys), list, tuple, str, int, float, bool, None."""
    if isinstance(v, dict):
        return all(isinstance(k, str) and _is_plain(x) for k, x in v.items())
    if isinstance(v, (list, tuple)):
        return all(_is_plain(x) for x in v)
    return v is None or isinstance(v, (str, int, float, bool))


def _is_state_dict(v) -> bool:
    return isinstance(v, dict) and all(isinstance(k, str) and isinstance(t, torch.Tensor) for k, t in v.items())


def save_checkpoint(path, model, optimizer, scheduler, epoch: int, step: int, meta: dict, best: float,
                    plan: dict | None = None) -> None:
    """Write a checkpoint atomically: tensors, optimizer/scheduler state and a plain-typed ``meta``.

    ``meta`` (and ``plan``, the run's time budget: train.budget.RunClock.state) must hold
    plain values only (:func:`_is_plain`) so that :func:`load_checkpoint` reads it back with
    ``weights_only=True``."""
    from gen.core.io import atomic_path

    if not (_is_plain(meta) and _is_plain(plan)):
        raise TypeError("checkpoint meta must hold plain values only (dict, list, str, numbers, bool, None)")
    state = {"model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
             "optimizer": optimizer.state_dict() if optimizer else None,
             "scheduler": scheduler.state_dict() if scheduler else None,
             "epoch": epoch, "step": step, "meta": meta, "best": best}
    if plan is not None:
        state["plan"] = plan
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(state, tmp)


def load_plain(path, field: str, what: str = "checkpoint"):
    """``torch.load(weights_only=True)``: tensors and plain containers, no other object is built.

    A file that would build any other object (a pickle ``GLOBAL`` outside torch's allow-list,
    e.g. ``posix.system``) is refused before anything in it runs; the error names the global.
    docs/design.md#loading-shared-files-safely."""
    import pickle

    p = Path(path)
    if not p.is_file():
        raise ProcamError(field, f"no such {what}", str(path))
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        try:
            unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(p)  # reads opcodes, runs nothing
        except Exception:
            unsafe = []
        if unsafe:
            raise ProcamError(field, f"refused: loading this {what} would call {', '.join(unsafe[:3])} (procam loads "
                                     "only tensors and plain values; nothing in the file was run)", str(path)) from None
    except Exception:
        pass
    raise ProcamError(field, f"corrupt or foreign {what} (not a procam .pt)", str(path))


def check_checkpoint(ck, field: str, path) -> dict:
    """``ck`` if it is a procam checkpoint whose meta and tensors fit each other, else ProcamError.

    Meta: backbone, dof, axes, label_scale, input, full_size, roi_size, roi_side_m (plain
    values); model: the state dict of ``OffsetRegressor(backbone, len(axes))``, key by key
    and shape by shape (checked on the meta device: nothing is allocated)."""
    from gen.core.geometry import DOF_AXES

    def bad(why):
        return ProcamError(field, f"not a procam checkpoint ({why})", str(path))

    if not isinstance(ck, dict) or not _KEYS <= ck.keys():
        raise bad(f"expected a dict with {', '.join(sorted(_KEYS))}")
    meta = ck["meta"]
    if not isinstance(meta, dict) or not _is_plain(meta):
        raise bad("meta must be a dict of plain values")
    if "plan" in ck and not (isinstance(ck["plan"], dict) and _is_plain(ck["plan"])
                             and isinstance(ck["plan"].get("total_steps"), int)):
        raise bad("plan must be a dict of plain values with an integer total_steps")
    num = (int, float)
    for k, t in (("backbone", str), ("dof", str), ("axes", list), ("label_scale", num), ("input", str),
                 ("full_size", int), ("roi_size", int), ("roi_side_m", num)):
        if isinstance(meta.get(k), bool) or not isinstance(meta.get(k), t):
            raise bad(f"meta.{k} missing or of the wrong type")
    if meta["backbone"] not in _WEIGHTS or meta["dof"] not in DOF_AXES or list(DOF_AXES[meta["dof"]]) != meta["axes"] \
            or meta["input"] not in ("full", "roi", "tagplane") or not meta["label_scale"] > 0:
        raise bad(f"meta names backbone {meta['backbone']!r}, dof {meta['dof']!r}, input {meta['input']!r}")
    if not (isinstance(ck["epoch"], int) and isinstance(ck["step"], int) and isinstance(ck["best"], (int, float))):
        raise bad("epoch and step must be integers and best a number")
    if not _is_state_dict(ck["model"]) or not all(v is None or isinstance(v, dict) for v in (ck["optimizer"], ck["scheduler"])):
        raise bad("model must be a state dict, optimizer and scheduler dicts")
    if meta["input"] == "tagplane":
        for k in ("tp_span", "tp_coarse_span"):
            if isinstance(meta.get(k), bool) or not isinstance(meta.get(k), num) or not meta[k] > 0:
                raise bad(f"meta.{k} missing or not a positive number")
        if isinstance(meta.get("tp_size"), bool) or not isinstance(meta.get("tp_size"), int) or meta["tp_size"] < 8:
            raise bad("meta.tp_size missing or not an integer >= 8")
        if meta["tp_coarse_span"] < meta["tp_span"]:
            raise bad("meta.tp_coarse_span is smaller than meta.tp_span")
        if meta.get("in_channels") not in (6, 7):
            raise bad("meta.in_channels must be 6 (frame and ambient frame) or 7 (and the added light)")
        if meta_value(meta, "tp_head") not in TagPlaneNet.HEADS:
            raise bad(f"meta.tp_head must be one of {', '.join(TagPlaneNet.HEADS)}")
        if not isinstance(meta_value(meta, "tp_prior"), bool):
            raise bad("meta.tp_prior must be true or false")
        if meta_value(meta, "tp_prior") and (meta_value(meta, "tp_head") != "centroid" or meta["in_channels"] != 7):
            raise bad("meta.tp_prior needs meta.tp_head centroid and meta.in_channels 7")
        c = meta_value(meta, "tp_specular_clamp")
        if isinstance(c, bool) or not isinstance(c, num) or not (c == 0 or c >= 1):
            raise bad("meta.tp_specular_clamp must be 0 (off) or a number >= 1")
    with torch.device("meta"):
        want = {k: v.shape for k, v in build_model(meta).state_dict().items()}
    got = {k: v.shape for k, v in ck["model"].items()}
    if got != want:
        diff = sorted(set(got) ^ set(want)) or [k for k in want if got[k] != want[k]]
        raise bad(f"its tensors do not fit a {meta['backbone']} with {len(meta['axes'])} outputs, e.g. {diff[0]}")
    return ck


def load_checkpoint(path, field: str = "--model") -> dict:
    """A procam checkpoint, loaded by :func:`load_plain` and checked by :func:`check_checkpoint`."""
    p = Path(path)
    if not p.is_file():
        raise ProcamError(field, "no such checkpoint", str(path))
    return check_checkpoint(load_plain(p, field), field, path)


def model_from_checkpoint(ck: dict) -> nn.Module:
    """The eval-mode model of a checked checkpoint (``load_checkpoint``)."""
    m = build_model(ck["meta"])
    m.load_state_dict(ck["model"])
    return m.eval()
