"""The sim-to-real gap of a trained model: open-loop errors, feature distances, twin pairs.

Inputs: a checkpoint, an imported real capture (gen.sim2real.capture), optionally a synthetic
dataset (``--sim``) and the capture's digital twin (``--twin``, gen.sim2real.twin). Outputs in
``GAPREPORT``: ``gap.json`` and a self-contained ``gap.html`` with the worst pairs.

- Open loop: the model's prediction on every frame against its label (``-offset``), per
  axis in mm (MAE, RMSE, bias, median |e|), on real, synthetic and twin frames.
- Features: the model's pooled backbone features of its own input (the tag-centred
  crop or the full frame); KID and FID between domains, with the same statistics between
  two random halves of the synthetic set as the no-gap reference; the same on ImageNet
  features when those weights are available (``imagenet_weights``).
- A domain classifier (logistic regression, k-fold) on the model's features: 0.5 = the
  domains cannot be told apart.
- Twin pairs: PSNR and SSIM on the tag region, and the highlight-corner disagreement
  (px) between the corners detected in the real frame and in its twin.
"""
from __future__ import annotations

import dataclasses
import html
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gen.core.errors import ProcamError

from eval.config import GapConfig


@dataclass
class Domain:
    name: str
    images: list
    rows: list
    corners: list
    proxy: bool = False
    captures: int = 1
    """Camera frames averaged into each image (capture.json's ``captures``; a dataset's rows')."""
    preds_m: np.ndarray | None = None
    sigmas_m: list | None = None
    """Tag-plane models: the network's expected absolute error of each frame's displacement (m)."""
    feats: np.ndarray | None = None
    feats_imagenet: np.ndarray | None = None
    tag_misses: int = 0
    """Frames left out because the detector did not find the tag."""
    ambients: list | None = None
    """Each frame's ambient image (projector black), where the set's own ambient was made
    once for its corners (a transport dataset: :func:`_sim_domain`); else None."""
    corners_from: str = "capture"
    """Where the tag's corners come from: ``capture`` (the capture's own ``tag_corners_px``),
    ``ambient`` (the detector on each frame's ambient image, as a rig and the loop find the tag)
    or ``frame`` (the detector on the frame itself, highlight and all: a dataset without
    transport bases)."""


def format_captures(captures: dict) -> str:
    """gap.json's ``captures`` ({set: frames averaged per image}) as one line: "real 8, sim 8"."""
    return ", ".join(f"{k} {v}" for k, v in captures.items())


def _real_domain(root, name: str) -> Domain:
    from gen.sim2real.capture import load_real
    from gen.core.io import read_image_rgb

    cap, rows = load_real(root, "--real" if name == "real" else "--twin")
    imgs = [read_image_rgb(Path(root) / r["frame"]) for r in rows]
    return Domain(name, imgs, rows, [np.asarray(r["tag_corners_px"], float) for r in rows], cap.proxy, cap.captures)


def _sim_domain(root, n: int, rng: np.random.Generator) -> Domain:
    """A synthetic dataset's test split (at most ``n`` frames, drawn with ``rng``), its tag
    found by the detector in each frame's ambient where the set has transport bases to make
    one (:func:`_sim_ambient`, ``rng``'s noise draws), else in the frame itself
    (Domain.corners_from)."""
    from gen.core.dataset_format import load_manifest, read_labels
    from gen.core.detect import find_tag
    from gen.core.io import read_image_rgb

    load_manifest(root)
    rows = read_labels(root, "test") or read_labels(root)
    if len(rows) > n:
        rows = [rows[i] for i in sorted(rng.choice(len(rows), n, replace=False))]
    imgs, corners, kept, ambs, misses, cache = [], [], [], [], 0, {}
    with_bases = all((Path(root) / "scenes" / r["scene_id"] / "bases.exr").is_file() for r in rows)
    for r in rows:
        img = read_image_rgb(Path(root) / r["frame"])
        # the same corner source as real frames and the loop: the detector on the ambient
        # (projector black, so the highlight hides none of the tag; import-real and
        # EvalConfig), or on the frame itself where the set has no bases to make one; a miss is
        # counted, never replaced by the label's corners
        amb = _sim_ambient(root, r, cache, rng) if with_bases else None
        c = find_tag(img if amb is None else amb, r["tag_family"], r["tag_id"])
        if c is None:
            misses += 1
            continue
        imgs.append(img)
        corners.append(c)
        kept.append(r)
        ambs.append(amb)
    captures = max((int(r.get("captures", 1)) for r in rows), default=1)  # one per dataset (DatasetConfig)
    return Domain("sim", imgs, kept, corners, captures=captures, tag_misses=misses,
                  ambients=ambs if with_bases else None, corners_from="ambient" if with_bases else "frame")


