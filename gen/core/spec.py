"""Renderer-agnostic scene description (frozen dataclasses, numpy-free fields).

A :class:`SceneSpec` saved as JSON is enough to re-render any frame. Frames and units are
as in :mod:`gen.core.geometry`: OpenCV camera frames, world z up with the table top at z = 0,
metres, radians, pixels. Matrices are stored as row-major nested tuples; the ``.T_*`` /
``.K`` properties return numpy arrays.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np

from gen.core import geometry as geo
from gen.core.serde import from_dict, from_json, to_dict, to_json

Mat4 = tuple[tuple[float, float, float, float], ...]
Vec3 = tuple[float, float, float]

#: Number of ids in each supported tag family (OpenCV's DICT_APRILTAG_36h11).
TAG_FAMILIES = {"tag36h11": 587}

IDENTITY4: Mat4 = tuple(tuple(float(v) for v in row) for row in np.eye(4))


def mat4(T: np.ndarray) -> Mat4:
    """numpy 4x4 -> nested tuple of floats."""
    return tuple(tuple(float(v) for v in row) for row in np.asarray(T, dtype=float))


def positive_fields(obj, names):
    """check() problems for each of ``names`` on ``obj`` that is not > 0: (field, why, value)."""
    return [(n, "must be positive", getattr(obj, n)) for n in names if not getattr(obj, n) > 0]


def _unit_rgb(name, rgb):
    if any(not (0.0 <= c <= 1.0) for c in rgb):
        return [(name, "each channel must lie in [0, 1]", list(rgb))]
    return []


@dataclass(frozen=True, kw_only=True)
class Intrinsics:
    """A pinhole image's size and intrinsic matrix, OpenCV conventions: the one block that
    the camera and the projector, as specs (:class:`CameraSpec`, :class:`ProjectorSpec`)
    and as configs (gen.config), all share. Defaults are the default camera's."""

    width: int = 700
    """Image width (px)."""
    height: int = 700
    """Image height (px)."""
    fx: float = 800.0
    """Focal length along x (px)."""
    fy: float = 800.0
    """Focal length along y (px)."""
    cx: float | None = None
    """Principal point x (px, OpenCV: pixel centres at integers); None: the centre, (width - 1) / 2."""
    cy: float | None = None
    """Principal point y (px); None: the centre, (height - 1) / 2."""

    exact: ClassVar[bool] = False
    """Specs are exact: their principal point is filled in at construction (a config's
    may stay None, meaning the centre of whatever size it ends up with)."""

    def __post_init__(self):
        if self.exact:
            cx, cy = self.principal_point
            object.__setattr__(self, "cx", cx)
            object.__setattr__(self, "cy", cy)

    @property
    def principal_point(self) -> tuple[float, float]:
        """(cx, cy) in px, the centre where unset."""
        return (float((self.width - 1) / 2.0 if self.cx is None else self.cx),
                float((self.height - 1) / 2.0 if self.cy is None else self.cy))

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix (px)."""
        return geo.K_matrix(self.fx, self.fy, *self.principal_point)

    def intrinsics(self) -> dict:
        """The six intrinsic fields by name, principal point filled in (for building a spec)."""
        cx, cy = self.principal_point
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": cx, "cy": cy}

    def check(self):
        return positive_fields(self, ["width", "height", "fx", "fy"])


@dataclass(frozen=True, kw_only=True)
class CameraSpec(Intrinsics):
    """The camera: :class:`Intrinsics` and its pose."""

    exact: ClassVar[bool] = True
    T_world_from_cam: Mat4 = IDENTITY4
    """Camera pose: OpenCV camera frame -> world (4x4, m)."""

    @property
    def T(self) -> np.ndarray:
        return np.array(self.T_world_from_cam)


@dataclass(frozen=True, kw_only=True)
class ProjectorSpec(Intrinsics):
    """The projector: :class:`Intrinsics`, the true extrinsic and its light's response."""

    exact: ClassVar[bool] = True
    width: int = 1024  # the default projector's size and focal length (docs: Intrinsics)
    height: int = 768
    fx: float = 1400.0
    fy: float = 1400.0
    T_proj_from_cam: Mat4 = IDENTITY4
    """True extrinsic: camera frame -> projector frame (4x4, m), as stereoCalibrate's R, T."""
    power_w: float = 33.0
    """Radiant power of the spot light at full white (W, Blender's light power)."""
    black_level: float = 0.0
    """Emitted fraction at pattern value 0 (a real projector's black is not zero), [0, 1)."""
    gamma: float = 1.0
    """Response exponent: emitted = black + (1 - black) * v**gamma, v the (blurred) pattern value."""
    blur_px: float = 0.0
    """Blur of the pattern values before the response, Gaussian sigma (projector px); 0 =
    none (see gen.core.pattern.projector_emission for why it comes first)."""
    interpolation: Literal["Linear", "Closest"] = "Linear"
    """Texture filtering of the pattern, as Blender's Image Texture node names it."""

    @property
    def T(self) -> np.ndarray:
        return np.array(self.T_proj_from_cam)

    def check(self):
        out = super().check() + positive_fields(self, ["power_w", "gamma"])
        if not 0.0 <= self.black_level < 1.0:
            out.append(("black_level", "must lie in [0, 1)", self.black_level))
        if self.blur_px < 0:
            out.append(("blur_px", "must be >= 0", self.blur_px))
        return out


