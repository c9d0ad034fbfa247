"""TOML configs, validated into frozen dataclasses, and turned into a :class:`SceneSpec`.

A config describes poses the way a person sets up a rig (positions and look-at targets in
the world, metres); :func:`scene_from_config` turns it into the exact spec. Every problem
raises :class:`ProcamError` naming the dotted key.
"""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from gen.core import geometry as geo
from gen.core.errors import ProcamError
from gen.core.serde import from_dict
from gen.core.spec import (
    DISTRACTOR_SHAPES, CameraSpec, DistractorSpec, Intrinsics, HighlightSpec, LightSpec, ProjectorSpec, RenderSettings,
    SceneSpec, TableSpec, TagSpec, WorldSpec, mat4, Vec3,
)


Range = tuple[float, float]
IntRange = tuple[int, int]


@dataclass(frozen=True)
class RandomizeConfig:
    enabled: bool = True
    """Randomize scenes; false reproduces the base config for every sequence."""
    camera_distance_m: Range = (0.85, 1.15)
    """Camera distance to the tag (m)."""
    camera_elevation_deg: Range = (50.0, 70.0)
    """Camera elevation above the table plane (degrees)."""
    camera_azimuth_deg: Range = (-20.0, 20.0)
    """Camera azimuth about world z; 0 puts the camera on the -y side (degrees)."""
    camera_f_scale: Range = (0.9, 1.1)
    """Multiplier of the config's fx, fy."""
    camera_target_jitter_m: float = 0.03
    """Aim point of the camera: the tag position ± this, in x and y (m)."""
    projector_baseline_m: Range = (0.2, 0.4)
    """Projector offset from the camera along the camera's x axis (m)."""
    projector_jitter_m: float = 0.05
    """Extra projector position jitter in each world axis (m)."""
    projector_power_scale: Range = (0.7, 1.3)
    """Multiplier of the projector's power (brightness)."""
    tag_position_m: Range = (-0.15, 0.15)
    """Tag centre on the table, world x and y each (m)."""
    tag_yaw_rad: Range = (-0.6, 0.6)
    """Tag rotation about world z (rad)."""
    tag_id: IntRange = (0, 586)
    """Tag id range (inclusive)."""
    tag_size_m: Range = (0.08, 0.12)
    """Side of the tag's black square (m)."""
    tag_roughness: Range = (0.15, 1.0)
    """Paper roughness: glossy (low) to matte (1)."""
    tag_specular: Range = (0.2, 0.6)
    """Paper specular level."""
    glossy_tag_fraction: float = 0.0
    """Share of scenes whose tag is glossy (photo paper, a laminated print): its roughness and
    specular level are drawn from glossy_tag_roughness and glossy_tag_specular instead, in
    [0, 1]. The choice and the two values come from a child generator spawned after every
    other draw, so a dataset with it has the same scenes, rooms, offsets and noise as without
    it, and only the chosen tags' gloss differs; 0 (the default) draws nothing."""
    glossy_tag_roughness: Range = (0.05, 0.15)
    """Roughness of a glossy tag (Principled roughness; laminate and photo paper)."""
    glossy_tag_specular: Range = (0.5, 0.9)
    """Specular level of a glossy tag (0.5 is a 4 % Fresnel reflectance at normal incidence,
    IOR 1.5; 0.9 about 7 %)."""
    table_textures: tuple[str, ...] = ("plain", "wood", "noise", "voronoi")
    """Procedural table patterns to choose from."""
    table_albedo: Range = (0.06, 0.6)
    """Mean linear albedo of the table (dark to light)."""
    table_tint: Range = (0.75, 1.25)
    """Per-channel multiplier of the table albedo (colour cast), clipped to [0, 1]."""
    table_roughness: Range = (0.2, 0.9)
    """Table roughness."""
    table_specular: Range = (0.2, 0.7)
    """Table specular level."""
    table_texture_scale: Range = (3.0, 20.0)
    """Table texture frequency (1/m)."""
    table_texture_contrast: Range = (0.0, 0.5)
    """Table texture contrast."""
    world_strength: Range = (0.02, 0.12)
    """World background strength."""
    world_color: Range = (0.7, 1.0)
    """Each channel of the world colour."""
    n_lights: IntRange = (0, 2)
    """Number of extra lights (inclusive range)."""
    light_kinds: tuple[str, ...] = ("area", "point", "spot")
    """Light types to choose from."""
    light_power_w: Range = (1.0, 8.0)
    """Extra light power (W)."""
    light_temperature_k: Range = (2700.0, 6500.0)
    """Extra light colour temperature (K)."""
    light_level: Range = (0.6, 1.6)
    """Overall multiplier of the ambient light (world and lamps)."""
    n_distractors: IntRange = (0, 3)
    """Number of distractor objects on the table."""
    distractor_size_m: Range = (0.03, 0.08)
    """Distractor width (m)."""
    distractor_height_m: Range = (0.02, 0.12)
    """Distractor height (m)."""
    highlight_size_scale: Range = (1.0, 1.0)
    """Highlight side as a multiple of the tag size."""
    highlight_colors: tuple[Vec3, ...] = ((1.0, 0.0, 0.0),)
    """Highlight colours to choose from (projector RGB)."""
    exposure_ev: Range = (-0.5, 0.5)
    """Camera exposure compensation (stops)."""
    white_balance: Range = (0.9, 1.1)
    """Per-channel white-balance gain."""
    shot_noise: Range = (0.0, 0.002)
    """Shot-noise factor (linear, full scale 1)."""
    read_noise: Range = (0.0, 0.004)
    """Read-noise std (linear)."""
    blur_px: Range = (0.0, 0.7)
    """Optical blur sigma (px)."""
    vignetting: Range = (0.0, 0.3)
    """Vignetting strength."""
    jpeg_quality: IntRange = (75, 100)
    """JPEG quality (100 still encodes JPEG); set [0, 0] for lossless."""
    meter_target: float = 0.18
    """Auto-exposure target: each scene is metered once (gen.render.meter_scene: mean linear
    luma of the scene with the projector on) and its frames scaled to this mean before the
    exposure compensation; 0 = no metering (the rendered level)."""
    room: bool = True
    """Stand the table in a room (gen.core.spec.RoomSpec: floor, walls, sky gradient)."""
    room_wall_distance_m: Range = (1.3, 3.0)
    """Distance of each wall from the table's centre (m), drawn per wall."""
    room_table_height_m: Range = (0.7, 0.8)
    """Height of the table top above the floor (m)."""
    room_wall_albedo: Range = (0.15, 0.85)
    """Mean linear albedo of the walls."""
    room_floor_albedo: Range = (0.05, 0.5)
    """Mean linear albedo of the floor."""
    room_tint: Range = (0.8, 1.2)
    """Per-channel multiplier of the wall and floor albedo (colour cast), clipped to [0, 1]."""
    room_roughness: Range = (0.3, 1.0)
    """Wall and floor roughness."""
    room_texture_contrast: Range = (0.0, 0.5)
    """Contrast of the noise on walls and floor."""
    sky_color: Range = (0.3, 1.0)
    """Each channel of the world's zenith colour (the horizon keeps world_color)."""
    everyday_shapes: tuple[str, ...] = ("cone", "torus", "monkey", "cup", "rounded_box")
    """Everyday distractor shapes (gen.core.spec.DISTRACTOR_SHAPES) that replace a drawn primitive."""
    everyday_fraction: float = 0.5
    """Chance that a distractor is one of everyday_shapes instead of a cube, cylinder or sphere.
    The room and these shapes come from a child generator spawned after every other draw,
    so older seeds keep their scenes, offsets and noise."""
    projector_black_level: Range | None = None
    """Projector black level: emitted fraction at pattern value 0, in [0, 1).
    Unset (default): keep [projector] black_level."""
    projector_gamma: Range | None = None
    """Projector response exponent (emitted = black + (1 - black) * v**gamma), > 0; real
    projectors are about 1.8-2.4 unless linearised. Unset (default): keep [projector] gamma."""
    projector_blur_px: Range | None = None
    """Projector blur, Gaussian sigma (projector px) on the pattern values before the
    response (gen.core.pattern.projector_emission), >= 0. Unset (default): keep [projector] blur_px. The three are drawn after every other value, so leaving them
    unset keeps older seeds' scenes, offsets and noise exactly."""

    def check(self):
        out = []
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.type in ("Range", "IntRange") and v[0] > v[1]:
                out.append((f.name, "min > max", list(v)))
            elif f.type in ("Range", "IntRange") and f.name.startswith("n_") and v[0] < 0:
                out.append((f.name, "counts must be >= 0", list(v)))
        response_limits = {"projector_black_level": (lambda r: 0.0 <= r[0] and r[1] < 1.0, "must lie in [0, 1)"),
                           "projector_gamma": (lambda r: r[0] > 0, "must be positive"),
                           "projector_blur_px": (lambda r: r[0] >= 0, "must be >= 0")}
        for name, (ok, message) in response_limits.items():
            v = getattr(self, name)
            if v is not None and v[0] > v[1]:
                out.append((name, "min > max", list(v)))
            elif v is not None and not ok(v):
                out.append((name, message, list(v)))
        if self.meter_target < 0:
            out.append(("meter_target", "must be >= 0 (0 = no metering)", self.meter_target))
        bad = [x for x in self.everyday_shapes if x not in DISTRACTOR_SHAPES]
        if bad:
            out.append(("everyday_shapes", f"unknown shapes; known: {', '.join(DISTRACTOR_SHAPES)}", bad))
        if not 0.0 <= self.glossy_tag_fraction <= 1.0:
            out.append(("glossy_tag_fraction", "must lie in [0, 1]", self.glossy_tag_fraction))
        if not 0.0 <= self.everyday_fraction <= 1.0:
            out.append(("everyday_fraction", "must lie in [0, 1]", self.everyday_fraction))
        if self.room_wall_distance_m[0] <= 1.0:
            out.append(("room_wall_distance_m", "walls must stand more than 1 m from the table's centre",
                        list(self.room_wall_distance_m)))
        if not self.table_textures:
            out.append(("table_textures", "needs at least one", []))
        return out


