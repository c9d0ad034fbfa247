"""Closed-loop correction through re-rendering (the paper's test protocol, simulated).

Trial i draws its scene from ``SeedSequence(seed, spawn_key=(1, i))``: dataset scenes use
``spawn_key=(i,)``, so no trial scene is one that training saw. Per trial:
believed = true ⊕ offset0; loop: pattern from the believed extrinsic and the tag pose ->
re-render -> policy predicts c -> believed ← believed ⊕ step·c (step = alpha, shrunk by
Kesten's rule after each reversal of the correction: EvalConfig.step_rule); stop when |c|
(its translation part) < eps on ``confirm`` consecutive frames (and, for a policy that reports
its expected error, that error < EvalConfig.stop_sigma_m), or after max_iters updates. Every policy runs on the same trials,
the same frames' noise and the same tag pose.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace

import numpy as np

from gen.core import geometry as geo
from gen.core.camera_pipeline import capture
from gen.core.detect import find_tag_checked, lit_frame_needed, tag_pose_from_corners, tag_pose_on_plane
from gen.core.errors import ProcamError

from eval.config import POLICIES, EvalConfig

#: The reference row of the report.
PAPER_ROW = {"policy": "paper: ResNet-50, 100 real sequences", "median_final_error_mm": 0.5}




@dataclass
class Context:
    """What a policy is handed each iteration: no ground truth (eval.rig.RigView)."""

    rig: object
    """eval.rig.RigView: intrinsics, tag, highlight, dof."""
    image: np.ndarray
    """The camera frame with the current pattern (sRGB uint8, (H, W, 3))."""
    T_believed: np.ndarray
    """The believed T_proj_from_cam (4x4, m) that placed the pattern."""
    ambient: np.ndarray | None = None
    """The trial's frame with the projector showing black (sRGB uint8)."""
    tag_corners_px: np.ndarray | None = None
    """The tag's detected corners (4, 2) px: in ``ambient``, or in the projector's light
    (EvalConfig.tag_frame, flat_check_px)."""
    T_cam_from_tag: np.ndarray | None = None
    """The tag pose the pattern was placed with (4x4, m): from the detector (or truth with
    ``tag_pose = "truth"``, which isolates the policy's own error)."""


@dataclass
class TrialResult:
    trial: int
    policy: str
    errors_m: list[float] = field(default_factory=list)
    """Translation error |p_believed - p_true| before each update and after the last (m)."""
    rot_errors_rad: list[float] = field(default_factory=list)
    """Rotation error |log(R_believed R_trueᵀ)| before each update and after the last (rad)."""
    pred_norms_m: list[float] = field(default_factory=list)
    """|prediction| of each iteration (m, translation part)."""
    sigmas_m: list[float] = field(default_factory=list)
    """The policy's own expected absolute error of each prediction (m, in the tag plane),
    for policies that report one (the tag-plane model); empty otherwise."""
    unsure_frames: int = 0
    """Frames whose correction was under eps but whose sigma was at or over
    ``EvalConfig.stop_sigma_m``, so they did not count towards the stop."""
    iterations: int = 0
    converged: bool = False
    """The policy stopped itself (|prediction| < eps on ``confirm`` consecutive frames, or a
    one-shot method returned)."""
    lost: bool = False
    """The policy reported that it could not measure (no tag, no highlight, failed decode)."""
    contradicted: bool = False
    """Lost because a reading contradicted the loop's own steps (EvalConfig.contradict_sigmas)."""
    tag_missed: bool = False
    """The tag was not found in the trial's ambient frame, nor in its lit frame where one was
    taken (so every policy is lost)."""
    tag_pose: str = "detector"
    """Where the tag pose came from: detector (OpenCV on the ambient frame) or truth."""
    tag_source: str = "ambient"
    """Which frame the tag's corners came from: ambient, flat (the projector's light alone:
    EvalConfig.tag_frame, or where the ambient's disagreed: flat_check_px), fused (both, where
    they agreed: EvalConfig.tag_frame "fused"), none (missed) or truth."""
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

    def false_stop(self, success_m: float) -> bool:
        """Stopped by its own criterion while the error still exceeds ``success_m`` (m)."""
        return self.converged and self.final_error_m >= success_m


def trial_rng(seed: int, i: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(1, i)))


