"""Closed-loop correction through re-rendering (the paper's test protocol, simulated).

Trial i draws its scene from ``SeedSequence(seed, spawn_key=(1, i))``: dataset scenes use
``spawn_key=(i,)``, so no trial scene is one that training saw. Per trial:
believed = true ⊕ offset0; loop: pattern from the believed extrinsic and the tag pose ->
re-render -> policy predicts c -> believed ← believed ⊕ step·c; stop when |c| (its
translation part) < eps, or after max_iters updates. Every policy runs on the same trials,
the same frames' noise and the same tag pose.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from gen import geometry as geo
from gen.camera_pipeline import apply
from gen.detect import detect_tags, refine_corners_ecc, tag_pose_from_corners
from gen.errors import ProcamError
from gen.pattern import projector_emission

#: The reference row of the report.
PAPER_ROW = {"policy": "paper: ResNet-50, 100 real sequences", "median_final_error_m": 5e-4}


@dataclass(frozen=True)
class EvalConfig:
    trials: int = 30
    """Number of trials (scenes)."""
    step: float = 0.5
    """ALPHA: fraction of each prediction applied, in (0, 1]."""
    eps_m: float = 2e-4
    """Stop when the predicted translation correction is below this (m)."""
    max_iters: int = 20
    """At most this many updates per trial."""
    seed: int = 0
    """Root seed of the trials (disjoint from the dataset's scene streams)."""
    renderer: Literal["transport", "cycles"] = "transport"
    """transport: one Cycles render per trial, composites per iteration; cycles: full renders."""
    policies: tuple[str, ...] = ("model", "geometric", "oracle")
    """Policies to compare on the same trials."""
    success_m: float = 1e-3
    """A trial succeeds when its final error is below this (m)."""
    tag_pose: Literal["detector", "truth"] = "detector"
    """Tag pose (and corners) for the pattern and policies: OpenCV's detector on an ambient
    frame (as a rig), or ground truth (isolates the policy's own error)."""

    def check(self):
        out = []
        if not 0 < self.step <= 1:
            out.append(("step", "ALPHA must lie in (0, 1]", self.step))
        if self.trials < 1:
            out.append(("trials", "must be >= 1", self.trials))
        if self.max_iters < 1:
            out.append(("max_iters", "must be >= 1", self.max_iters))
        if not self.eps_m > 0:
            out.append(("eps_m", "must be positive", self.eps_m))
        for p in self.policies:
            if p not in POLICIES:
                out.append(("policies", f"unknown policy; known: {', '.join(POLICIES)}", p))
        return out


POLICIES = ("model", "geometric", "oracle", "structured-light")


@dataclass
class Context:
    spec: object
    image: np.ndarray
    T_true: np.ndarray
    T_believed: np.ndarray
    ambient: np.ndarray | None = None
    """The trial's frame with the projector showing black (sRGB uint8)."""
    tag_corners_px: np.ndarray | None = None
    """The tag's corners detected in ``ambient`` (4, 2) px."""
    renderer: object = None
    pipeline: object = None
    rng: object = None


@dataclass
class TrialResult:
    trial: int
    policy: str
    errors_m: list[float] = field(default_factory=list)
    """Translation error |p_believed - p_true| before each update and after the last (m)."""
    rot_errors_rad: list[float] = field(default_factory=list)
    pred_norms_m: list[float] = field(default_factory=list)
    iterations: int = 0
    converged: bool = False
    lost: bool = False
    wall_s: float = 0.0
    images: int = 0
    factors: dict = field(default_factory=dict)
    frames: list = field(default_factory=list)

    @property
    def final_error_m(self) -> float:
        return self.errors_m[-1]

    @property
    def diverged(self) -> bool:
        return self.errors_m[-1] > self.errors_m[0]


def trial_rng(seed: int, i: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(1, i)))


def _err(T_b, T_true):
    e = geo.extrinsic_error(T_b, T_true)
    return float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))