@dataclass(frozen=True, kw_only=True)
class CameraConfig(Intrinsics):
    """The camera as a person sets it up: :class:`gen.core.spec.Intrinsics` (principal point
    None = the centre) and where it stands and looks."""

    position: Vec3 = (0.0, -0.55, 0.85)
    """Camera centre in the world (m)."""
    target: Vec3 = (0.0, 0.0, 0.0)
    """World point on the optical axis (m)."""


@dataclass(frozen=True, kw_only=True)
class ProjectorConfig(Intrinsics):
    """The projector as a person sets it up: :class:`gen.core.spec.Intrinsics`, where it
    stands and looks, and its light."""

    width: int = 1024  # the default projector's size and focal length (docs: Intrinsics)
    height: int = 768
    fx: float = 1400.0
    fy: float = 1400.0
    position: Vec3 = (0.3, -0.5, 0.8)
    """Projector centre in the world (m)."""
    target: Vec3 = (0.0, 0.0, 0.0)
    """World point on the projector's optical axis (m)."""
    power_w: float = 33.0
    """Spot light power at full white (W)."""
    black_level: float = 0.0
    """Emitted fraction at pattern value 0, [0, 1)."""
    gamma: float = 1.0
    """Response exponent (emitted = black + (1 - black) * v**gamma, v the blurred value)."""
    blur_px: float = 0.0
    """Blur sigma of the pattern values before the response (projector px)."""
    interpolation: Literal["Linear", "Closest"] = "Linear"
    """Pattern texture filtering."""


