"""The training loop: AdamW + cosine, validation per epoch, checkpoints, exact resume."""
from __future__ import annotations

import csv
import io
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from torch.utils.data import DataLoader

from gen.core.errors import ProcamError
from gen.core.serde import to_dict

from .budget import RunClock
from .config import TrainConfig, resolve_budget_s, resolve_cpu_autocast, resolve_device, resolve_recipe
from .data import (FrameDataset, InputTransform, OnTheFlyDataset, SceneItems, dataset_dof, manifest_hash,
                   train_val_scenes)
from .model import build_model, load_backbone_weights, load_checkpoint, meta_value, save_checkpoint

METRICS = "metrics.csv"


def make_meta(cfg: TrainConfig, backbone: str | None = None, weights: str | None = None) -> dict:
    """The checkpoint's meta; ``backbone``/``weights``: the recipe with ``auto`` resolved."""
    dof, axes = dataset_dof(cfg.data)
    from gen.core.versions import versions

    fit, val = train_val_scenes(cfg.data, cfg.val_fraction)
    tp = cfg.input == "tagplane"
    meta = {"backbone": backbone or cfg.backbone, "weights": weights or cfg.weights, "dof": dof, "axes": axes,
            "label_scale": cfg.label_scale,
            "label_units": "m * label_scale (x, y, z); rad * label_scale (rx, ry, rz); correction, camera frame",
            "input": cfg.input, "full_size": cfg.full_size, "roi_size": cfg.roi_size, "roi_side_m": cfg.roi_side_m,
            "normalization": "ImageNet mean/std inside the model; input RGB in [0, 1]",
            "manifest_hash": manifest_hash(cfg.data), "config": to_dict(cfg), "versions": versions(),
            "train_scenes": fit, "val_scenes": val,
            "selection": f"best.pt: lowest {'val_l2_mean_permille' if tp else 'val_l2_mean_mm'} on val_scenes "
                         "(held-out training scenes); the test split is never read in training"}
    if tp:
        from .tagplane import TagPlaneInput

        meta.update(tp_size=cfg.tp_size, tp_span=cfg.tp_span, tp_coarse_span=cfg.tp_coarse_span,
                    in_channels=TagPlaneInput(cfg.tp_size, cfg.tp_span, cfg.tp_coarse_span, cfg.tp_added_light).channels,
                    tp_specular_clamp=cfg.tp_specular_clamp,
                    tp_head=cfg.tp_head, tp_prior=cfg.tp_head == "centroid" and cfg.tp_prior,
                    output="[dx, dy] displacement of the highlight from the tag centre in the tag plane, percent "
                           "of the crop side (x right, y up); vis logit; log_sigma")
    return meta



def _loader(ds, cfg: TrainConfig, shuffle: bool, epoch: int, sampler=None):
    g = torch.Generator()
    g.manual_seed(cfg.seed * 1000003 + epoch)
    return DataLoader(ds, batch_size=cfg.batch_size, shuffle=shuffle and sampler is None, sampler=sampler,
                      num_workers=cfg.workers, generator=g, drop_last=shuffle, persistent_workers=False,
                      pin_memory=torch.cuda.is_available())


class EchoCache:
    """The items of one drawn epoch, kept for the echo epochs that follow it (data echoing:
    TrainConfig.tp_echo; Choi et al., "Faster Neural Network Training with Data Echoing",
    2019). Each field is stacked over the epoch's batches as drawn (the sampler's order, the
    last partial batch dropped), so a resumed run that draws its cycle's epoch again holds
    the same items in the same order; an echo epoch deals them out anew, in batches of
    ``batch_size``, in an order of its own (``torch.randperm`` under ``seed * 1000003 + epoch``,
    the loaders' rule)."""

    def __init__(self, epoch: int):
        self.epoch, self.batches, self.fields = epoch, [], None

    def add(self, batch) -> None:
        self.batches.append(tuple(batch))

    def close(self) -> None:
        self.fields = [torch.cat([b[k] for b in self.batches]) for k in range(len(self.batches[0]))] \
            if self.batches else []
        self.batches = []

    def __len__(self) -> int:
        return len(self.fields[0]) if self.fields else 0

    def epoch_batches(self, batch_size: int, seed: int, epoch: int):
        g = torch.Generator()
        g.manual_seed(seed * 1000003 + epoch)
        perm = torch.randperm(len(self), generator=g)
        for s in range(0, len(perm) - batch_size + 1, batch_size):
            idx = perm[s:s + batch_size]
            yield tuple(f[idx] for f in self.fields)