def run_trial(cfg, ecfg: EvalConfig, i: int, policies: dict, keep_frames: bool = False) -> list[TrialResult]:
    """Run every policy on trial ``i``; returns one TrialResult per policy."""
    from gen.randomize import sample_config
    from gen.render import FrameRenderer
    from gen.transport import draw_offset

    rng = trial_rng(ecfg.seed, i)
    spec, pipe, factors = sample_config(cfg, rng)
    seq = cfg.sequence
    o0 = draw_offset(rng, seq.dof, seq.offset_range_m, seq.rot_range_rad)
    noise_seed = int(rng.integers(0, 2**63 - 1))
    fr = FrameRenderer(spec, cfg.render, ecfg.renderer)
    T_true = spec.projector.T
    black = projector_emission(spec.projector, np.zeros((spec.projector.height, spec.projector.width, 3), np.float32))
    amb = apply(fr.frame_emission(black), pipe, np.random.default_rng(noise_seed))
    # the tag is found once per trial, in the ambient frame (the highlight can hide its code)
    dets = [d for d in detect_tags(amb, spec.tag.family) if d.tag_id == spec.tag.tag_id]
    # ECC over all of the tag's edges: ~0.05 px corners, ~0.6 mm RMS depth at 1 m (aruco alone ~2.8 mm)
    tag_px = refine_corners_ecc(amb, dets[0], spec.tag.family) if dets else None
    if ecfg.tag_pose == "truth":  # the policy's own error: tag pose and corners from truth
        from gen.pattern import tag_corners_px

        T_cam_from_tag, tag_px = spec.T_cam_from_tag, tag_corners_px(spec)
    else:
        T_cam_from_tag = tag_pose_from_corners(tag_px, spec.camera.K, spec.tag.size_m) if dets else None
    results = []
    for name, policy in policies.items():
        res = TrialResult(i, name, factors=dict(factors, dof=seq.dof))
        frame_rng = np.random.default_rng(noise_seed + 1)
        T_b = geo.apply_offset(T_true, o0)
        t0 = time.perf_counter()
        if T_cam_from_tag is None or tag_px is None:
            res.lost = True
            e, r = _err(T_b, T_true)
            res.errors_m, res.rot_errors_rad = [e], [r]
            results.append(res)
            continue
        if hasattr(policy, "calibrate"):  # one-shot methods (structured light)
            T_b, res.images = policy.calibrate(spec, fr, pipe, frame_rng, T_b, T_cam_from_tag)
            e, r = _err(geo.apply_offset(T_true, o0), T_true)
            res.errors_m, res.rot_errors_rad = [e], [r]
            e, r = _err(T_b, T_true)
            res.errors_m.append(e)
            res.rot_errors_rad.append(r)
            res.converged = True
            res.iterations = 1
            res.wall_s = time.perf_counter() - t0
            results.append(res)
            continue
        for it in range(ecfg.max_iters + 1):
            e, r = _err(T_b, T_true)
            res.errors_m.append(e)
            res.rot_errors_rad.append(r)
            img = apply(fr.frame(T_b, T_cam_from_tag), pipe, frame_rng)
            res.images += 1
            if keep_frames:
                res.frames.append(img)
            pred = policy(Context(spec, img, T_true, T_b, amb, tag_px, fr, pipe, frame_rng))
            if pred is None:
                res.lost = True
                break
            pn = float(np.linalg.norm(np.asarray(pred)[:3]))
            res.pred_norms_m.append(pn)
            if pn < ecfg.eps_m:
                res.converged = True
                break
            if it == ecfg.max_iters:
                break
            T_b = geo.apply_correction(T_b, ecfg.step * np.asarray(pred, float))
            res.iterations += 1
        res.wall_s = time.perf_counter() - t0
        results.append(res)
    return results