@dataclass(frozen=True, kw_only=True)
class TagConfig:
    family: str = "tag36h11"
    """AprilTag family."""
    tag_id: int = 0
    """Tag id within the family."""
    size_m: float = 0.10
    """Side of the outer black square (m)."""
    margin_m: float = 0.0125
    """White margin on each side (m)."""
    position: tuple[float, float] = (0.0, 0.0)
    """Tag centre on the table, world x, y (m)."""
    yaw: float = 0.0
    """Rotation of the tag about world z (rad); 0 puts the tag's top towards world +y."""
    paper_albedo: float = 0.85
    """Diffuse reflectance of the paper."""
    ink_albedo: float = 0.04
    """Diffuse reflectance of the ink."""
    roughness: float = 0.6
    """Paper roughness (low = glossy)."""
    specular: float = 0.5
    """Paper specular level."""


@dataclass(frozen=True)
class SequenceConfig:
    steps: int = 5
    """Frames per sequence; the last one has zero offset."""
    schedule: Literal["linear", "geometric"] = "linear"
    """How the offset shrinks: linear (o0 * (1 - k/(steps-1))) or geometric (halving), ending at 0."""
    dof: Literal["xy", "xyz", "6dof"] = "xy"
    """Which extrinsic errors are injected."""
    offset_range_m: float = 0.03
    """Initial offset: each translation axis uniform in ±this (m)."""
    rot_range_rad: float = 0.02
    """Initial offset: each rotation axis uniform in ±this (rad), for dof = 6dof."""

    def check(self):
        out = [] if self.steps >= 1 else [("steps", "must be >= 1", self.steps)]
        if self.offset_range_m < 0:
            out.append(("offset_range_m", "must be >= 0", self.offset_range_m))
        if self.rot_range_rad < 0:
            out.append(("rot_range_rad", "must be >= 0", self.rot_range_rad))
        return out

    def offsets(self, o0):
        """The sequence's offsets (steps, n) from the initial one (n,)."""
        o0 = np.asarray(o0, float)
        k = np.arange(self.steps)
        if self.steps == 1:
            f = np.zeros(1)
        elif self.schedule == "linear":
            f = 1.0 - k / (self.steps - 1)
        else:
            f = np.where(k < self.steps - 1, 0.5 ** k, 0.0)
        return f[:, None] * o0[None, :]