def draw_trial(cfg, seed: int, i: int):
    """Trial ``i`` of ``seed``: ``(spec, camera pipeline, factors, initial offset o0, noise
    seed)``, every draw from :func:`trial_rng` in this order (the scene, the offset, the seed
    of the trial's sensor noise)."""
    from gen.randomize import sample_config
    from gen.core.draws import draw_offset

    rng = trial_rng(seed, i)
    spec, pipe, factors = sample_config(cfg, rng)
    seq = cfg.sequence
    o0 = draw_offset(rng, seq.dof, seq.offset_range_m, seq.rot_range_rad)
    return spec, pipe, factors, o0, int(rng.integers(0, 2**63 - 1))


def trial_capture(cfg, spec, pipe, noise_seed: int, renderer: str, captures: int = 1):
    """A trial's rig before any pattern: ``(FrameRenderer, camera pipeline with the exposure
    locked as in datasets, ambient frame (H, W, 3) uint8 of ``captures`` averaged looks with
    the projector black)``; the sensor noise from ``default_rng(noise_seed)``."""
    from gen.render import FrameRenderer, lock_exposure

    from .rig import SimRig

    fr = FrameRenderer(spec, cfg.render, renderer)
    pipe = lock_exposure(cfg, fr, pipe)  # the camera's auto-exposure, locked for the trial, as in datasets
    black = np.zeros((spec.projector.height, spec.projector.width, 3), np.float32)
    amb = SimRig(spec, fr, pipe, np.random.default_rng(noise_seed), captures).project_capture(black)
    return fr, pipe, amb


def rig_noise(pipe, ecfg: EvalConfig):
    """The noise of the trial's ambient frame as the rig knows it (gen.core.detect.SensorNoise:
    its camera's shot and read noise at the locked exposure, calibrated once, and the
    ``ecfg.captures`` frames it averages) when ``ecfg.tag_noise`` is "model", else None."""
    from gen.core.detect import SensorNoise

    if ecfg.tag_noise != "model" or not pipe.is_noisy:
        return None
    return SensorNoise(float(pipe.shot_noise), float(pipe.read_noise), int(ecfg.captures))


def lit_capture(spec, fr, pipe, noise_seed: int, noise=None) -> np.ndarray:
    """(H, W, 3) sRGB uint8: the trial's tag in the projector's light alone
    (gen.core.detect.flat_field_frame of a projector-white and a projector-black frame, each
    :data:`gen.core.geometry.FLAT_CAPTURES` looks averaged), their sensor noise from streams of their own
    (``SeedSequence(noise_seed, spawn_key=(3,))`` and ``(4,)``), so no other frame's noise changes.
    ``noise``: the rig's calibrated sensor noise (:func:`rig_noise`; its frame count is set to
    FLAT_CAPTURES here), passed to flat_field_frame."""
    from gen.core.detect import flat_field_frame

    from .rig import SimRig

    shape = (spec.projector.height, spec.projector.width, 3)
    looks = [SimRig(spec, fr, pipe, np.random.default_rng(np.random.SeedSequence(entropy=noise_seed, spawn_key=(k,))),
                    geo.FLAT_CAPTURES).project_capture(np.full(shape, level, np.float32))
             for k, level in ((3, 1.0), (4, 0.0))]
    return flat_field_frame(*looks, noise=None if noise is None else replace(noise, frames=geo.FLAT_CAPTURES))


def calibrated_plane(spec, ecfg: EvalConfig, i: int) -> tuple[np.ndarray, float]:
    """The table plane (n (3,), d m; ``n · X = d`` in the camera frame) that trial ``i``'s rig
    calibrated: the tag's true plane, offset along its normal by N(0, ``ecfg.plane_sigma_m``)
    from a stream of its own (``spawn_key=(2, i)``), so the trial's draws are unchanged."""
    T = spec.T_cam_from_tag
    n = T[:3, 2]
    rng = np.random.default_rng(np.random.SeedSequence(entropy=ecfg.seed, spawn_key=(2, i)))
    return n, float(n @ T[:3, 3]) + ecfg.plane_sigma_m * float(rng.standard_normal())


def _err(T_b, T_true):
    e = geo.extrinsic_error(T_b, T_true)
    return float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))