SPECULAR_CLAMP = 1.5
"""The most a tag's ambient may exceed its own ink's or paper's level before it is read as a
lamp's mirror image (a multiple; gen.core.tagimage.specular_free_ambient, the default of
train.config.TrainConfig.tp_specular_clamp and of the geometric baseline). Here, with no heavy
import, so that configs can name it."""


@dataclass(frozen=True, kw_only=True)
class TagSpec:
    family: str = "tag36h11"
    """AprilTag family (OpenCV's DICT_APRILTAG_36h11)."""
    tag_id: int = 0
    """Tag id within the family."""
    size_m: float = 0.10
    """Side of the tag's outer black square (m): the corners the detector reports."""
    margin_m: float = 0.0125
    """White paper margin around the black square on each side (m)."""
    T_world_from_tag: Mat4 = mat4(geo.make_T(np.eye(3), [0.0, 0.0, 1e-4]))
    """Tag pose: tag frame (x right, y to the tag's top, z out of the paper) -> world (m)."""
    paper_albedo: float = 0.85
    """Diffuse reflectance of the white paper, [0, 1]."""
    ink_albedo: float = 0.04
    """Diffuse reflectance of the black ink, [0, 1]."""
    roughness: float = 0.6
    """Principled roughness of the paper: low is glossy, 1 is matte."""
    specular: float = 0.5
    """Principled IOR level (specular) of the paper, [0, 1]."""

    @property
    def T(self) -> np.ndarray:
        return np.array(self.T_world_from_tag)

    @property
    def paper_size_m(self) -> float:
        return self.size_m + 2 * self.margin_m

    def check(self):
        out = positive_fields(self, ["size_m"])
        if self.family not in TAG_FAMILIES:
            out.append(("family", f"unsupported; known: {', '.join(TAG_FAMILIES)}", self.family))
        elif not 0 <= self.tag_id < TAG_FAMILIES[self.family]:
            out.append(("tag_id", f"must lie in [0, {TAG_FAMILIES[self.family] - 1}] for {self.family}", self.tag_id))
        if self.margin_m < 0:
            out.append(("margin_m", "must be >= 0", self.margin_m))
        for n in ("paper_albedo", "ink_albedo", "roughness", "specular"):
            if not 0.0 <= getattr(self, n) <= 1.0:
                out.append((n, "must lie in [0, 1]", getattr(self, n)))
        return out


