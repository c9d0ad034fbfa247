"""The two sides of a closed-loop trial: what a policy may know, and the simulated rig.

A policy sees only what a real rig's software has: the calibrated intrinsics of camera
and projector, the tag's family, id and size, the highlight it draws, the dof being
corrected, camera frames, and a way to project a pattern and capture a frame. The true
extrinsic, the true tag pose and the scene spec stay on the rig's side (:class:`SimRig`);
only the oracle is handed the truth (docs/design.md#closed-loop-evaluation-and-its-honesty-rules).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gen.core.spec import Intrinsics


@dataclass(frozen=True)
class TagInfo:
    """The tag as printed: what a user types into a rig's config."""

    family: str
    """AprilTag family, e.g. tag36h11."""
    tag_id: int
    """Tag id."""
    size_m: float
    """Side of the black square (m)."""


@dataclass(frozen=True)
class HighlightInfo:
    """The highlight the system draws."""

    color: tuple
    """Linear RGB emission of the highlight, each in [0, 1]."""
    size_m: float
    """Side of the square in the tag plane (m)."""


@dataclass(frozen=True)
class RigView:
    """Everything a non-oracle policy may know about the rig: no pose, no scene truth."""

    camera: Intrinsics
    """Camera intrinsics (gen.core.spec.Intrinsics: size, fx, fy, cx, cy; ``.K``)."""
    projector: Intrinsics
    """Projector intrinsics and resolution."""
    tag: TagInfo
    """The printed tag."""
    highlight: HighlightInfo
    """The drawn highlight."""
    dof: str
    """Axes being corrected: xy | xyz | 6dof."""

    @classmethod
    def from_spec(cls, spec, dof: str) -> "RigView":
        """Copy only intrinsics, tag and highlight from a SceneSpec (no pose, no appearance)."""
        c, p = spec.camera, spec.projector
        return cls(Intrinsics(**c.intrinsics()), Intrinsics(**p.intrinsics()),
                   TagInfo(spec.tag.family, int(spec.tag.tag_id), float(spec.tag.size_m)),
                   HighlightInfo(tuple(float(v) for v in spec.highlight.color), float(spec.highlight.size_m)),
                   dof)


class SimRig:
    """The simulated physical rig: projects a pattern with the true projector, captures a frame.

    ``fr``: a gen.render.FrameRenderer of the trial's scene; ``pipe``: the camera pipeline;
    ``rng``: the camera noise stream; ``frames``: camera frames averaged per capture
    (gen.core.camera_pipeline.capture; EvalConfig.captures). Policies call
    :meth:`project_capture` only.
    """

    def __init__(self, spec, fr, pipe, rng: np.random.Generator, frames: int = 1):
        self._spec, self._fr, self._pipe, self._rng, self._frames = spec, fr, pipe, rng, frames

    def project_capture(self, pattern: np.ndarray) -> np.ndarray:
        """Show ``pattern`` ((Hp, Wp) or (Hp, Wp, 3), uint8 or float in [0, 1]) -> sRGB uint8 frame (H, W, 3).

        The projector's own response (black level, gamma, blur) is applied, as a real one does."""
        from gen.core.camera_pipeline import capture
        from gen.core.pattern import projector_emission

        x = np.asarray(pattern)
        x = x.astype(np.float32) * np.float32(1 / 255) if x.dtype == np.uint8 else x.astype(np.float32)
        e = projector_emission(self._spec.projector, x)
        e = e[..., None] if e.ndim == 2 else e
        if self._fr.renderer != "transport" and e.shape[-1] == 1:  # Cycles takes RGB images
            e = np.repeat(e, 3, axis=2)
        return capture(self._fr.frame_emission(e), self._pipe, self._rng, self._frames)