def run_trial(cfg, ecfg: EvalConfig, i: int, policies: dict, keep_frames: bool = False,
              rig_view=None, tag_poses: tuple[str, ...] | None = None) -> list[TrialResult]:
    """Run every policy on trial ``i``; returns one TrialResult per policy (and tag pose).

    Policies receive a :class:`Context` built from ``rig_view(spec, dof)`` (default
    :meth:`eval.rig.RigView.from_spec`); a policy with ``needs_truth = True`` (the oracle)
    is also handed the true extrinsic through ``set_truth``. ``tag_poses``: run the policies
    once per tag-pose source (default ``(ecfg.tag_pose,)``) on the same render."""
    from .rig import RigView

    spec, pipe, factors, o0, noise_seed = draw_trial(cfg, ecfg.seed, i)
    seq = cfg.sequence
    fr, pipe, amb = trial_capture(cfg, spec, pipe, noise_seed, ecfg.renderer, ecfg.captures)
    T_true = spec.projector.T
    view = (rig_view or RigView.from_spec)(spec, seq.dof)
    # the tag is found once per trial, with the projector black (the highlight can hide its
    # code), and checked against the projector's light alone (EvalConfig.flat_check_px), or
    # taken from it (EvalConfig.tag_frame)
    poses = tag_poses or (ecfg.tag_pose,)
    detected = any(p != "truth" for p in poses)  # truth alone uses no detected corners: no lit frame
    noise = rig_noise(pipe, ecfg)
    lit = (lit_capture(spec, fr, pipe, noise_seed, noise)
           if detected and lit_frame_needed(ecfg.tag_frame, ecfg.flat_check_px) else None)
    tag_det, tag_source = find_tag_checked(amb, lit, view.tag.family, view.tag.tag_id, ecfg.flat_check_px,
                                           ecfg.tag_frame, noise=noise, image_model=ecfg.tag_refine == "image-model")
    results = []
    for pose in poses:
        if pose == "truth":  # the policy's own error: tag pose and corners from truth
            from gen.core.pattern import tag_corners_px

            T_cam_from_tag, tag_px = spec.T_cam_from_tag, tag_corners_px(spec)
        elif tag_det is None:
            T_cam_from_tag, tag_px = None, None
        elif pose == "plane":  # the detector's corners, the depth from the rig's table plane
            tag_px = tag_det
            T_cam_from_tag = tag_pose_on_plane(tag_px, view.camera.K, view.tag.size_m,
                                               calibrated_plane(spec, ecfg, i))
        else:
            tag_px = tag_det
            T_cam_from_tag = tag_pose_from_corners(tag_px, view.camera.K, view.tag.size_m)
        for name, policy in policies.items():
            res = TrialResult(i, name, factors=dict(factors, dof=seq.dof), tag_pose=pose,
                              tag_source="truth" if pose == "truth" else tag_source)
            _run_policy(res, policy, ecfg, fr, pipe, spec, view, amb, tag_px, T_cam_from_tag,
                        geo.apply_offset(T_true, o0), T_true, noise_seed, keep_frames)
            results.append(res)
    return results


def _run_policy(res, policy, ecfg, fr, pipe, spec, view, amb, tag_px, T_cam_from_tag, T_b, T_true, noise_seed,
                keep_frames):
    """One policy's loop on one trial (fills ``res``)."""
    from .rig import SimRig

    frame_rng = np.random.default_rng(noise_seed + 1)
    if getattr(policy, "needs_truth", False):
        policy.set_truth(T_true)
    t0 = time.perf_counter()

    def record(T):
        e, r = _err(T, T_true)
        res.errors_m.append(e)
        res.rot_errors_rad.append(r)

    if T_cam_from_tag is None or tag_px is None:
        res.lost = res.tag_missed = True
        record(T_b)
        return
    if hasattr(policy, "calibrate"):  # one-shot methods (structured light)
        record(T_b)
        T_new, patterns = policy.calibrate(view, SimRig(spec, fr, pipe, frame_rng, ecfg.captures), T_cam_from_tag)
        res.images = patterns * ecfg.captures
        if T_new is None:  # decoding failed: the method says it cannot measure
            res.lost = True
        else:
            T_b = T_new
            res.converged = True
            res.iterations = 1
        record(T_b)
        res.wall_s = time.perf_counter() - t0
        return
    below = 0  # consecutive frames under eps
    reversals, prev = 0, None  # the step rule's state (EvalConfig.step_rule)
    left = None  # (what the last reading leaves after its step (m), its sigma): EvalConfig.contradict_sigmas
    for it in range(ecfg.max_iters + 1):
        record(T_b)
        img = capture(fr.frame(T_b, T_cam_from_tag), pipe, frame_rng, ecfg.captures)
        res.images += ecfg.captures
        if keep_frames:
            res.frames.append(img)
        pred = policy(Context(view, img, T_b.copy(), amb, tag_px.copy(), T_cam_from_tag.copy()))
        if pred is None:
            res.lost = True
            break
        pn = float(np.linalg.norm(np.asarray(pred)[:3]))
        res.pred_norms_m.append(pn)
        sigma = getattr(policy, "last_sigma_m", None)
        if sigma is not None:
            res.sigmas_m.append(float(sigma))
        if contradicts(left, pn, sigma, ecfg.contradict_sigmas):
            res.lost = res.contradicted = True
            break
        unsure = sigma is not None and ecfg.stop_sigma_m > 0 and sigma >= ecfg.stop_sigma_m
        if pn < ecfg.eps_m and unsure:
            res.unsure_frames += 1
        below = below + 1 if pn < ecfg.eps_m and not unsure else 0
        if below >= ecfg.confirm:
            res.converged = True
            break
        if it == ecfg.max_iters:
            break
        c = np.asarray(pred, float)
        if ecfg.step_rule == "kesten" and prev is not None and float(np.dot(c[:3], prev[:3])) < 0:
            reversals += 1
        prev = c
        a = step_size(ecfg, reversals)
        T_b = geo.apply_correction(T_b, a * c)
        left = None if sigma is None else (float(np.linalg.norm((1 - a) * c[:3])), float(sigma))
        res.iterations += 1
    res.wall_s = time.perf_counter() - t0