@dataclass(frozen=True, kw_only=True)
class TableSpec:
    size_m: tuple[float, float] = (1.6, 1.0)
    """Table top extent along world x and y (m), centred on the world origin."""
    color: Vec3 = (0.45, 0.32, 0.22)
    """Base colour, linear RGB in [0, 1]."""
    roughness: float = 0.5
    """Principled roughness, [0, 1]."""
    specular: float = 0.5
    """Principled IOR level (specular), [0, 1]."""
    texture: Literal["plain", "wood", "noise", "voronoi", "checker"] = "plain"
    """Procedural pattern modulating the base colour (checker: held out of the training
    configs, used by the pseudo-real proxy domain)."""
    texture_scale: float = 10.0
    """Texture frequency (1/m) of the procedural pattern."""
    texture_contrast: float = 0.3
    """How strongly the pattern darkens the base colour, [0, 1]."""

    def check(self):
        out = []
        if any(not s > 0 for s in self.size_m):
            out.append(("size_m", "must be positive", list(self.size_m)))
        out += _unit_rgb("color", self.color)
        for n in ("roughness", "specular", "texture_contrast"):
            if not 0.0 <= getattr(self, n) <= 1.0:
                out.append((n, "must lie in [0, 1]", getattr(self, n)))
        out += positive_fields(self, ["texture_scale"])
        return out


@dataclass(frozen=True, kw_only=True)
class LightSpec:
    kind: Literal["point", "spot", "area", "sun"] = "point"
    """Blender light type."""
    position: Vec3 = (0.0, 0.0, 2.0)
    """Light position in the world (m)."""
    target: Vec3 = (0.0, 0.0, 0.0)
    """Point the light aims at (m); used by spot, area and sun."""
    power_w: float = 100.0
    """Power (W); for a sun, irradiance (W/m^2)."""
    color: Vec3 = (1.0, 1.0, 1.0)
    """Linear RGB colour (e.g. from a colour temperature)."""
    size_m: float = 0.1
    """Radius of point/spot, side of an area light (m)."""

    def check(self):
        return _unit_rgb("color", self.color) + (
            [("power_w", "must be >= 0", self.power_w)] if self.power_w < 0 else []
        )


@dataclass(frozen=True, kw_only=True)
class WorldSpec:
    color: Vec3 = (0.8, 0.85, 1.0)
    """World background colour, linear RGB."""
    strength: float = 0.3
    """World background strength (Blender units, ~W/m^2/sr)."""

    def check(self):
        return _unit_rgb("color", self.color) + (
            [("strength", "must be >= 0", self.strength)] if self.strength < 0 else []
        )


#: Distractor shapes: Blender primitives, and everyday objects built from primitives and
#: modifiers (each fits in its size_m x size_m x height_m box, which the visibility checks use).
DISTRACTOR_SHAPES = ("cube", "cylinder", "sphere", "cone", "torus", "monkey", "cup", "rounded_box")


@dataclass(frozen=True, kw_only=True)
class DistractorSpec:
    shape: Literal["cube", "cylinder", "sphere", "cone", "torus", "monkey", "cup", "rounded_box"] = "cube"
    """Shape: a primitive (cube, cylinder, sphere, cone, torus, monkey = Suzanne) or cup (open
    cylinder, solidified), rounded_box (bevelled box)."""
    position: Vec3 = (0.2, 0.1, 0.0)
    """Centre of the base on the table (m, world)."""
    size_m: float = 0.05
    """Edge (cube) or diameter (cylinder, sphere) (m)."""
    height_m: float = 0.05
    """Height (m); a sphere's height is its diameter."""
    yaw: float = 0.0
    """Rotation about world z (rad)."""
    color: Vec3 = (0.2, 0.4, 0.7)
    """Base colour, linear RGB."""
    roughness: float = 0.5
    """Principled roughness."""

    def check(self):
        return positive_fields(self, ["size_m", "height_m"]) + _unit_rgb("color", self.color)