@torch.no_grad()
def evaluate(model, loader, device, label_scale: float, axes) -> dict:
    """Per-axis mean absolute error and L2 error of predictions, in mm (or mrad).

    Batches of ``(x, y, found)`` (FrameDataset with ``count_misses``) leave out the frames
    whose tag the detector missed and count them in ``val_tag_misses``."""
    model.eval()
    errs, misses = [], 0
    for batch in loader:
        x, y = batch[0], batch[1]
        if len(batch) == 3:
            found = torch.as_tensor(batch[2], dtype=torch.bool)
            misses += int((~found).sum())
            x, y = x[found], y[found]
            if len(x) == 0:
                continue
        p = model(x.to(device, non_blocking=True)).float().cpu()
        errs.append((p - y) / label_scale)
    out = {"val_frames": 0, "val_tag_misses": misses}
    if not errs:
        return out
    e = torch.cat(errs).numpy() * 1e3  # m -> mm
    out.update({f"val_mae_{a}_mm": float(np.abs(e[:, k]).mean()) for k, a in enumerate(axes)})
    t = e[:, : min(3, e.shape[1])]
    l2 = np.linalg.norm(t, axis=1)
    out.update(val_l2_mean_mm=float(l2.mean()), val_l2_median_mm=float(np.median(l2)), val_frames=int(len(e)))
    return out


def _write_metrics(path: Path, rows: list[dict]) -> None:
    from gen.core.io import write_text

    keys = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    write_text(path, buf.getvalue())