def contradicts(left: tuple[float, float] | None, pred_norm_m: float, sigma_m: float | None, k: float) -> bool:
    """Whether a reading of translation norm ``pred_norm_m`` (m, expected error ``sigma_m``)
    contradicts the loop's last step: it exceeds ``left[0]``, what the previous reading left
    after the step taken on it (m), by more than ``k`` (σ_prev + σ) (EvalConfig.contradict_sigmas).
    False where ``k`` is 0, there is no previous reading, or either has no σ."""
    if k <= 0 or left is None or sigma_m is None:
        return False
    return pred_norm_m - left[0] > k * (left[1] + float(sigma_m))


def step_size(ecfg: EvalConfig, reversals: int) -> float:
    """The fraction of a correction applied after ``reversals`` reversals (EvalConfig.step_rule)."""
    return ecfg.alpha if ecfg.step_rule == "constant" else ecfg.alpha / (1 + reversals)


def make_policies(names, dof: str, model_path=None, device: str = "cpu",
                  square_check_m: float = EvalConfig.square_check_m,
                  square_reader: str = EvalConfig.square_reader) -> dict:
    """The named policies; the model's with its square check (EvalConfig.square_check_m and
    square_reader)."""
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
            out[n] = ModelPolicy(pred, square_check_m=square_check_m, square_reader=square_reader)
        elif n == "geometric":
            out[n] = GeometricPolicy(dof)
        elif n == "geometric-plain":  # the ambient as it is under a lamp's reflection (releases before the clamp)
            out[n] = GeometricPolicy(dof, specular_clamp=0.0)
        elif n == "oracle":
            out[n] = OraclePolicy(dof)
        elif n == "structured-light":
            from .structured_light import StructuredLightPolicy

            out[n] = StructuredLightPolicy(dof)
    return out