def make_policies(names, dof: str, model_path=None, device: str = "cpu") -> dict:
    from .policies import GeometricPolicy, ModelPolicy, OraclePolicy

    out = {}
    for n in names:
        if n == "model":
            if model_path is None:
                raise ProcamError("--model", "is required for --policy model")
            from train.predict import Predictor

            pred = Predictor(model_path, device)
            if pred.dof != dof:
                raise ProcamError("--model", f"was trained for dof {pred.dof!r}, the config asks for {dof!r}", str(model_path))
            out[n] = ModelPolicy(pred)
        elif n == "geometric":
            out[n] = GeometricPolicy(dof)
        elif n == "oracle":
            out[n] = OraclePolicy(dof)
        elif n == "structured-light":
            from .structured_light import StructuredLightPolicy

            out[n] = StructuredLightPolicy(dof)
    return out


def summarize(results: list[TrialResult], ecfg: EvalConfig) -> list[dict]:
    rows = []
    for name in dict.fromkeys(r.policy for r in results):
        rs = [r for r in results if r.policy == name]
        fe = np.array([r.final_error_m for r in rs])
        conv = [r.iterations for r in rs if r.converged]
        rows.append({
            "policy": name, "trials": len(rs),
            "median_final_error_m": float(np.median(fe)), "p95_final_error_m": float(np.percentile(fe, 95)),
            "max_final_error_m": float(fe.max()), "success_rate": float(np.mean(fe < ecfg.success_m)),
            "median_iterations": float(np.median(conv)) if conv else float("nan"),
            "diverged": int(sum(r.diverged for r in rs)),
            "hit_max_iters": int(sum((not r.converged) and (not r.lost) for r in rs)),
            "lost": int(sum(r.lost for r in rs)),
            "median_images": float(np.median([r.images for r in rs])),
            "median_wall_s": float(np.median([r.wall_s for r in rs])),
            "median_initial_error_m": float(np.median([r.errors_m[0] for r in rs])),
        })
    return rows


FACTORS = ("light_level", "table_texture", "tag_roughness", "tag_size_m", "camera_distance_m", "projector_baseline_m",
           "projector_gamma", "projector_black_level", "projector_blur_px")


def breakdown(results: list[TrialResult]) -> dict:
    """Median final error per policy, by domain factor (numbers in tertiles, labels by value)."""
    out = {}
    trials = sorted({r.trial for r in results})
    for f in FACTORS:
        vals = {r.trial: r.factors.get(f) for r in results if f in r.factors}
        if not vals or len({json.dumps(v) for v in vals.values()}) < 2:
            continue  # absent or constant over the trials: nothing to break down
        if all(isinstance(v, str) for v in vals.values()):
            bins = {t: str(v) for t, v in vals.items()}
        else:
            v = np.array([vals[t] for t in trials if t in vals], float)
            q = np.quantile(v, [1 / 3, 2 / 3])
            edges = [v.min(), q[0], q[1], v.max()]
            names = [f"{edges[k]:.3g}-{edges[k + 1]:.3g}" for k in range(3)]
            bins = {t: names[int(np.searchsorted(q, vals[t], side="right"))] for t in vals}
        table = {}
        for b in sorted(set(bins.values())):
            table[b] = {}
            for p in dict.fromkeys(r.policy for r in results):
                fe = [r.final_error_m for r in results if r.policy == p and bins.get(r.trial) == b]
                if fe:
                    table[b][p] = {"median_final_error_m": float(np.median(fe)), "trials": len(fe)}
        out[f] = table
    return out


def evaluate(cfg, ecfg: EvalConfig, model_path=None, device: str = "cpu",
             progress: bool = True) -> tuple[list[TrialResult], list[dict]]:
    """All trials for all policies; frames are kept for the first trial that was not lost (the GIF)."""
    from tqdm import tqdm

    policies = make_policies(ecfg.policies, cfg.sequence.dof, model_path, device)
    results, have_frames = [], False
    for i in tqdm(range(ecfg.trials), desc="trials", unit="trial", disable=not progress):
        rs = run_trial(cfg, ecfg, i, policies, keep_frames=not have_frames)
        have_frames = have_frames or any(r.frames for r in rs)
        results += rs
    return results, summarize(results, ecfg)
