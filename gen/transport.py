"""Render once, relight many: frames composited from light-transport bases (no bpy).

For direct light from a point projector (DESIGN.md):

    frame = ambient + projector_white ⊙ emission(π_proj(X))

``ambient`` and ``projector_white`` are the Cycles light-group passes of one render with
the projector emitting white, ``X`` is the Position pass (world, m) and π_proj projects
into the projector image with the *true* extrinsic. Sampling uses the same filtering as
Blender's Image Texture (Linear = bilinear between pixel centres, Closest = nearest, CLIP =
black outside).

Limits (measured in tests/test_transport.py and benchmarks/relight.py):
- light that bounces off the lit scene is rendered with a white pattern, so indirect
  light from the pattern is approximated by ``projector_white``'s indirect part scaled
  by the pattern at the *receiving* point;
- pixels on object silhouettes average the positions of two surfaces, so the pattern is
  sampled at a point between them.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from . import geometry as geo
from .io import read_exr, write_exr
from .spec import SceneSpec

BASES_FILE = "bases.exr"


@dataclass(frozen=True)
class Bases:
    """Per-scene light-transport bases, all (H, W, 3) float32 linear, camera image grid."""

    ambient: np.ndarray
    """Everything but the projector (world, lamps), linear radiance."""
    projector: np.ndarray
    """The projector alone, emitting white (1.0) over its whole image."""
    position: np.ndarray
    """World position of the first hit (m); zeros where nothing was hit."""

    def save(self, path) -> None:
        """Half-float colour, float32 position (half would be 0.2 mm at 0.5 m), ZIP."""
        write_exr(path, {"ambient": self.ambient, "projector": self.projector, "position": self.position},
                  half=("ambient", "projector"))

    @staticmethod
    def load(path) -> "Bases":
        layers = read_exr(path)
        return Bases(layers["ambient"][..., :3], layers["projector"][..., :3], layers["position"][..., :3])

    @staticmethod
    def from_render(layers: dict[str, np.ndarray]) -> "Bases":
        """From blender_scenes.render(data_passes=True) layers."""
        return Bases(layers["Combined_ambient"][..., :3], layers["Combined_projector"][..., :3],
                     layers["Position"][..., :3])


def projector_maps(spec: SceneSpec, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """π_proj of each pixel's world position with the true extrinsic -> (map_u, map_v).

    Both (H, W) float32 projector pixel coordinates (OpenCV convention), for cv2.remap;
    pixels behind the projector get -1e6 (sampled as black).
    """
    h, w = position.shape[:2]
    X = geo.transform_points(geo.invert_T(spec.T_world_from_proj), position.reshape(-1, 3))
    K = spec.projector.K
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]
        v = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]
    bad = ~(X[:, 2] > 1e-6)
    u[bad] = -1e6
    v[bad] = -1e6
    return u.reshape(h, w).astype(np.float32), v.reshape(h, w).astype(np.float32)


class Compositor:
    """Composites any projector emission for one scene in a few milliseconds."""

    def __init__(self, spec: SceneSpec, bases: Bases):
        self.spec = spec
        self.bases = bases
        self.map_u, self.map_v = projector_maps(spec, bases.position)
        self._interp = cv2.INTER_LINEAR if spec.projector.interpolation == "Linear" else cv2.INTER_NEAREST
        # fixed-point maps: about twice as fast to remap, 1/32 px interpolation steps
        self._m1, self._m2 = cv2.convertMaps(self.map_u, self.map_v, cv2.CV_16SC2)

    def sample(self, emission: np.ndarray, region=None) -> np.ndarray:
        """emission(π_proj(X)): the projector image sampled per camera pixel (H, W, C).

        ``region`` (x0, y0, x1, y1) restricts it to that window of the camera image.
        """
        e = np.ascontiguousarray(emission, dtype=np.float32)
        m1, m2 = self._m1, self._m2
        if region is not None:
            x0, y0, x1, y1 = region
            m1, m2 = np.ascontiguousarray(m1[y0:y1, x0:x1]), np.ascontiguousarray(m2[y0:y1, x0:x1])
        s = cv2.remap(e, m1, m2, self._interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return s if s.ndim == 3 else s[..., None]

    def composite(self, emission: np.ndarray, region=None) -> np.ndarray:
        """Linear frame (H, W, 3) float32 for a projector emission (H_p, W_p, 3|1).

        ``emission`` is what :func:`gen.pattern.projector_emission` returns; ``region``
        (x0, y0, x1, y1) composites only that window of the frame.
        """
        proj, amb = self.bases.projector, self.bases.ambient
        if region is not None:
            x0, y0, x1, y1 = region
            proj, amb = proj[y0:y1, x0:x1], amb[y0:y1, x0:x1]
        s = self.sample(emission, region)
        if s.shape[2] == 1:
            s = s * proj
        else:
            s *= proj
        s += amb
        return s


def load_compositor(scene_dir) -> Compositor:
    """A Compositor from a dataset's ``scenes/<id>/`` (spec.json + bases.exr)."""
    scene_dir = Path(scene_dir)
    spec = SceneSpec.from_json((scene_dir / "spec.json").read_text())
    return Compositor(spec, Bases.load(scene_dir / BASES_FILE))


def draw_offset(rng: np.random.Generator, dof: str, offset_range_m: float, rot_range_rad: float = 0.0) -> np.ndarray:
    """A uniform offset over ``dof``'s axes: translations in ±offset_range_m, rotations in
    ±rot_range_rad. Returns (n,) with n = 2, 3 or 6."""
    axes = geo.DOF_AXES[dof]
    lim = np.array([offset_range_m if a in "xyz" else rot_range_rad for a in axes])
    return rng.uniform(-1.0, 1.0, len(axes)) * lim


def draw_frame(compositor: Compositor, rng: np.random.Generator, offset_range_m: float, dof: str = "xy",
               rot_range_rad: float = 0.0, pipeline=None, T_cam_from_tag: np.ndarray | None = None,
               region=None):
    """An on-the-fly training frame: a new offset, composited (milliseconds).

    Returns (sRGB (H, W, 3) uint8, labels dict as :func:`gen.labels.frame_labels`).
    ``pipeline`` is a :class:`gen.camera_pipeline.CameraPipeline` (default: identity).
    ``region`` (x0, y0, x1, y1) renders only that window (pixel coordinates in the labels
    stay those of the full frame).
    """
    from .camera_pipeline import CameraPipeline, apply
    from .labels import frame_labels
    from .pattern import highlight_emission

    spec = compositor.spec
    offset = draw_offset(rng, dof, offset_range_m, rot_range_rad)
    T_b = geo.apply_offset(spec.projector.T, offset)
    emission = highlight_emission(spec, T_b, T_cam_from_tag)
    origin = (0, 0) if region is None else region[:2]
    img = apply(compositor.composite(emission, region), pipeline or CameraPipeline(), rng, origin=origin,
                frame_size=(spec.camera.width, spec.camera.height))
    return img, frame_labels(spec, T_b, T_cam_from_tag, dof=dof)
