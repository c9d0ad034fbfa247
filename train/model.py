"""ResNet offset regressor and checkpoints."""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torchvision

from gen.errors import ProcamError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_WEIGHTS = {"resnet18": "ResNet18_Weights", "resnet34": "ResNet34_Weights", "resnet50": "ResNet50_Weights"}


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
        """Pooled backbone features (B, C) before the head."""
        n = self.net
        x = (x - self.mean) / self.std
        x = n.maxpool(n.relu(n.bn1(n.conv1(x))))
        x = n.layer4(n.layer3(n.layer2(n.layer1(x))))
        return torch.flatten(n.avgpool(x), 1)


def load_backbone_weights(model: OffsetRegressor, backbone: str, weights: str) -> None:
    """imagenet | none | PATH (a torchvision state dict, or a procam checkpoint); the fc stays new."""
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
            raise ProcamError("--weights", f"ImageNet weights for {backbone} are not available offline ({type(e).__name__})",
                              "imagenet", hint="pass --weights none or --weights PATH to a local state dict") from None
    else:
        p = Path(weights)
        if not p.is_file():
            raise ProcamError("--weights", "no such file", weights, hint="use imagenet, none or a path")
        try:
            state = torch.load(p, map_location="cpu", weights_only=False)
        except Exception as e:
            raise ProcamError("--weights", f"unreadable weights file ({type(e).__name__})", weights) from None
        if isinstance(state, dict) and "model" in state and "meta" in state:
            state = {k[len("net."):]: v for k, v in state["model"].items() if k.startswith("net.")}
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    missing, unexpected = model.net.load_state_dict(state, strict=False)
    if unexpected or [m for m in missing if not m.startswith("fc.")]:
        raise ProcamError("--weights", f"does not fit {backbone} (missing {len(missing)}, unexpected {len(unexpected)} keys)", weights)


def save_checkpoint(path, model, optimizer, scheduler, epoch: int, step: int, meta: dict, best: float) -> None:
    from gen.io import atomic_path

    state = {"model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
             "optimizer": optimizer.state_dict() if optimizer else None,
             "scheduler": scheduler.state_dict() if scheduler else None,
             "epoch": epoch, "step": step, "meta": meta, "best": best}
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(state, tmp)


def load_checkpoint(path, field: str = "--model") -> dict:
    p = Path(path)
    if not p.is_file():
        raise ProcamError(field, "no such checkpoint", str(path))
    try:
        ck = torch.load(p, map_location="cpu", weights_only=False)
        assert isinstance(ck, dict) and {"model", "meta", "epoch"} <= ck.keys()
    except Exception:
        raise ProcamError(field, "corrupt or foreign checkpoint (not a procam .pt)", str(path)) from None
    return ck


def model_from_checkpoint(ck: dict) -> OffsetRegressor:
    meta = ck["meta"]
    m = OffsetRegressor(meta["backbone"], len(meta["axes"]))
    m.load_state_dict(ck["model"])
    return m.eval()