def _read_metrics(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [{k: (float(v) if k != "epoch" else int(v)) for k, v in r.items()} for r in csv.DictReader(path.open())]


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, rank: int = 0, world: int = 1) -> dict:
    """Train per ``cfg``; returns the last epoch's metrics. Writes only on rank 0."""
    from tqdm import tqdm

    device = resolve_device(cfg.device)
    t_start = time.perf_counter()  # the time budget counts from here
    if world > 1 and device.type == "cuda":
        import os

        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    out = Path(cfg.out)
    backbone, weights = resolve_recipe(cfg, device)
    meta = make_meta(cfg, backbone, weights)
    bf16 = resolve_cpu_autocast(cfg, device)  # TrainConfig.cpu_autocast
    meta["train_precision"] = "float16 autocast" if device.type == "cuda" else "bfloat16 autocast" if bf16 else "float32"
    start_epoch, step, best = 0, 0, math.inf
    ck = None
    if resume:
        ck = load_checkpoint(out / "last.pt", "--resume")
        old = ck["meta"]
        if old["dof"] != meta["dof"]:
            raise ProcamError("--data", f"dof {meta['dof']!r} does not match the run's model ({old['dof']!r})", cfg.data)
        for k in ("input", "backbone", "tp_size", "tp_span", "tp_coarse_span", "in_channels", "tp_head", "tp_prior",
                  "tp_specular_clamp"):
            was, now = meta_value(old, k), meta_value(meta, k)  # a key the run's meta lacks: its default
            if was != now:  # the model or its targets' units would change under it
                raise ProcamError("--resume", f"the run was trained with {k} = {was!r}, this command asks "
                                              f"for {now!r}", str(out), hint="resume with the run's settings")
        if old["manifest_hash"] != meta["manifest_hash"]:
            raise ProcamError("--data", "is not the dataset this run was trained on", cfg.data,
                              hint="resume with the same --data, or start a new --out")
        start_epoch, step, best = ck["epoch"] + 1, ck["step"], ck["best"]
    elif (out / "last.pt").exists():
        raise ProcamError("--out", "already holds a run", str(out), hint="pass --resume to continue it, or choose a new folder")

    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    model = build_model(meta)
    if ck is None:
        load_backbone_weights(model, backbone, weights)
    else:
        model.load_state_dict(ck["model"])
    model.to(device)
    cuda = device.type == "cuda"
    fmt = torch.channels_last if cfg.channels_last else torch.contiguous_format  # TrainConfig.channels_last
    model = model.to(memory_format=fmt)
    net = model
    if world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if cuda else None)

    fit_scenes, val_scenes = meta["train_scenes"], meta["val_scenes"]
    if not fit_scenes:
        raise ProcamError("--data", "has no training frames", cfg.data)
    tp = cfg.input == "tagplane"
    if tp:
        from .tagplane import CameraRedraw, TagPlaneDataset, TagPlaneInput, evaluate_tagplane, tagplane_loss

        inp = TagPlaneInput.from_meta(meta)
        train_ds = TagPlaneDataset(cfg.data, fit_scenes, cfg.frames_per_epoch, cfg.seed, inp, cfg.tp_coarse_fraction,
                                   cfg.tp_corner_noise_px, cfg.augment, camera=CameraRedraw.from_config(cfg),
                                   masks=cfg.tp_head == "centroid", veil=(cfg.tp_veil_fraction, cfg.tp_veil),
                                   light_level_max=cfg.tp_light_level_max, glare=(cfg.tp_glare_fraction, cfg.tp_glare))
        # validation items: drawn once (epoch 0 of a seed of their own), tag found by the detector
        val_ds = TagPlaneDataset(cfg.data, val_scenes, cfg.val_frames, cfg.seed + 7919, inp, cfg.tp_coarse_fraction,
                                 do_augment=False, corners="detect") if val_scenes else None
    else:
        tf_train, tf_val = InputTransform.from_meta(meta, True), InputTransform.from_meta(meta, False)
        if cfg.source == "onthefly":
            train_ds = OnTheFlyDataset(cfg.data, "train", cfg.frames_per_epoch, cfg.seed, tf_train, cfg.label_scale,
                                       cfg.augment, scenes=fit_scenes)
        else:
            train_ds = FrameDataset(cfg.data, "train", tf_train, cfg.label_scale, cfg.seed if cfg.augment else None,
                                    scenes=fit_scenes)
    if len(train_ds) == 0:
        raise ProcamError("--data", "has no training frames", cfg.data)
    if isinstance(train_ds, SceneItems):  # the on-the-fly sources
        train_ds.cache_mb = cfg.scene_cache_mb
    if not tp:
        # validation (and best.pt) on held-out training scenes, through the detector as at test time
        val_ds = FrameDataset(cfg.data, "train", tf_val, cfg.label_scale, scenes=val_scenes, count_misses=True)
        if len(val_ds) == 0:
            val_ds = None

    steps_per_epoch = max(1, len(train_ds) // (cfg.batch_size * world))
    nominal = cfg.epochs * steps_per_epoch
    if cfg.max_steps:
        nominal = min(nominal, cfg.max_steps)
    val_items = (len(val_ds) if val_ds is not None else 0) if rank == 0 else 0
    echo = cfg.tp_echo if tp else 1  # epochs trained on each drawn epoch's items (TrainConfig.tp_echo)
    clock = RunClock(resolve_budget_s(cfg, device), nominal, step, saved=ck.get("plan") if ck else None,
                     steps_per_epoch=steps_per_epoch, val_items=val_items, batch_size=cfg.batch_size,
                     cycle=echo, started=t_start)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    warm = max(1, nominal // 100)
    # cosine over the run's length: the nominal one, or what fits the time budget (train.budget)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + math.cos(math.pi * clock.phase(s))))
    if ck is not None:
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
    scaler = torch.amp.GradScaler("cuda", enabled=cuda)
    loss_fn = nn.SmoothL1Loss(beta=1.0)

    writer = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        import tomli_w

        from gen.core.io import write_text

        write_text(out / "config.toml", tomli_w.dumps({k: v for k, v in to_dict(cfg).items()}))
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out / "tb"), purge_step=step or None)
        except ImportError:
            writer = None
    metrics = _read_metrics(out / METRICS)[:start_epoch] if rank == 0 else []
    last = {}
    persistent = None
    if tp and world == 1 and cfg.workers > 0:  # workers keep their scene caches across epochs
        from .tagplane import EpochSampler

        ep_sampler = EpochSampler(len(train_ds), cfg.seed)
        persistent = DataLoader(train_ds, batch_size=cfg.batch_size, sampler=ep_sampler, num_workers=cfg.workers,
                                drop_last=True, persistent_workers=True, pin_memory=torch.cuda.is_available())
    cache = None  # EchoCache of the cycle's drawn epoch

    def epoch_loader(epoch: int):
        """The loader of a drawn epoch's items (each process's shard under DDP)."""
        train_ds.set_epoch(epoch)
        sampler = None
        if world > 1:
            sampler = torch.utils.data.distributed.DistributedSampler(train_ds, num_replicas=world, rank=rank,
                                                                      shuffle=True, seed=cfg.seed, drop_last=True)
            sampler.set_epoch(epoch)
        if persistent is not None:
            ep_sampler.set_epoch(epoch)
            return persistent
        if tp and sampler is None:  # the persistent path's order, without persistent workers
            from .tagplane import EpochSampler

            es = EpochSampler(len(train_ds), cfg.seed)
            es.set_epoch(epoch)
            return _loader(train_ds, cfg, True, epoch, es)
        return _loader(train_ds, cfg, True, epoch, sampler)

    for epoch in range(start_epoch, cfg.epochs):
        if step >= clock.total:
            break
        drawn = epoch - epoch % echo  # the epoch whose items this one trains on (itself unless echoing)
        net.train()
        t0, seen, run = time.perf_counter(), 0, None
        if drawn == epoch:
            loader = epoch_loader(epoch)
            cache = EchoCache(epoch) if echo > 1 else None
        else:
            if cache is None or cache.epoch != drawn:  # resumed inside a cycle: its items drawn again
                cache = EchoCache(drawn)
                for batch in epoch_loader(drawn):
                    cache.add(batch)
                cache.close()
            loader = cache.epoch_batches(cfg.batch_size, cfg.seed, epoch)
        bar = tqdm(loader, total=steps_per_epoch, desc=f"epoch {epoch}" + ("" if drawn == epoch else " (echo)"),
                   disable=not progress or rank != 0, unit="batch")
        for batch in bar:
            if cache is not None and drawn == epoch:
                cache.add(batch)
            x, y = batch[0].to(device, non_blocking=True), batch[1].to(device, non_blocking=True)
            x = x.contiguous(memory_format=fmt)
            logits = masks = None
            with torch.autocast(device_type=device.type, dtype=torch.float16 if cuda else torch.bfloat16,
                                enabled=cuda or bf16):
                if tp and cfg.tp_head == "centroid":
                    o, logits = net(x, with_maps=True, coarse=batch[3].to(device))  # through the DDP wrapper, so its hooks see it
                    o, masks = o.float(), batch[5].to(device, non_blocking=True)
                else:
                    o = net(x).float()
            if tp:
                loss, _ = tagplane_loss(o, y, batch[2].to(device), batch[3].to(device),
                                        cfg.tp_coarse_span / cfg.tp_span, logits=logits, masks=masks,
                                        beta=cfg.tp_beta)
            else:
                loss = loss_fn(o, y)
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
            sched.step()
            step += 1
            seen += len(x)
            lv = loss.item()
            run = lv if run is None else 0.9 * run + 0.1 * lv
            bar.set_postfix(loss=f"{run:.4f}", lr=f"{sched.get_last_lr()[0]:.2e}")
            if writer:
                writer.add_scalar("train/loss", lv, step)
            if _stop(clock, step, epoch, world, device, rank, bar):
                break
        bar.close()
        if cache is not None and drawn == epoch:
            cache.close()
        n_before = clock.total
        if rank == 0:
            clock.epoch_end(step, epoch)
        clock.agree(world, device)
        if rank == 0 and clock.total != n_before:
            print(clock.describe(f"over epoch {epoch}"), file=sys.stderr)
        last = {"epoch": epoch, "step": step, "train_loss": run if run is not None else float("nan"),
                "lr": sched.get_last_lr()[0], "train_img_per_s": seen * world / (time.perf_counter() - t0),
                "total_steps": clock.total}
        if rank == 0:
            t_val = clock.now()
            if val_ds is not None and tp:
                last.update(evaluate_tagplane(model, _loader(val_ds, cfg, False, 0), device, inp))
            elif val_ds is not None:
                last.update(evaluate(model, _loader(val_ds, cfg, False, 0), device, cfg.label_scale, meta["axes"]))
            score = last.get("val_l2_mean_permille" if tp else "val_l2_mean_mm", last["train_loss"])
            metrics.append(last)
            _write_metrics(out / METRICS, metrics)
            if writer:
                for k, v in last.items():
                    if k not in ("epoch", "step"):
                        writer.add_scalar(f"epoch/{k}", v, step)
                writer.flush()
            plan = clock.state()  # one plan for both files of this step
            if score < best:
                best = score
                save_checkpoint(out / "best.pt", model, opt, sched, epoch, step, meta, best, plan=plan)
            save_checkpoint(out / "last.pt", model, opt, sched, epoch, step, meta, best, plan=plan)
            clock.validated(clock.now() - t_val)
        if world > 1:
            torch.distributed.barrier()
    if writer:
        writer.close()
    if rank == 0 and clock.budget_s is not None and clock.total < nominal:
        print(f"time budget {clock.budget_s / 60:g} min: trained {step} of {nominal} steps "
              f"({clock.elapsed() / 60:.1f} min)", file=sys.stderr)
    return last


def _stop(clock: RunClock, step: int, epoch: int, world: int, device, rank: int, bar) -> bool:
    """After a step: plan or stop by the time budget (rank 0 decides; every rank agrees).
    The phase stays continuous through a new length, so the learning rate already set for
    the next step is the same under either."""
    planned = clock.planned
    clock.after_step(step, epoch)
    clock.agree(world, device)
    if rank == 0 and clock.planned and not planned:
        bar.write(clock.describe("at first; planned again at each epoch's end"))
    return step >= clock.total