@dataclass(frozen=True)
class DatasetConfig:
    sequences: int = 12
    """Number of sequences (one scene each)."""
    test_fraction: float = 0.3
    """Share of sequences in the test split (the last ones by index)."""
    renderer: Literal["transport", "cycles"] = "transport"
    """transport: one Cycles render per scene, frames composited; cycles: a render per frame."""
    write_exr: bool = False
    """Also write each frame as linear EXR (frames/<id>.exr)."""
    captures: int = 1
    """Camera frames averaged into each saved frame (gen.core.camera_pipeline.capture: each
    with its own noise draw), as a rig averages the frames its camera streams. 1: one frame
    (the paper's protocol; the same draws as before this field). The closed loop's looks are
    8 (EvalConfig.captures), so a test set that measures the model as the loop reads (procam
    gap beside a capture recorded with ``procam pseudo-real --captures 8``) uses 8. Training
    on the fly draws its own frames and does not read it."""

    def check(self):
        out = [] if self.sequences >= 0 else [("sequences", "must be >= 0", self.sequences)]
        if not 0.0 <= self.test_fraction <= 1.0:
            out.append(("test_fraction", "must lie in [0, 1]", self.test_fraction))
        if self.captures < 1:
            out.append(("captures", "must be >= 1 (camera frames averaged per saved frame)", self.captures))
        return out


#: The paper lies this far above the table top (m), so the two never z-fight.
PAPER_HEIGHT_M = 1e-4


