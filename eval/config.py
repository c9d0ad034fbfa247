"""Evaluation configs (frozen dataclasses, no heavy imports: the CLI reads their docs)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from gen.core.geometry import FLAT_CHECK_PX, TAG_FRAME, TAG_FRAMES
from gen.core.squarefit import SQUARE_CHECK_M, SQUARE_READER

POLICIES = ("model", "geometric", "oracle", "structured-light", "geometric-plain")
"""Policy names the closed loop knows (``geometric-plain``: the geometric baseline without the
specular clamp, the reader of releases before it, for comparison)."""


@dataclass(frozen=True)
class EvalConfig:
    trials: int = 30
    """Number of trials (scenes)."""
    alpha: float = 0.5
    """Step size α: fraction of each predicted correction applied per update, in (0, 1]
    (``--alpha``, also ``--step``)."""
    eps_m: float = 2e-4
    """Stop when the predicted translation correction is below this (m), on ``confirm``
    consecutive frames."""
    confirm: int = 2
    """Consecutive frames whose predicted correction must be below ``eps_m`` before the loop
    stops (each still applies its small step). 1 stops at the first; 2 costs one frame and
    turns one noisy small prediction far from the truth into another look, not a false stop."""
    stop_sigma_m: float = 1e-3
    """A policy that reports its own expected error (the tag-plane model's sigma) counts a
    frame towards the stop only when that error is below this (m), so the loop never declares
    convergence while the policy itself expects to be off by more than the success bar
    (``success_m``, the default's value). Such a trial runs on (its steps still averaging) and,
    if it never gets sure, ends at ``max_iters`` as not converged rather than as a false stop.
    0 turns the gate off; policies without a sigma (geometric) are not gated."""
    square_check_m: float = SQUARE_CHECK_M
    """The tag-plane model's square check (m, in the tag plane): where the network's
    displacement and the square fit's (gen.core.squarefit: the highlight's known side fitted to
    its added light over the tag's known cells, which a glossy tag's drowned ink does not
    mislead) lie farther apart than this, the policy steps by the fit's and reports at least
    that distance as its expected error, so the sigma gate refuses the stop. The default is the
    success bar, as for ``stop_sigma_m``; 0 = off (docs/design.md, "The square check")."""
    square_reader: Literal["nominal", "side"] = SQUARE_READER
    """The square check's fit (gen.core.squarefit.SQUARE_READERS): nominal, the highlight's drawn
    side over every pixel; side, its side searched over the pixels the frame does not clip
    (docs/design.md, "The square's side and clipped pixels")."""
    step_rule: Literal["constant", "kesten"] = "kesten"
    """How the step shrinks. constant: every update applies α·c. kesten (Kesten 1958): update
    k applies α / (1 + n_k)·c, where n_k counts the updates so far whose correction pointed
    against the one before it (translation inner product < 0). A noise-free loop never
    reverses (α ≤ 1 does not overshoot), so its steps stay α; a loop whose predictions
    scatter about the truth averages them instead of chasing each one."""
    max_iters: int = 20
    """At most this many updates per trial."""
    seed: int = 0
    """Root seed of the trials (disjoint from the dataset's scene streams)."""
    captures: int = 8
    """Camera frames averaged per look (the ambient frame, each iteration's frame and each
    structured-light pattern), as a rig averages a static scene's stream to beat sensor noise
    (gen.core.camera_pipeline.capture). 8 (about a quarter second of a 30 fps camera) by
    default since rule 8 kept it (docs/design.md, "Averaged captures"); 1: one frame, the
    paper's protocol and the default before."""
    renderer: Literal["transport", "cycles"] = "transport"
    """transport: one Cycles render per trial, composites per iteration; cycles: full renders."""
    policies: tuple[str, ...] = ("model", "geometric", "oracle")
    """Policies to compare on the same trials: model, geometric, oracle, structured-light,
    geometric-plain (geometric without the specular clamp)."""
    success_m: float = 1e-3
    """A trial succeeds when its final error is below this (m)."""
    tag_pose: Literal["detector", "truth", "plane"] = "detector"
    """Tag pose (and corners) for the pattern and policies: OpenCV's detector on an ambient
    frame (as a rig), ground truth (isolates the policy's own error), or plane: the
    detector's corners with the depth from a table plane the rig calibrated once
    (gen.core.detect.tag_pose_on_plane; its error is ``plane_sigma_m``)."""
    plane_sigma_m: float = 3e-4
    """``tag_pose = "plane"``: standard deviation of the calibrated table plane's offset along
    its normal (m), drawn once per trial from its own stream (the trial's draws do not
    change). 0 is a perfect plane."""
    flat_check_px: float = FLAT_CHECK_PX
    """> 0: the tag's corners are found in the ambient frame and again in the projector's
    light alone (a frame with the projector white minus one with it black, each
    gen.core.geometry.FLAT_CAPTURES looks averaged), where no lamp's reflection on a glossy
    tag drags them; where the two disagree by more than this (px, in x or y at some corner)
    or the ambient misses the tag, the lit frame's are used (gen.core.detect.find_tag_checked;
    the default, ``FLAT_CHECK_PX`` = 0.3 px, was kept by rule 7: docs/design.md, "The tag in
    the projector's light"). 0: the ambient's alone, and no lit frame is captured."""
    tag_frame: Literal["ambient", "lit", "fused"] = TAG_FRAME
    """Which frame the tag's corners come from. ambient: the ambient frame's (checked against
    the lit frame where ``flat_check_px`` > 0). lit: the projector's light alone (the frame of
    ``flat_check_px``) wherever the tag is found in it, the ambient's where it is not
    (gen.core.detect.checked_corners' ``frame``; rule 6 kept it off); ``flat_check_px``
    is then unused). fused: checked as ambient; where the two frames agree, both's corners
    weighted by their fits' precision (gen.core.detect.fuse_corners; with ``flat_check_px`` 0
    there is no lit frame and the ambient's are used alone, as with ambient; the fits come from
    the image model, so with ``tag_refine`` "plain" the ambient's are kept; the default since
    rule 15). The
    default is gen.core.geometry.TAG_FRAME (docs/design.md, "The tag in the projector's light")."""
    contradict_sigmas: float = 3.0
    """> 0: for a policy that reports its expected error σ (the tag-plane model), a reading whose
    translation |c| exceeds |c_prev - step| (what the previous reading leaves after the step the
    loop took on it) by more than this many times σ_prev + σ ends the trial lost
    (TrialResult.contradicted): the policy's readings contradict the loop's own steps, so it
    cannot measure, and a large step on such a reading is what makes a trial diverge. 0 = off;
    the default 3 was kept by rule 7 (docs/design.md, "The tag in the projector's light")."""
    tag_refine: Literal["image-model", "plain"] = "image-model"
    """How the detector's tag corners are refined (gen.core.detect.refine_corners_ecc).
    image-model: ECC against a template blurred and lit like the image (the tag's blur σ, px,
    and an affine light across it are fitted); plain: the previous release's ECC, a sharp
    template with one gain and offset (docs/design.md, "The closed loop's error budget", term 2)."""
    tag_noise: Literal["model", "none"] = "model"
    """How the detector reads light from the tag's frames. model: the rig knows its camera's
    sensor noise (a photon-transfer calibration at the locked exposure; in simulation the
    camera pipeline's shot and read noise), and the ambient's and the lit frame's values are
    corrected for the bias that noise leaves after clipping and 8-bit sRGB encoding before the
    corners are refined (gen.core.detect.unbiased_linear, flat_field_frame's ``noise``);
    none: plain sRGB linearisation, the default until rule 11 kept the model (docs/design.md,
    "The camera's noise floor")."""

    def check(self):
        out = []
        if not 0 < self.alpha <= 1:
            out.append(("alpha", "must lie in (0, 1]", self.alpha))
        if self.trials < 1:
            out.append(("trials", "must be >= 1", self.trials))
        if not self.plane_sigma_m >= 0:
            out.append(("plane_sigma_m", "must be >= 0 (m)", self.plane_sigma_m))
        if self.max_iters < 1:
            out.append(("max_iters", "must be >= 1", self.max_iters))
        if self.captures < 1:
            out.append(("captures", "must be >= 1", self.captures))
        if self.confirm < 1:
            out.append(("confirm", "must be >= 1", self.confirm))
        if not self.flat_check_px >= 0:
            out.append(("flat_check_px", "must be >= 0 (px; 0 = off)", self.flat_check_px))
        if not self.contradict_sigmas >= 0:
            out.append(("contradict_sigmas", "must be >= 0 (0 = off)", self.contradict_sigmas))
        if not self.square_check_m >= 0:
            out.append(("square_check_m", "must be >= 0 (m; 0 = off)", self.square_check_m))
        if not self.stop_sigma_m >= 0:
            out.append(("stop_sigma_m", "must be >= 0 (m; 0 = off)", self.stop_sigma_m))
        if self.tag_noise not in ("model", "none"):
            out.append(("tag_noise", "must be model or none", self.tag_noise))
        if self.tag_frame not in TAG_FRAMES:
            out.append(("tag_frame", f"must be one of {', '.join(TAG_FRAMES)}", self.tag_frame))
        if not self.eps_m > 0:
            out.append(("eps_m", "must be positive", self.eps_m))
        for p in self.policies:
            if p not in POLICIES:
                out.append(("policies", f"unknown policy; known: {', '.join(POLICIES)}", p))
        return out


@dataclass(frozen=True)
class GapConfig:
    max_sim: int = 300
    """At most this many synthetic frames (drawn from the dataset's test split, else all)."""
    seed: int = 0
    """Seed of every draw here: the synthetic subset, the halves, KID subsets, classifier folds,
    and (from a stream of its own, so the others do not move) the gap ratio's bootstrap."""
    batch_size: int = 16
    """Frames per forward pass."""
    kid_subsets: int = 100
    """KID: number of random subset pairs."""
    kid_subset_size: int = 1000
    """KID: rows per subset (capped by the smaller set)."""
    folds: int = 5
    """Domain classifier: cross-validation folds (capped by the smaller set)."""
    tag_margin: float = 0.35
    """Tag region for PSNR/SSIM: the tag corners' box grown by this fraction on each side."""
    worst: int = 4
    """Number of worst twin pairs shown side by side, and of largest-error frames that gap.html
    lists per domain (gap.json keeps every frame's error)."""
    imagenet_weights: str = "imagenet"
    """ImageNet ResNet-50 features: imagenet (torchvision's, if cached), none, or a state-dict PATH."""
    square_check_m: float = SQUARE_CHECK_M
    """Tag-plane models: the square check of each frame's fine view, as in the closed loop
    (EvalConfig.square_check_m; m, 0 = off)."""
    square_reader: Literal["nominal", "side"] = SQUARE_READER
    """The square check's fit, as in the closed loop (EvalConfig.square_reader)."""
    ratio_resamples: int = 2000
    """The gap ratio (the real set's median open-loop error over the synthetic set's): bootstrap
    resamples of its interval, each drawing whole sequences of both sets with replacement."""
    ratio_level: float = 0.9
    """The gap ratio's interval: the central fraction of its bootstrap distribution."""

    def check(self):
        out = []
        if not 0 < self.ratio_level < 1:
            out.append(("--ratio-level", "must lie in (0, 1)", self.ratio_level))
        for n in ("max_sim", "batch_size", "kid_subsets", "worst", "ratio_resamples"):
            if getattr(self, n) < 1:
                out.append((f"--{n.replace('_', '-')}", "must be >= 1", getattr(self, n)))
        if self.folds < 2:
            out.append(("--folds", "must be >= 2", self.folds))
        if self.tag_margin < 0:
            out.append(("--tag-margin", "must be >= 0", self.tag_margin))
        if not self.square_check_m >= 0:
            out.append(("--square-check", "must be >= 0 (m; 0 = off)", self.square_check_m))
        return out