def _sim_ambient(root, r: dict, cache: dict, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8: a transport dataset's frame's ambient (projector black), its scene's
    ambient light composited from the bases (``cache``: per scene) through the frame's camera
    pipeline, averaged over as many frames as the frame itself (its row's ``captures``,
    DatasetConfig.captures), with ``rng``'s noise draw."""
    from gen.core.camera_pipeline import CameraPipeline, capture
    from gen.core.pattern import projector_emission
    from gen.core.transport import load_compositor

    if r["scene_id"] not in cache:
        comp = load_compositor(Path(root) / "scenes" / r["scene_id"])
        p = comp.spec.projector
        cache[r["scene_id"]] = comp.composite(projector_emission(p, np.zeros((p.height, p.width, 1), np.float32)))
    pipe = CameraPipeline(**{k: tuple(v) if isinstance(v, list) else v for k, v in r["camera_pipeline"].items()})
    return capture(cache[r["scene_id"]], pipe, rng, int(r.get("captures", 1)))  # as its frames were


def _ambients(dom: Domain, root, rng: np.random.Generator) -> list:
    """The ambient frame (projector black) of each frame of a domain, for tag-plane models:
    a capture's ``ambient`` image, or for a transport dataset the scene's ambient light
    composited from its bases through the frame's camera pipeline, averaged over as many
    frames as the frame itself (its row's ``captures``, DatasetConfig.captures); those the
    domain made for its corners, where it did (Domain.ambients)."""
    from gen.core.io import read_image_rgb

    if dom.ambients is not None:
        return dom.ambients
    out, cache = [], {}
    for r in dom.rows:
        if dom.name != "sim":
            if not r.get("ambient"):
                raise ProcamError(f"--{dom.name}", "a tag-plane model needs each sequence's ambient image (projector "
                                                   "black; the capture format's ambient column)", str(root))
            key = r["ambient"]
            if key not in cache:
                cache[key] = read_image_rgb(Path(root) / key)
            out.append(cache[key])
            continue
        sdir = Path(root) / "scenes" / r["scene_id"]
        if not (sdir / "bases.exr").is_file():
            raise ProcamError("--sim", "a tag-plane model needs the dataset's transport bases for ambient frames", str(root))
        out.append(_sim_ambient(root, r, cache, rng))
    return out


def _tagplane_preds(predictor, dom: Domain, ambients: list, square_check_m: float = 0.0,
                    square_reader: str | None = None) -> tuple[np.ndarray, list, list]:
    """Corrections (N, n) m of a tag-plane model (fine view, with its square check of
    ``square_check_m``; the coarse one where the fine says it cannot see), through the shared
    Jacobian with each row's believed extrinsic, the network inputs (for the feature
    statistics) and each frame's sigma (m, the view used)."""
    from gen.core.geometry import correction_from_displacement
    from gen.core.detect import tag_pose_from_corners

    preds, xs, sigmas = [], [], []
    for img, amb, r, c in zip(dom.images, ambients, dom.rows, dom.corners):
        size = r["tag_size_m"]
        hl = dict(highlight_ratio=r["highlight_size_m"] / size, highlight_rgb=r["highlight_color"],
                  tag=(r["tag_family"], r["tag_id"]))
        fine = predictor.tagplane_input(img, amb, c, tag=hl["tag"])
        d, p, sigma = predictor.displacement(img, amb, c, inputs=fine, square_check=square_check_m / size,
                                             square_reader=square_reader, **hl)
        if p < 0.5:
            d, _, sigma = predictor.displacement(img, amb, c, coarse=True, **hl)
        sigmas.append(sigma * size)
        T_cam_from_tag = tag_pose_from_corners(c, np.asarray(r["K_cam"], float), size)
        preds.append(correction_from_displacement(d * size, T_cam_from_tag, np.asarray(r["T_proj_from_cam_believed"],
                                                                                       float), predictor.axes))
        xs.append(fine[1])
    return np.array(preds), xs, sigmas


def _inputs(predictor, dom: Domain):
    from train.data import to_tensor

    tf = predictor.transform_given
    return [to_tensor(tf(img, {"tag_size_m": r["tag_size_m"], "tag_corners_px": c.tolist()}))
            for img, r, c in zip(dom.images, dom.rows, dom.corners)]


def _run(net_fn, xs: list, batch: int, resize: int | None = None) -> np.ndarray:
    import torch
    import torch.nn.functional as F

    outs = []
    with torch.no_grad():
        for k in range(0, len(xs), batch):
            x = torch.stack(xs[k:k + batch])
            if resize and x.shape[-1] != resize:
                x = F.interpolate(x, size=(resize, resize), mode="bilinear", align_corners=False)
            outs.append(net_fn(x).float().cpu().numpy())
    return np.concatenate(outs).astype(np.float64)


def _units(axes) -> tuple[np.ndarray, list[int]]:
    """(scale (n,), translation axes' indices): m -> mm for x, y, z; rad stays rad."""
    return (np.array([1e3 if a in ("x", "y", "z") else 1.0 for a in axes]),
            [j for j, a in enumerate(axes) if a in ("x", "y", "z")])


def axis_errors(preds_m: np.ndarray, labels_m: np.ndarray, axes) -> dict:
    """Per-axis open-loop error in mm (rad for rotations): MAE, RMSE, bias, median |e|."""
    e = np.asarray(preds_m) - np.asarray(labels_m)
    scale, t = _units(axes)
    out = {}
    for j, a in enumerate(axes):
        ej = e[:, j] * scale[j]
        out[a] = {"mae": float(np.mean(np.abs(ej))), "rmse": float(np.sqrt(np.mean(ej ** 2))),
                  "bias": float(np.mean(ej)), "median_abs": float(np.median(np.abs(ej))),
                  "units": "mm" if scale[j] == 1e3 else "rad"}
    l2 = np.linalg.norm(e[:, t], axis=1) * 1e3
    out["l2_mm"] = {"mean": float(l2.mean()), "median": float(np.median(l2)), "p95": float(np.percentile(l2, 95))}
    out["frames"] = int(len(e))
    return out


def true_labels(dom: Domain, axes) -> np.ndarray | None:
    """(N, n) m: for a PROXY capture whose frames carry their ground truth (``proxy_truth``,
    gen.sim2real.capture.proxy_truth), the correction each frame's image actually calls for.
    A capture's label is the offset its rig injected, relative to the tag pose *its* detector
    found: where that pose is off, the highlight lands off by more than the offset, and the
    label misses the difference. The true label is the label plus that difference: the
    displacement between where the highlight landed and where it would have with the true
    pose (both from the truth's corners, gen.core.detect.highlight_displacement), through the
    shared Jacobian with the frame's believed extrinsic and detected tag pose, as a prediction
    is. So the model's error against it is what it is on a synthetic set, whose labels are
    true. None where a row has no truth or the dof is not ``xy`` (a displacement in the tag
    plane gives neither z nor a rotation)."""
    if list(axes) != ["x", "y"] or not dom.rows or not all("proxy_truth" in r for r in dom.rows):
        return None
    from gen.core.detect import highlight_displacement, tag_pose_from_corners
    from gen.core.geometry import correction_from_displacement

    out = []
    for r, c in zip(dom.rows, dom.corners):
        t, size = r["proxy_truth"], r["tag_size_m"]
        tag = np.asarray(t["tag_corners_px"], float)
        d_aim = (highlight_displacement(np.asarray(t["highlight_corners_px"], float), tag, size)
                 - highlight_displacement(np.asarray(t["highlight_corners_px_true_pose"], float), tag, size))
        T_cam_from_tag = tag_pose_from_corners(np.asarray(c, float), np.asarray(r["K_cam"], float), size)
        out.append(np.asarray(r["label"], float) + correction_from_displacement(
            d_aim, T_cam_from_tag, np.asarray(r["T_proj_from_cam_believed"], float), "xy"))
    return np.array(out)


def per_frame(dom: Domain, axes) -> list[dict]:
    """One record per frame of a domain, in its rows' order: ``frame`` (path in its set),
    ``sequence`` (the scene for a synthetic set), ``step``, ``label`` and ``error`` over the
    dof's axes (prediction - label; mm, rad for rotations), ``error_l2_mm`` (translation),
    and for tag-plane models ``sigma_mm``, the network's own expected error. What the
    aggregates of :func:`axis_errors` summarize, so a p95 can be traced to its frames."""
    s, t = _units(axes)
    out = []
    for k, r in enumerate(dom.rows):
        lab = np.asarray(r["label"], float)
        e = np.asarray(dom.preds_m[k], float) - lab
        rec = {"frame": r["frame"], "sequence": r.get("sequence", r.get("scene_id")), "step": r.get("step"),
               "label": (lab * s).tolist(), "error": (e * s).tolist(), "error_l2_mm": float(np.linalg.norm(e[t]) * 1e3)}
        if dom.sigmas_m is not None:
            rec["sigma_mm"] = float(dom.sigmas_m[k] * 1e3)
        out.append(rec)
    return out


def feature_gap(fa: np.ndarray, fb: np.ndarray, cfg: GapConfig, rng: np.random.Generator) -> dict:
    """KID (mean, std), FID and domain-classifier accuracy between two feature sets.

    Sets no larger than ``kid_subset_size``: KID is the unbiased estimate on all rows and
    ``kid_std`` the spread of the estimate over half-size subsets (more than the full-set
    estimate's own spread, which falls with the subset size); larger sets: the usual mean
    and std over subsets."""
    from .gap_metrics import domain_classifier_accuracy, fid, kid

    n = min(len(fa), len(fb))
    if n <= cfg.kid_subset_size:  # small sets: the estimate on all rows, its spread from half-size subsets
        from .gap_metrics import mmd2_unbiased

        k = mmd2_unbiased(fa, fb)
        ks = kid(fa, fb, rng, cfg.kid_subsets, max(2, n // 2))[1]
    else:
        k, ks = kid(fa, fb, rng, cfg.kid_subsets, cfg.kid_subset_size)
    folds = min(cfg.folds, len(fa), len(fb))
    clf = domain_classifier_accuracy(fa, fb, rng, folds=folds) if folds >= 2 else None
    return {"kid": k, "kid_std": ks, "fid": fid(fa, fb), "classifier": clf, "n": [len(fa), len(fb)]}


def halves(feats: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    p = rng.permutation(len(feats))
    h = len(feats) // 2
    return feats[p[:h]], feats[p[h:2 * h]]


def _imagenet_net(spec: str):
    """(net_fn, status) for ImageNet ResNet-50 features, or (None, reason)."""
    if spec == "none":
        return None, "skipped (--imagenet-weights none)"
    from train.model import OffsetRegressor, load_backbone_weights

    m = OffsetRegressor("resnet50", 1).eval()
    try:
        load_backbone_weights(m, "resnet50", spec, field="--imagenet-weights")
    except ProcamError as e:
        if spec == "imagenet":
            return None, f"unavailable: {e}"
        raise
    return m.features, f"resnet50 from {spec}"


def twin_pairs(real: Domain, twin: Domain, real_root, twin_root, cfg: GapConfig) -> list[dict]:
    """Per pair: PSNR, SSIM (tag region), detected highlight corners in both and their distance."""
    from gen.core.detect import highlight_corners
    from gen.core.io import read_image_rgb

    from .gap_metrics import psnr, region_box, ssim

    by_frame = {r["frame"]: (img, r) for img, r in zip(twin.images, twin.rows)}
    amb_cache = {}

    def ambient(root, rel):
        if not rel:
            return None
        key = (str(root), rel)
        if key not in amb_cache:
            amb_cache[key] = read_image_rgb(Path(root) / rel)
        return amb_cache[key]

    out = []
    for img, r, c in zip(real.images, real.rows, real.corners):
        if r["frame"] not in by_frame:
            raise ProcamError("--twin", f"has no twin of {r['frame']} (make it with procam twin --real ...)")
        timg, tr = by_frame[r["frame"]]
        y0, y1, x0, x1 = region_box(c, cfg.tag_margin, img.shape)
        ref = np.asarray(tr["twin"]["highlight_corners_px"], float)
        color = tuple(r["highlight_color"])
        hr = highlight_corners(img, ref, color, ambient_rgb_u8=ambient(real_root, r.get("ambient")))
        ht = highlight_corners(timg, ref, color, ambient_rgb_u8=ambient(twin_root, tr.get("ambient")))
        dis = float(np.mean(np.linalg.norm(hr - ht, axis=1))) if hr is not None and ht is not None else float("nan")
        out.append({"frame": r["frame"], "sequence": r["sequence"], "step": r["step"],
                    "psnr_db": psnr(img[y0:y1, x0:x1], timg[y0:y1, x0:x1]),
                    "ssim": ssim(img[y0:y1, x0:x1], timg[y0:y1, x0:x1]),
                    "highlight_corner_disagreement_px": dis,
                    "highlight_found": {"real": hr is not None, "twin": ht is not None},
                    "box": [y0, y1, x0, x1]})
    return out


def _stats(v) -> dict:
    v = np.asarray([x for x in v if np.isfinite(x)], float)
    if not len(v):
        return {"median": float("nan"), "mean": float("nan"), "max": float("nan"), "n": 0}
    return {"median": float(np.median(v)), "mean": float(v.mean()), "max": float(v.max()), "n": int(len(v))}


def side_by_side(real_img, twin_img, box, tile: int = 256):
    """real | twin | 4x |difference| of the tag region, each ``tile`` px, uint8 RGB."""
    import cv2

    y0, y1, x0, x1 = box
    a, b = real_img[y0:y1, x0:x1], twin_img[y0:y1, x0:x1]
    d = np.clip(4 * np.abs(a.astype(np.int16) - b.astype(np.int16)), 0, 255).astype(np.uint8)
    return np.hstack([cv2.resize(x, (tile, tile), interpolation=cv2.INTER_NEAREST) for x in (a, b, d)])


def _l2_against(records: list[dict], truth: bool) -> np.ndarray:
    """(N,) mm: each :func:`per_frame` record's translation error, against its label or, with
    ``truth``, against its ``true_label`` (xy captures only, where every component is mm)."""
    if not truth:
        return np.array([f["error_l2_mm"] for f in records])
    return np.array([np.linalg.norm(np.add(f["error"], f["label"]) - np.asarray(f["true_label"])) for f in records])


def gap_ratio(open_loop: dict, cfg: GapConfig, rng: np.random.Generator) -> dict | None:
    """Issue 14's gap figure: the real set's median open-loop L2 over the synthetic set's.

    ``open_loop``: gap.json's block (``real`` and ``sim``, each with ``per_frame``). Returns
    ``against_labels`` (eval.gap_metrics.median_ratio: the ratio, its bootstrap interval
    over sequences, the two medians and counts), ``against_truth`` (the same with the real
    frames' true labels, on a PROXY that carries them) and ``by_step``: per sequence step
    (the offset shrinks along a sequence, so a step is an offset size), each set's frames,
    median |offset| and median error (mm), their ratio and its interval (against the truth
    where the real set has it). None without a synthetic set."""
    from eval.gap_metrics import median_ratio

    if "sim" not in open_loop:
        return None
    real, sim = open_loop["real"]["per_frame"], open_loop["sim"]["per_frame"]
    e_sim, g_sim = _l2_against(sim, False), [f["sequence"] for f in sim]
    g_real = [f["sequence"] for f in real]
    truth = bool(real) and all("true_label" in f for f in real)
    out = {"definition": "median open-loop L2 error (mm) on the real set / on the synthetic set; the "
                         "interval resamples whole sequences of both sets"}
    for key, t in (("against_labels", False), ("against_truth", True)):
        if t and not truth:
            continue
        out[key] = median_ratio(_l2_against(real, t), g_real, e_sim, g_sim, rng, cfg.ratio_resamples, cfg.ratio_level)
    rows = []
    for step in sorted({f["step"] for f in real if f["step"] is not None} & {f["step"] for f in sim}):
        a = [f for f in real if f["step"] == step]
        b = [f for f in sim if f["step"] == step]
        r = median_ratio(_l2_against(a, truth), [f["sequence"] for f in a], _l2_against(b, False),
                         [f["sequence"] for f in b], rng, cfg.ratio_resamples, cfg.ratio_level)
        off = [np.median([np.linalg.norm(f.get("true_label", f["label"])) for f in x]) for x in (a, b)]
        rows.append({"step": step, "frames": r["frames"], "offset_mm": [float(v) for v in off],
                     "median_mm": r["medians"], "ratio": r["ratio"], "low": r["low"], "high": r["high"]})
    out["by_step"] = rows
    out["by_step_against"] = "truth" if truth else "labels"
    return out


def gap_report(model_path, real_root, out, sim_root=None, twin_root=None, cfg: GapConfig = GapConfig(),
               device: str = "cpu", progress: bool = True) -> dict:
    """Compute every metric and write gap.json, gap.html and the worst pairs; returns gap.json's dict."""
    from tqdm import tqdm

    from gen.core.io import write_json, write_png
    from gen.core.serde import raise_on_check
    from gen.core.versions import versions
    from train.predict import Predictor

    raise_on_check(cfg)
    if sim_root is None and twin_root is None:
        raise ProcamError("--sim", "pass --sim DATASET and/or --twin TWIN for the synthetic side")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ProcamError("--out", "exists and is not a folder", str(out))
    rng = np.random.default_rng(cfg.seed)
    pred = Predictor(model_path, device)
    real = _real_domain(real_root, "real")
    if real.rows[0]["dof"] != pred.dof:
        raise ProcamError("--model", f"was trained for dof {pred.dof!r}, the capture has {real.rows[0]['dof']!r}",
                          str(model_path))
    doms = [real]
    if sim_root is not None:
        doms.append(_sim_domain(sim_root, cfg.max_sim, rng))
    if twin_root is not None:
        doms.append(_real_domain(twin_root, "twin"))
    inet, inet_status = _imagenet_net(cfg.imagenet_weights)
    scale = pred.meta["label_scale"]
    for d in doms:
        if not d.rows:
            raise ProcamError(f"--{d.name}", f"the detector found the tag in none of its {d.tag_misses} frames")
    roots = {"real": real_root, "sim": sim_root, "twin": twin_root}
    for d in tqdm(doms, desc="domains", unit="set", disable=not progress):
        if pred.tagplane:  # displacement -> correction with each frame's believed extrinsic
            d.preds_m, xs, d.sigmas_m = _tagplane_preds(pred, d, _ambients(d, roots[d.name], rng), cfg.square_check_m,
                                                          cfg.square_reader)
        else:
            xs = _inputs(pred, d)
            d.preds_m = _run(pred.model, xs, cfg.batch_size) / scale
        d.feats = _run(pred.model.features, xs, cfg.batch_size)
        if inet is not None:  # ImageNet features of the frame's own channels
            d.feats_imagenet = _run(lambda x: inet(x[:, :3]), xs, cfg.batch_size, resize=224)
    by = {d.name: d for d in doms}
    res = {"format": "procam-gap/1", "proxy": real.proxy,
           "model": str(model_path), "real": str(real_root), "sim": None if sim_root is None else str(sim_root),
           "twin": None if twin_root is None else str(twin_root), "config": dataclasses.asdict(cfg),
           "versions": versions(), "axes": pred.axes, "captures": {d.name: d.captures for d in doms},
           "corners_from": {d.name: d.corners_from for d in doms},
           "open_loop": {}, "features": {}, "imagenet": inet_status}
    for d in doms:
        labels = np.array([r["label"] for r in d.rows])
        res["open_loop"][d.name] = dict(axis_errors(d.preds_m, labels, pred.axes),
                                        tag_misses=d.tag_misses, per_frame=per_frame(d, pred.axes))
        true = true_labels(d, pred.axes) if d.name == "real" else None
        if true is not None:  # a PROXY's truth: the model's error and the labels' own, apart
            res["open_loop"][d.name]["against_truth"] = {
                "model": axis_errors(d.preds_m, true, pred.axes), "labels": axis_errors(true, labels, pred.axes)}
            for rec, t in zip(res["open_loop"][d.name]["per_frame"], true):
                rec["true_label"] = (t * 1e3).tolist()
    ratio = gap_ratio(res["open_loop"], cfg, np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(1,))))
    if ratio is not None:
        res["gap_ratio"] = ratio
    pairs_feats = []
    if "sim" in by:
        pairs_feats += [("sim_vs_real", by["sim"], real), ("sim_half_vs_half", None, by["sim"])]
    if "twin" in by:
        pairs_feats += [("twin_vs_real", by["twin"], real)]
    for kind, attr in (("model", "feats"), ("imagenet", "feats_imagenet")):
        if kind == "imagenet" and inet is None:
            continue
        block = {}
        for name, a, b in pairs_feats:
            fb = getattr(b, attr)
            if a is None:  # the no-gap reference: two halves of one synthetic set
                h1, h2 = halves(fb, rng)
                block[name] = feature_gap(h1, h2, cfg, rng) if len(h1) >= 2 else None
            else:
                block[name] = feature_gap(getattr(a, attr), fb, cfg, rng)
        res["features"][kind] = block
    worst_imgs = []
    if "twin" in by:
        pairs = twin_pairs(real, by["twin"], real_root, twin_root, cfg)
        res["twin_pairs"] = {"pairs": pairs, "psnr_db": _stats([p["psnr_db"] for p in pairs]),
                             "ssim": _stats([p["ssim"] for p in pairs]),
                             "highlight_corner_disagreement_px": _stats([p["highlight_corner_disagreement_px"] for p in pairs]),
                             "highlight_missed": {"real": sum(not p["highlight_found"]["real"] for p in pairs),
                                                  "twin": sum(not p["highlight_found"]["twin"] for p in pairs)}}
        tw = {r["frame"]: img for img, r in zip(by["twin"].images, by["twin"].rows)}
        rimg = {r["frame"]: img for img, r in zip(real.images, real.rows)}
        order = sorted(pairs, key=lambda p: p["ssim"])[:cfg.worst]
        for k, p in enumerate(order):
            rel = f"worst/{k:02d}_{Path(p['frame']).stem}.png"
            write_png(out / rel, side_by_side(rimg[p["frame"]], tw[p["frame"]], p["box"]))
            worst_imgs.append((rel, p))
        res["worst_pairs"] = [rel for rel, _ in worst_imgs]
    write_json(out / "gap.json", _finite(res))
    write_html(res, out, worst_imgs)
    return res


def _finite(o):
    """NaN/inf -> None so gap.json is strict JSON."""
    if isinstance(o, float):
        return o if np.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def _f(v, nd=3):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{nd}g}" if isinstance(v, float) else html.escape(str(v))


def write_html(res: dict, out: Path, worst_imgs) -> Path:
    from gen.core.io import write_text

    from .report import data_uri

    axes = res["axes"]
    ol = res["open_loop"]
    head = "".join(f"<th>{a} MAE</th><th>{a} bias</th>" for a in axes)
    table = []
    for n, v in ol.items():
        table.append((n, v))
        for k, what in (("model", "the model against the true displacement"),
                         ("labels", "the labels against it (the recording rig's aim)")):
            if k in v.get("against_truth", {}):
                table.append((f"{n}: {what}", dict(v["against_truth"][k], tag_misses=v.get("tag_misses", 0))))
    rows = "".join(
        f"<tr><td>{html.escape(n)}</td><td>{v['frames']}</td><td>{v.get('tag_misses', 0)}</td>"
        + "".join(f"<td>{_f(v[a]['mae'])}</td><td>{_f(v[a]['bias'])}</td>" for a in axes)
        + f"<td>{_f(v['l2_mm']['median'])}</td><td>{_f(v['l2_mm']['p95'])}</td></tr>" for n, v in table)
    ratio = ""
    if "gap_ratio" in res:
        g = res["gap_ratio"]
        rr = "".join(f"<tr><td>{k.replace('_', ' ')}</td><td>{_f(r['medians'][0])}</td><td>{_f(r['medians'][1])}</td>"
                     f"<td>{_f(r['ratio'])}</td><td>{_f(r['low'])} – {_f(r['high'])}</td>"
                     f"<td>{r['groups'][0]} / {r['groups'][1]}</td></tr>"
                     for k in ("against_labels", "against_truth") if k in g for r in (g[k],))
        lvl = res["config"]["ratio_level"]
        sr = "".join(f"<tr><td>{s['step']}</td><td>{_f(s['offset_mm'][0])} / {_f(s['offset_mm'][1])}</td>"
                     f"<td>{s['frames'][0]} / {s['frames'][1]}</td><td>{_f(s['median_mm'][0])}</td>"
                     f"<td>{_f(s['median_mm'][1])}</td><td>{_f(s['ratio'])}</td>"
                     f"<td>{_f(s['low'])} – {_f(s['high'])}</td></tr>" for s in g["by_step"])
        ratio = (f"<h2>The gap ratio: real median / synthetic median</h2><table><tr><th></th><th>real mm</th>"
                 f"<th>synthetic mm</th><th>ratio</th><th>{100 * lvl:.0f} % interval (sequences resampled)</th>"
                 f"<th>sequences</th></tr>{rr}</table><h3>By sequence step (real {html.escape(g['by_step_against'])}"
                 "; the offset shrinks along a sequence)</h3><table><tr><th>step</th><th>median |offset| mm real / "
                 "synthetic</th><th>frames</th><th>real mm</th><th>synthetic mm</th><th>ratio</th><th>interval</th></tr>"
                 f"{sr}</table>")
    worst = ""
    for n, v in ol.items():
        pf = sorted(v.get("per_frame", []), key=lambda f: -f["error_l2_mm"])[:res["config"]["worst"]]
        if pf:
            worst += (f"<h3>{html.escape(n)}: largest errors</h3><table><tr><th>frame</th><th>sequence</th><th>step</th>"
                      "<th>|label| mm</th><th>error mm</th><th>σ mm</th></tr>"
                      + "".join(f"<tr><td>{html.escape(str(f['frame']))}</td><td>{html.escape(str(f['sequence']))}</td>"
                                f"<td>{f['step']}</td><td>{_f(float(np.linalg.norm(f['label'])))}</td>"
                                f"<td>{_f(f['error_l2_mm'])}</td><td>{_f(f.get('sigma_mm'))}</td></tr>" for f in pf)
                      + "</table>")
    feat = ""
    for kind, block in res["features"].items():
        fr = "".join(
            f"<tr><td>{html.escape(n)}</td><td>{_f(b['kid'])} ± {_f(b['kid_std'])}</td><td>{_f(b['fid'])}</td>"
            f"<td>{_f(b['classifier']['accuracy']) if b['classifier'] else '–'}</td><td>{b['n'][0]} / {b['n'][1]}</td></tr>"
            for n, b in block.items() if b)
        feat += (f"<h3>{html.escape(kind)} features</h3><table><tr><th>pair</th><th>KID</th><th>FID</th>"
                 f"<th>domain classifier accuracy (chance 0.5)</th><th>n</th></tr>{fr}</table>")
    twin = ""
    if "twin_pairs" in res:
        t = res["twin_pairs"]
        twin = ("<h2>Twin vs real, pair by pair (tag region)</h2><table><tr><th></th><th>median</th><th>mean</th>"
                "<th>max</th><th>n</th></tr>"
                + "".join(f"<tr><td>{k}</td><td>{_f(t[k]['median'])}</td><td>{_f(t[k]['mean'])}</td>"
                          f"<td>{_f(t[k]['max'])}</td><td>{t[k]['n']}</td></tr>"
                          for k in ("psnr_db", "ssim", "highlight_corner_disagreement_px"))
                + f"</table><p>highlight not found: real {t['highlight_missed']['real']}, "
                  f"twin {t['highlight_missed']['twin']}</p><h3>Worst pairs (lowest SSIM): real | twin | 4×|difference|</h3>"
                + "".join(f"<figure><img alt='{html.escape(p['frame'])}' src='{data_uri(out / rel, 'image/png')}'>"
                          f"<figcaption>{html.escape(p['frame'])}: SSIM {_f(p['ssim'])}, PSNR {_f(p['psnr_db'])} dB, "
                          f"corners {_f(p['highlight_corner_disagreement_px'])} px</figcaption></figure>"
                          for rel, p in worst_imgs))
    proxy = ("<p class='proxy'>PROXY: the 'real' capture here is a pseudo-real set rendered by procam, "
             "not real data.</p>") if res["proxy"] else ""
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>procam sim-to-real gap</title>
<style>body{{font-family:sans-serif;margin:24px;color:#222}} table{{border-collapse:collapse;margin:8px 0 18px}}
td,th{{border:1px solid #bbb;padding:4px 8px;font-size:13px;text-align:right}} th{{background:#eee}}
.proxy{{background:#fff3cd;padding:8px;border:1px solid #e0c060}} figure{{display:block;margin:8px 0}}</style>
</head><body><h1>Sim-to-real gap</h1>{proxy}
<p>model <code>{html.escape(res['model'])}</code>; real <code>{html.escape(res['real'])}</code>;
sim <code>{html.escape(str(res['sim']))}</code>; twin <code>{html.escape(str(res['twin']))}</code>.
ImageNet features: {html.escape(res['imagenet'])}. Camera frames averaged per image:
{html.escape(format_captures(res.get("captures", {})))}.</p>
<h2>Open-loop prediction error (mm; per axis, and the translation L2)</h2>
<table><tr><th>frames</th><th>n</th><th>tag misses</th>{head}<th>L2 median</th><th>L2 p95</th></tr>{rows}</table>
{ratio}{worst}
<h2>Feature distributions</h2><p>sim_half_vs_half is the no-gap reference: two random halves of the synthetic set.</p>
{feat}{twin}</body></html>"""
    p = out / "gap.html"
    write_text(p, page)
    return p