@dataclass(frozen=True, kw_only=True)
class RoomSpec:
    """The room around the table: a floor below it, four walls, a sky gradient above."""

    floor_z_m: float = -0.75
    """Floor height (world z, m); the table top is z = 0."""
    walls_m: tuple[float, float, float, float] = (-2.0, 2.0, -2.0, 2.0)
    """Wall planes x_min, x_max, y_min, y_max (world, m), around the table's centre."""
    wall_height_m: float = 2.8
    """Wall height above the floor (m)."""
    wall_color: Vec3 = (0.6, 0.58, 0.55)
    """Wall base colour, linear RGB in [0, 1]."""
    wall_roughness: float = 0.8
    """Wall roughness, [0, 1]."""
    floor_color: Vec3 = (0.25, 0.2, 0.15)
    """Floor base colour, linear RGB in [0, 1]."""
    floor_roughness: float = 0.6
    """Floor roughness, [0, 1]."""
    texture_scale: float = 4.0
    """Frequency (1/m) of the noise that varies the wall and floor colour."""
    texture_contrast: float = 0.3
    """How strongly that noise darkens the wall and floor colour, [0, 1]."""
    sky_color: Vec3 = (0.45, 0.55, 0.8)
    """World colour at the zenith, linear RGB; the world's own colour is the horizon's, and the
    world shades between them with elevation (so the environment is not one flat colour)."""

    def check(self):
        out = []
        x0, x1, y0, y1 = self.walls_m
        if not (x0 < -0.5 < 0.5 < x1 and y0 < -0.5 < 0.5 < y1):
            out.append(("walls_m", "must enclose the table's centre by 0.5 m", list(self.walls_m)))
        if self.floor_z_m >= 0:
            out.append(("floor_z_m", "must lie below the table top (z = 0)", self.floor_z_m))
        out += positive_fields(self, ["wall_height_m", "texture_scale"])
        for n in ("wall_color", "floor_color", "sky_color"):
            out += _unit_rgb(n, getattr(self, n))
        for n in ("wall_roughness", "floor_roughness", "texture_contrast"):
            if not 0.0 <= getattr(self, n) <= 1.0:
                out.append((n, "must lie in [0, 1]", getattr(self, n)))
        return out


@dataclass(frozen=True, kw_only=True)
class HighlightSpec:
    size_m: float = 0.10
    """Side of the projected square, in the tag plane (m)."""
    color: Vec3 = (1.0, 0.0, 0.0)
    """Pattern value of the square, projector RGB in [0, 1]."""

    def check(self):
        return positive_fields(self, ["size_m"]) + _unit_rgb("color", self.color)


@dataclass(frozen=True, kw_only=True)
class SceneSpec:
    camera: CameraSpec = field(default_factory=CameraSpec)
    """The observing camera."""
    projector: ProjectorSpec = field(default_factory=ProjectorSpec)
    """The projector, an inverse camera; its pose is given relative to the camera."""
    tag: TagSpec = field(default_factory=TagSpec)
    """The AprilTag on the table."""
    table: TableSpec = field(default_factory=TableSpec)
    """The table top."""
    world: WorldSpec = field(default_factory=WorldSpec)
    """Environment light."""
    lights: tuple[LightSpec, ...] = ()
    """Ambient lights besides the world and the projector."""
    distractors: tuple[DistractorSpec, ...] = ()
    """Objects on the table."""
    highlight: HighlightSpec = field(default_factory=HighlightSpec)
    """The projected highlight."""
    seed: int = 0
    """Cycles sampling seed for this scene."""
    room: RoomSpec | None = None
    """Walls, floor and sky around the table; None: the table stands under the world colour."""

    @property
    def T_world_from_proj(self) -> np.ndarray:
        """True projector pose (OpenCV projector frame -> world, 4x4, m)."""
        return self.camera.T @ geo.invert_T(self.projector.T)

    @property
    def T_cam_from_tag(self) -> np.ndarray:
        """Ground-truth tag pose in the camera frame (4x4, m)."""
        return geo.invert_T(self.camera.T) @ self.tag.T

    def to_json(self) -> str:
        return to_json(self)

    @staticmethod
    def from_json(text: str) -> "SceneSpec":
        return from_json(SceneSpec, text)

    def to_dict(self) -> dict:
        return to_dict(self)

    @staticmethod
    def from_dict(d: dict) -> "SceneSpec":
        return from_dict(SceneSpec, d)