@dataclass(frozen=True)
class Config:
    seed: int = 0
    """Run seed (Cycles seed for a single frame; root of all draws in generation)."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """The camera."""
    projector: ProjectorConfig = field(default_factory=ProjectorConfig)
    """The projector."""
    tag: TagConfig = field(default_factory=TagConfig)
    """The AprilTag."""
    table: TableSpec = field(default_factory=TableSpec)
    """The table top."""
    world: WorldSpec = field(default_factory=WorldSpec)
    """Environment light."""
    lights: tuple[LightSpec, ...] = ()
    """Extra ambient lights."""
    distractors: tuple[DistractorSpec, ...] = ()
    """Objects on the table."""
    highlight: HighlightSpec = field(default_factory=HighlightSpec)
    """The projected highlight."""
    render: RenderSettings = field(default_factory=RenderSettings)
    """Cycles settings."""
    randomize: RandomizeConfig = field(default_factory=RandomizeConfig)
    """Domain-randomization ranges used by ``procam gen``."""
    sequence: SequenceConfig = field(default_factory=SequenceConfig)
    """Offset sequences used by ``procam gen``."""
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    """Dataset size and split used by ``procam gen``."""

    def check(self):
        return [] if self.seed >= 0 else [("seed", "must be >= 0", self.seed)]


def _read_toml(path: Path, field: str, seen=()) -> dict:
    if not path.is_file():
        raise ProcamError(field, "no such file", str(path))
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ProcamError(str(path), f"invalid TOML: {e}") from None
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ProcamError("extends", "expected a file name", parent)
    ppath = (path.parent / parent).resolve()
    if ppath in seen:
        raise ProcamError("extends", "cycle", str(ppath))
    return _merge(_read_toml(ppath, "extends", seen + (ppath,)), data)


def _merge(base: dict, over: dict) -> dict:
    """Deep merge of tables; lists and values in ``over`` replace those in ``base``."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML config. Raises ProcamError on any problem.

    A top-level ``extends = "other.toml"`` (relative to this file) starts from that
    config and deep-merges this one's tables over it.
    """
    path = Path(path)
    return config_from_dict(_read_toml(path, "--config", (path.resolve(),)))


def config_from_dict(data: dict) -> Config:
    return from_dict(Config, data)


def override(cfg: Config, *, width=None, height=None, samples=None, bases_samples=None) -> Config:
    """Apply the CLI's --width/--height/--samples (and a benchmark's --bases-samples).

    Changing the camera size scales fx, fy and the principal point with it, so the
    field of view stays the same. ``bases_samples``: the transport bases are rendered with
    this many samples; ``samples`` is raised to it where lower, since a base takes at most
    ``samples`` (RenderSettings.bases).
    """
    cam = cfg.camera
    if width is not None or height is not None:
        w = cam.width if width is None else int(width)
        h = cam.height if height is None else int(height)
        if w <= 0:
            raise ProcamError("--width", "must be positive", w)
        if h <= 0:
            raise ProcamError("--height", "must be positive", h)
        sx, sy = w / cam.width, h / cam.height
        cx = None if cam.cx is None else (cam.cx + 0.5) * sx - 0.5
        cy = None if cam.cy is None else (cam.cy + 0.5) * sy - 0.5
        cam = dataclasses.replace(cam, width=w, height=h, fx=cam.fx * sx, fy=cam.fy * sy, cx=cx, cy=cy)
    render = cfg.render
    if samples is not None:
        if int(samples) <= 0:
            raise ProcamError("--samples", "must be positive", samples)
        render = dataclasses.replace(render, samples=int(samples))
    if bases_samples is not None:
        if int(bases_samples) <= 0:
            raise ProcamError("--bases-samples", "must be positive", bases_samples)
        n = int(bases_samples)
        render = dataclasses.replace(render, samples=max(render.samples, n), bases_samples=n)
    return dataclasses.replace(cfg, camera=cam, render=render)


def _shared(spec_cls, cfg_obj) -> dict:
    """The fields that config ``cfg_obj`` and ``spec_cls`` share by name (copied by keyword:
    reordering either class cannot mislabel a field; a spec fills in an unset principal point)."""
    names = {f.name for f in dataclasses.fields(cfg_obj)}
    return {f.name: getattr(cfg_obj, f.name) for f in dataclasses.fields(spec_cls) if f.name in names}


def tag_pose_world(position, yaw: float) -> np.ndarray:
    """T_world_from_tag for a tag lying on the table at (x, y), turned by yaw (rad)."""
    return geo.make_T(geo.Rz(yaw), [position[0], position[1], PAPER_HEIGHT_M])


def _look_at(name, position, target):
    if np.allclose(position, target):
        raise ProcamError(f"{name}.target", "must differ from the position", list(target))
    return geo.look_at(position, target)


def scene_from_config(cfg: Config, seed: int | None = None) -> SceneSpec:
    """The exact SceneSpec that a config describes; checks that both devices see the tag."""
    c, p, t = cfg.camera, cfg.projector, cfg.tag
    T_world_from_cam = _look_at("camera", c.position, c.target)
    T_world_from_proj = _look_at("projector", p.position, p.target)
    T_proj_from_cam = geo.invert_T(T_world_from_proj) @ T_world_from_cam
    spec = SceneSpec(
        camera=CameraSpec(**_shared(CameraSpec, c), T_world_from_cam=mat4(T_world_from_cam)),
        projector=ProjectorSpec(**_shared(ProjectorSpec, p), T_proj_from_cam=mat4(T_proj_from_cam)),
        tag=TagSpec(**_shared(TagSpec, t), T_world_from_tag=mat4(tag_pose_world(t.position, t.yaw))),
        table=cfg.table, world=cfg.world, lights=cfg.lights, distractors=cfg.distractors,
        highlight=cfg.highlight, seed=cfg.seed if seed is None else seed,
    )
    # Re-validate the assembled spec through the same checks as a loaded one.
    spec = SceneSpec.from_dict(spec.to_dict())
    check_visibility(spec)
    return spec


def check_visibility(spec: SceneSpec, margin_px: float = 2.0) -> None:
    """Raise ProcamError('camera'/'projector', ...) when a device does not see the tag.

    Both must see the whole tag paper and the highlight, in front of them and inside the
    image by ``margin_px``.
    """
    half = max(spec.tag.paper_size_m, spec.highlight.size_m) / 2
    corners_world = geo.transform_points(spec.tag.T, geo.square_corners(2 * half))
    T_tag = np.asarray(spec.tag.T, float)
    n_tag, c_tag = T_tag[:3, 2], T_tag[:3, 3]
    for name, T_dev_from_world, K, w, h in (
        ("camera", geo.invert_T(spec.camera.T), spec.camera.K, spec.camera.width, spec.camera.height),
        ("projector", geo.invert_T(spec.T_world_from_proj), spec.projector.K, spec.projector.width, spec.projector.height),
    ):
        p_dev = geo.invert_T(T_dev_from_world)[:3, 3]
        # the tag's face (and the table top it lies on) must face the device: from below the
        # table or behind the tag's plane the device sees the table's underside
        if (p_dev - c_tag) @ n_tag <= MIN_ELEVATION_SIN * np.linalg.norm(p_dev - c_tag):
            raise ProcamError(f"{name}.position", "does not see the tag: it lies below the table or behind the tag's plane",
                              [round(float(v), 4) for v in p_dev])
        for k, d in enumerate(spec.distractors):
            if _segments_hit_box(p_dev, np.vstack([corners_world, c_tag]), d):
                raise ProcamError(f"{name}", f"does not see the tag: distractors[{k}] ({d.shape}) stands in between",
                                  [round(float(v), 4) for v in d.position])
        X = geo.transform_points(T_dev_from_world, corners_world)
        if np.any(X[:, 2] <= 0):
            raise ProcamError(name, "does not see the tag: it lies behind the device")
        uv = geo.project(K, X)
        bad = (uv[:, 0] < margin_px) | (uv[:, 0] > w - 1 - margin_px) | (uv[:, 1] < margin_px) | (uv[:, 1] > h - 1 - margin_px)
        if np.any(bad):
            raise ProcamError(name, f"does not see the tag: its corners fall outside the {w}x{h} image",
                              [[round(float(a), 1), round(float(b), 1)] for a, b in uv])


#: A device must look down on the tag plane by at least asin(0.05) ≈ 2.9° (grazing views
#: see nothing of the tag's code).
MIN_ELEVATION_SIN = 0.05


def _segments_hit_box(p0: np.ndarray, targets: np.ndarray, d) -> bool:
    """Whether any segment p0 -> targets[k] (world, m) crosses distractor ``d``'s bounding box.

    The box is the distractor's footprint (``size_m`` square, turned by ``yaw``) times its
    height, which contains each primitive shape: conservative for cylinders and spheres."""
    R = geo.Rz(-d.yaw)
    base = np.asarray(d.position, float)
    a = (R @ (np.asarray(p0, float) - base))
    lo = np.array([-d.size_m / 2, -d.size_m / 2, 0.0])
    hi = np.array([d.size_m / 2, d.size_m / 2, d.height_m])
    for t in targets:
        b = R @ (np.asarray(t, float) - base)
        v = b - a
        t0, t1 = 0.0, 1.0
        for k in range(3):
            if abs(v[k]) < 1e-12:
                if a[k] < lo[k] or a[k] > hi[k]:
                    break
                continue
            u0, u1 = sorted(((lo[k] - a[k]) / v[k], (hi[k] - a[k]) / v[k]))
            t0, t1 = max(t0, u0), min(t1, u1)
            if t0 > t1:
                break
        else:
            return True
    return False