def summarize(results: list[TrialResult], ecfg: EvalConfig) -> list[dict]:
    """One row per policy. Errors in mm and mrad.

    ``success_rate``: final error below ``success_m`` and not lost. ``false_stops``: the
    policy stopped itself while the error was still at least ``success_m``. ``lost``: it
    said it could not measure (or the tag was not found). ``tag_misses``: trials whose tag
    the detector did not find (in the ambient frame, nor in the projector's light).
    ``tag_from_flat``: trials whose corners came from the projector's light
    (EvalConfig.tag_frame, flat_check_px). ``contradicted``: of the lost, those a reading that
    contradicted the loop's steps ended (EvalConfig.contradict_sigmas). ``sigma_held``: trials in which the
    sigma gate (EvalConfig.stop_sigma_m) refused at least one frame under eps."""
    rows = []
    for name in dict.fromkeys(r.policy for r in results):
        rs = [r for r in results if r.policy == name]
        fe = np.array([r.final_error_m for r in rs])
        fr = np.array([r.rot_errors_rad[-1] for r in rs])
        conv = [r.iterations for r in rs if r.converged]
        ok = np.array([(r.final_error_m < ecfg.success_m) and not r.lost for r in rs])
        rows.append({
            "policy": name, "trials": len(rs),
            "median_final_error_mm": float(np.median(fe)) * 1e3, "p95_final_error_mm": float(np.percentile(fe, 95)) * 1e3,
            "max_final_error_mm": float(fe.max()) * 1e3,
            "median_final_rot_error_mrad": float(np.median(fr)) * 1e3,
            "success_rate": float(np.mean(ok)),
            "false_stops": int(sum(r.false_stop(ecfg.success_m) for r in rs)),
            "lost": int(sum(r.lost for r in rs)),
            "contradicted": int(sum(r.contradicted for r in rs)),
            "tag_misses": int(sum(r.tag_missed for r in rs)),
            "tag_from_flat": int(sum(r.tag_source == "flat" for r in rs)),
            "median_iterations": float(np.median(conv)) if conv else float("nan"),
            "diverged": int(sum(r.diverged for r in rs)),
            "hit_max_iters": int(sum((not r.converged) and (not r.lost) for r in rs)),
            "sigma_held": int(sum(r.unsure_frames > 0 for r in rs)),
            "median_images": float(np.median([r.images for r in rs])),
            "median_wall_s": float(np.median([r.wall_s for r in rs])),
            "median_initial_error_mm": float(np.median([r.errors_m[0] for r in rs])) * 1e3,
        })
    return rows


def success_lower_bound(k: int, n: int, confidence: float) -> float:
    """One-sided Clopper-Pearson lower bound on a success rate from ``k`` of ``n`` trials: the
    rate p at which ``k`` or more successes have chance ``1 - confidence`` (0 for k = 0;
    ``(1 - confidence) ** (1 / n)`` for k = n). Exact binomial tail, bisection to 1e-12."""
    import math

    if not 0 <= k <= n or n < 1:
        raise ProcamError("k", f"must lie in [0, n] with n >= 1 (n = {n})", k)
    if k == 0:
        return 0.0

    def tail(p):  # P(X >= k), increasing in p
        return sum(math.comb(n, j) * p ** j * (1.0 - p) ** (n - j) for j in range(k, n + 1))

    lo, hi = 0.0, 1.0
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if tail(mid) < 1.0 - confidence else (lo, mid)
    return lo


def bar_intervals(results: list[TrialResult], success_m: float, rng: np.random.Generator, resamples: int = 2000,
                  level: float = 0.9, reference: str = "geometric") -> dict:
    """How well a table's trials pin its figures: per policy, from ``results`` of one tag pose.

    ``median_mm`` and ``p95_mm``: the central ``level`` of their bootstrap distributions
    (``resamples`` draws of the trials with replacement, from ``rng``; numpy's percentiles);
    ``success_lower``: the one-sided lower bound on the success rate at the confidence of
    that interval's upper tail, ``1 - (1 - level) / 2`` (:func:`success_lower_bound`); and
    with ``reference`` among the policies, ``minus_reference``: the same intervals for the
    policy's median and p95 less the reference's, with the trials drawn together (every
    policy runs on the same trials, so the difference is paired). Every policy must hold the
    same trials."""
    by = {}
    for r in results:
        by.setdefault(r.policy, {})[r.trial] = r
    trials = sorted(next(iter(by.values()))) if by else []
    if any(sorted(v) != trials for v in by.values()):
        raise ProcamError("results", "every policy must hold the same trials", {p: len(v) for p, v in by.items()})
    fe = {p: np.array([v[i].final_error_m for i in trials]) * 1e3 for p, v in by.items()}
    ok = {p: sum((v[i].final_error_m < success_m) and not v[i].lost for i in trials) for p, v in by.items()}
    n = len(trials)
    idx = rng.integers(0, n, (resamples, n))
    boot = {p: (np.median(e[idx], axis=1), np.percentile(e[idx], 95, axis=1)) for p, e in fe.items()}
    tail = 50.0 * (1.0 - level)

    def band(v):
        return [float(x) for x in np.percentile(v, [tail, 100.0 - tail])]

    out = {}
    for p in fe:
        row = {"trials": n, "median_mm": band(boot[p][0]), "p95_mm": band(boot[p][1]),
               "success_lower": success_lower_bound(ok[p], n, 1.0 - (1.0 - level) / 2.0)}
        if reference in fe and p != reference:
            row["minus_reference"] = {"reference": reference, "median_mm": band(boot[p][0] - boot[reference][0]),
                                      "p95_mm": band(boot[p][1] - boot[reference][1])}
        out[p] = row
    return {"level": level, "resamples": resamples, "policies": out}