#: OpenImageDenoise qualities the bases may be denoised at (gen.denoise), best first.
DENOISE_QUALITIES = ("high", "balanced", "fast")


@dataclass(frozen=True, kw_only=True)
class RenderSettings:
    samples: int = 32
    """Cycles samples per pixel."""
    denoise: bool = False
    """Run OpenImageDenoise on the combined pass."""
    device: Literal["cpu", "cuda", "optix"] = "cpu"
    """Cycles device."""
    threads: int = 0
    """CPU render threads; 0 = all cores."""
    max_bounces: int = 4
    """Cycles total path bounces."""
    light_tree: bool = True
    """Cycles' light tree (many-light sampling). Off, Cycles picks among the scene's few
    emitters by power: on the default scene with 0-2 lamps a render is about 14 % faster,
    the highlight's edge band and the unlit rest are less noisy and its lit interior more
    (docs/design.md, "Cheaper bases")."""
    bases_samples: int = 16
    """Cycles samples of a scene's transport bases render: at most this many (and at most
    ``samples``); 0 = ``samples``."""
    bases_denoise: bool = True
    """Denoise the bases' light-group passes with OpenImageDenoise (gen.denoise: guided by
    the albedo and normal passes); Position and Normal stay as rendered."""
    bases_denoise_quality: str = "balanced"
    """OpenImageDenoise quality for the bases: high, balanced or fast (DENOISE_QUALITIES)."""
    bases_denoise_prefilter: bool = True
    """Prefilter the albedo and normal guides once before denoising the groups (two more
    filter runs a scene; the lit interior's texture edges keep their detail)."""

    def bases(self) -> "RenderSettings":
        """The settings of the bases render (samples, denoising: see the two fields above)."""
        import dataclasses

        n = self.samples if self.bases_samples <= 0 else min(self.samples, self.bases_samples)
        return dataclasses.replace(self, samples=n, denoise=False)

    BASES_FIELDS = ("bases_samples", "bases_denoise", "bases_denoise_quality", "bases_denoise_prefilter", "light_tree")
    """The fields that choose how a scene's bases are rendered and denoised (benchmarks swap them)."""

    def with_bases_of(self, other: "RenderSettings") -> "RenderSettings":
        """These settings with ``other``'s way of rendering the bases (BASES_FIELDS)."""
        import dataclasses

        return dataclasses.replace(self, **{k: getattr(other, k) for k in self.BASES_FIELDS})

    @classmethod
    def throughput_bases(cls) -> dict:
        """BASES_FIELDS for throughput (configs/paper.toml's [render] lines, the demo's bases):
        4 samples, OIDN fast without prefiltered guides, no light tree. About 3x faster than
        the default bases; the edge band stays at the Cycles floor, the lit interior is about
        3x it (docs/design.md, "Cheaper bases")."""
        return {"bases_samples": 4, "bases_denoise": True, "bases_denoise_quality": "fast",
                "bases_denoise_prefilter": False, "light_tree": False}

    def check(self):
        out = positive_fields(self, ["samples"])
        if self.bases_samples < 0:
            out.append(("bases_samples", "must be >= 0 (0 = samples)", self.bases_samples))
        if self.threads < 0:
            out.append(("threads", "must be >= 0", self.threads))
        if self.max_bounces < 0:
            out.append(("max_bounces", "must be >= 0", self.max_bounces))
        if self.bases_denoise_quality not in DENOISE_QUALITIES:
            out.append(("bases_denoise_quality", f"must be one of {', '.join(DENOISE_QUALITIES)}",
                        self.bases_denoise_quality))
        return out
