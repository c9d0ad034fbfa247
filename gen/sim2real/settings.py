"""Settings of the sim-to-real tools (frozen dataclasses; no heavy imports, the CLI reads their docs)."""
from __future__ import annotations

from dataclasses import dataclass

#: OpenCV (k1, k2, p1, p2, k3) of the proxy camera: a typical wide webcam lens (barrel).
DEFAULT_DIST = (-0.18, 0.08, 0.0008, -0.0006, 0.0)


@dataclass(frozen=True)
class PseudoRealSettings:
    sequences: int = 6
    """Number of sequences (one scene each)."""
    seed: int = 0
    """Root seed of the proxy's scenes (stream (2, i))."""
    dist: tuple[float, ...] = DEFAULT_DIST
    """Camera lens distortion, OpenCV coefficients k1, k2, p1, p2, k3."""
    flat: bool = False
    """Also record each sequence's ``flat`` and ``dark`` images (the projector white and black,
    8 looks averaged each) and place the highlight with the tag's corners checked against
    them, as a rig with the closed loop's check would. Off by default: on seed 900 it did not
    mend the open loop (docs/design.md, "The tag in the projector's light"), and off, the
    capture is the one the README's gap figure was measured on."""

    captures: int = 1
    """Camera frames averaged into the ambient and each step's image (each with its own noise
    draw: gen.core.camera_pipeline.capture), as a rig averages what its camera streams; written
    to capture.json's ``captures``. 1: one frame, the paper's protocol and the capture the
    README's one-frame gap figure was measured on; 8: the closed loop's looks
    (EvalConfig.captures). The flat and dark images average gen.core.geometry.FLAT_CAPTURES
    frames either way."""

    def check(self):
        out = [] if self.sequences >= 1 else [("--sequences", "must be >= 1", self.sequences)]
        if self.captures < 1:
            out.append(("--captures", "must be >= 1 (camera frames averaged per image)", self.captures))
        if self.seed < 0:
            out.append(("--seed", "must be >= 0", self.seed))
        return out