SUMMARY_COLUMNS = (("policy", "policy", "{}"), ("trials", "trials", "{}"), ("median_images", "images", "{:.0f}"),
                   ("median_final_error_mm", "median mm", "{:.3f}"), ("p95_final_error_mm", "p95 mm", "{:.3f}"),
                   ("max_final_error_mm", "max mm", "{:.3f}"), ("median_final_rot_error_mrad", "rot mrad", "{:.3f}"),
                   ("success_rate", "success", "{:.0%}"), ("false_stops", "false stops", "{}"),
                   ("sigma_held", "σ held", "{}"), ("lost", "lost", "{}"),
                   ("contradicted", "contradicted", "{}"),
                   ("tag_misses", "tag misses", "{}"),
                   ("tag_from_flat", "tag lit", "{}"), ("median_iterations", "iters", "{:g}"),
                   ("median_wall_s", "wall s", "{:.2f}"))


def format_summary(summary: list[dict], paper: bool = True) -> str:
    """The summary as a Markdown table (what the CLI prints and the README quotes)."""
    head = "| " + " | ".join(t for _, t, _ in SUMMARY_COLUMNS) + " |"
    lines = [head, "|" + "---|" * len(SUMMARY_COLUMNS)]
    for row in summary + ([PAPER_ROW] if paper else []):
        cells = [(f.format(row[k]) if k in row else "–") for k, _, f in SUMMARY_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


FACTORS = ("light_level", "table_texture", "tag_roughness", "tag_size_m", "camera_distance_m", "projector_baseline_m",
           "projector_gamma", "projector_black_level", "projector_blur_px")


def eval_intervals(results: list[TrialResult], ecfg: EvalConfig, pose_index: int = 0) -> dict:
    """:func:`bar_intervals` of one evaluation's results of one tag pose (the ``pose_index``-th
    run), drawn from ``SeedSequence(ecfg.seed, spawn_key=(9, pose_index))``: a stream of its
    own, so no trial's draws move, and the same in procam eval, the demo and the benchmark."""
    rng = np.random.default_rng(np.random.SeedSequence(ecfg.seed, spawn_key=(9, pose_index)))
    return bar_intervals(results, ecfg.success_m, rng)


def format_intervals(intervals: dict) -> str:
    """:func:`bar_intervals`' result as lines: each policy's median and p95 intervals (mm), its
    success rate's lower bound, and its differences from the reference."""
    lvl = intervals["level"]
    lines = [f"intervals ({100 * lvl:.0f} %, the trials resampled {intervals['resamples']} times; success: one-sided "
             f"{100 * (1 - (1 - lvl) / 2):.0f} % lower bound)"]
    for p, r in intervals["policies"].items():
        s = (f"  {p}: median {r['median_mm'][0]:.3f}-{r['median_mm'][1]:.3f} mm, p95 {r['p95_mm'][0]:.3f}-"
             f"{r['p95_mm'][1]:.3f} mm, success >= {100 * r['success_lower']:.0f} % of {r['trials']}")
        if "minus_reference" in r:
            m = r["minus_reference"]
            s += (f"; less {m['reference']}: median {m['median_mm'][0]:+.3f} to {m['median_mm'][1]:+.3f}, "
                  f"p95 {m['p95_mm'][0]:+.3f} to {m['p95_mm'][1]:+.3f} mm")
        lines.append(s)
    return "\n".join(lines)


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
                    table[b][p] = {"median_final_error_mm": float(np.median(fe)) * 1e3, "trials": len(fe)}
        out[f] = table
    return out


def evaluate(cfg, ecfg: EvalConfig, model_path=None, device: str = "cpu",
             progress: bool = True) -> tuple[list[TrialResult], list[dict]]:
    """All trials for all policies; frames are kept for the first trial that was not lost (the GIF)."""
    from tqdm import tqdm

    policies = make_policies(ecfg.policies, cfg.sequence.dof, model_path, device, ecfg.square_check_m,
                             ecfg.square_reader)
    results, have_frames = [], False
    for i in tqdm(range(ecfg.trials), desc="trials", unit="trial", disable=not progress):
        rs = run_trial(cfg, ecfg, i, policies, keep_frames=not have_frames)
        have_frames = have_frames or any(r.frames for r in rs)
        results += rs
    return results, summarize(results, ecfg)
