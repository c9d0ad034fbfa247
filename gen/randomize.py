"""Seeded domain randomization: config ranges -> a SceneSpec and a camera pipeline (no bpy).

Every draw comes from the ``np.random.Generator`` passed in; the same generator state gives
the same spec. A range is ``[min, max]`` (equal ends fix the value).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from . import geometry as geo
from .camera_pipeline import CameraPipeline
from .errors import ProcamError
from .spec import DistractorSpec, LightSpec, RoomSpec, Vec3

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
    """Stand the table in a room (gen.spec.RoomSpec: floor, walls, sky gradient)."""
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
    """Everyday distractor shapes (gen.spec.DISTRACTOR_SHAPES) that replace a drawn primitive."""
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
    response (gen.pattern.projector_emission), >= 0. Unset (default): keep [projector] blur_px. The three are drawn after every other value, so leaving them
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
        from .spec import DISTRACTOR_SHAPES

        bad = [x for x in self.everyday_shapes if x not in DISTRACTOR_SHAPES]
        if bad:
            out.append(("everyday_shapes", f"unknown shapes; known: {', '.join(DISTRACTOR_SHAPES)}", bad))
        if not 0.0 <= self.everyday_fraction <= 1.0:
            out.append(("everyday_fraction", "must lie in [0, 1]", self.everyday_fraction))
        if self.room_wall_distance_m[0] <= 1.0:
            out.append(("room_wall_distance_m", "walls must stand more than 1 m from the table's centre",
                        list(self.room_wall_distance_m)))
        if not self.table_textures:
            out.append(("table_textures", "needs at least one", []))
        return out


def kelvin_to_rgb(t: float) -> Vec3:
    """Approximate linear RGB of a black body at ``t`` kelvin, max channel 1."""
    t = t / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0, 1)
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    return tuple(float(v) for v in lin / lin.max())


def _u(rng, r):
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _i(rng, r):
    return int(rng.integers(r[0], r[1] + 1))


def sample_config(base, rng: np.random.Generator, max_tries: int = 50):
    """A randomized copy of config ``base`` (gen.config.Config), and its scene spec.

    Draws until both devices see the tag (at most ``max_tries``); returns
    (SceneSpec, CameraPipeline, factors dict for reporting).
    """
    from .config import scene_from_config

    r: RandomizeConfig = base.randomize
    if not r.enabled:
        return scene_from_config(base), CameraPipeline(), {}
    last = None
    for _ in range(max_tries):
        cfg, factors = _draw(base, r, rng)
        try:
            spec = scene_from_config(cfg, seed=int(rng.integers(0, 2**31 - 1)))
        except ProcamError as e:
            last = e
            continue
        pipe = CameraPipeline(
            exposure_ev=_u(rng, r.exposure_ev),
            white_balance=tuple(_u(rng, r.white_balance) for _ in range(3)),
            vignetting=_u(rng, r.vignetting), blur_px=_u(rng, r.blur_px),
            shot_noise=_u(rng, r.shot_noise), read_noise=_u(rng, r.read_noise),
            jpeg_quality=_i(rng, r.jpeg_quality),
        )
        # drawn last, and only when set: unset ranges draw nothing, so older seeds keep
        # their scenes, offsets and noise
        response = {}
        for k in ("black_level", "gamma", "blur_px"):
            rng_k = getattr(r, f"projector_{k}")
            if rng_k is not None:
                response[k] = _u(rng, rng_k)
        if response:
            spec = dataclasses.replace(spec, projector=dataclasses.replace(spec.projector, **response))
        spec = _furnish(spec, r, rng)
        p = spec.projector
        factors = dict(factors, projector_black_level=p.black_level, projector_gamma=p.gamma, projector_blur_px=p.blur_px)
        return spec, pipe, factors
    raise ProcamError("randomize", f"no visible scene in {max_tries} draws: {last}")


def _draw(base, r: RandomizeConfig, rng):
    tag_xy = (_u(rng, r.tag_position_m), _u(rng, r.tag_position_m))
    tag_size = _u(rng, r.tag_size_m)
    tag = dataclasses.replace(base.tag, position=tag_xy, yaw=_u(rng, r.tag_yaw_rad), tag_id=_i(rng, r.tag_id),
                              size_m=tag_size, margin_m=tag_size / 8.0, roughness=_u(rng, r.tag_roughness),
                              specular=_u(rng, r.tag_specular))
    dist, elev, azim = _u(rng, r.camera_distance_m), math.radians(_u(rng, r.camera_elevation_deg)), math.radians(_u(rng, r.camera_azimuth_deg))
    target = np.array([tag_xy[0] + rng.uniform(-1, 1) * r.camera_target_jitter_m,
                       tag_xy[1] + rng.uniform(-1, 1) * r.camera_target_jitter_m, 0.0])
    cam_pos = np.array([tag_xy[0] + dist * math.cos(elev) * math.sin(azim),
                        tag_xy[1] - dist * math.cos(elev) * math.cos(azim), dist * math.sin(elev)])
    fs = _u(rng, r.camera_f_scale)
    camera = dataclasses.replace(base.camera, position=tuple(cam_pos), target=tuple(target),
                                 fx=base.camera.fx * fs, fy=base.camera.fy * fs)
    cam_x = geo.look_at(cam_pos, target)[:3, 0]
    baseline = _u(rng, r.projector_baseline_m)
    proj_pos = cam_pos + baseline * cam_x + rng.uniform(-1, 1, 3) * r.projector_jitter_m
    proj_target = np.array([tag_xy[0], tag_xy[1], 0.0]) + np.r_[rng.uniform(-1, 1, 2) * 0.03, 0.0]
    power_scale = _u(rng, r.projector_power_scale)
    projector = dataclasses.replace(base.projector, position=tuple(proj_pos), target=tuple(proj_target),
                                    power_w=base.projector.power_w * power_scale)
    texture = r.table_textures[int(rng.integers(len(r.table_textures)))]
    albedo = _u(rng, r.table_albedo)
    table = dataclasses.replace(base.table, color=tuple(min(1.0, albedo * _u(rng, r.table_tint)) for _ in range(3)),
                                roughness=_u(rng, r.table_roughness), specular=_u(rng, r.table_specular),
                                texture=texture, texture_scale=_u(rng, r.table_texture_scale),
                                texture_contrast=_u(rng, r.table_texture_contrast))
    level = _u(rng, r.light_level)
    world = dataclasses.replace(base.world, strength=_u(rng, r.world_strength) * level,
                                color=tuple(_u(rng, r.world_color) for _ in range(3)))
    lights = []
    for _ in range(_i(rng, r.n_lights)):
        kind = r.light_kinds[int(rng.integers(len(r.light_kinds)))]
        a = rng.uniform(0, 2 * math.pi)
        pos = (1.0 * math.cos(a), 1.0 * math.sin(a), rng.uniform(1.0, 1.8))
        lights.append(LightSpec(kind=kind, position=pos, target=(tag_xy[0], tag_xy[1], 0.0),
                                power_w=_u(rng, r.light_power_w) * level,
                                color=kelvin_to_rgb(_u(rng, r.light_temperature_k)), size_m=rng.uniform(0.05, 0.5)))
    distractors = []
    for _ in range(_i(rng, r.n_distractors)):
        # on the table, outside a disc around the tag so the tag stays unoccluded
        a, rad = rng.uniform(0, 2 * math.pi), rng.uniform(0.15, 0.4)
        distractors.append(DistractorSpec(
            shape=("cube", "cylinder", "sphere")[int(rng.integers(3))],
            position=(tag_xy[0] + rad * math.cos(a), tag_xy[1] + rad * math.sin(a), 0.0),
            size_m=_u(rng, r.distractor_size_m), height_m=_u(rng, r.distractor_height_m),
            yaw=rng.uniform(0, math.pi), color=tuple(rng.uniform(0.05, 0.8, 3).tolist()),
            roughness=rng.uniform(0.2, 0.9)))
    color = r.highlight_colors[int(rng.integers(len(r.highlight_colors)))]
    highlight = dataclasses.replace(base.highlight, size_m=tag_size * _u(rng, r.highlight_size_scale), color=tuple(color))
    cfg = dataclasses.replace(base, camera=camera, projector=projector, tag=tag, table=table, world=world,
                              lights=tuple(lights), distractors=tuple(distractors), highlight=highlight)
    factors = dict(light_level=level, table_texture=texture, tag_roughness=tag.roughness, tag_size_m=tag_size,
                   camera_distance_m=dist, projector_baseline_m=baseline, n_distractors=len(distractors),
                   n_lights=len(lights), projector_power_scale=power_scale)
    return cfg, factors


def _furnish(spec, r: RandomizeConfig, rng: np.random.Generator):
    """The room and the everyday distractor shapes, drawn from a child of ``rng`` (spawned,
    so ``rng`` itself draws nothing more and older seeds keep every later draw)."""
    if not r.room and not (r.everyday_fraction > 0 and r.everyday_shapes and spec.distractors):
        return spec
    child = rng.spawn(1)[0]
    room = None
    if r.room:
        tint = lambda a: tuple(min(1.0, a * _u(child, r.room_tint)) for _ in range(3))  # noqa: E731
        x0, x1, y0, y1 = (_u(child, r.room_wall_distance_m) for _ in range(4))
        half = [s / 2 for s in spec.table.size_m]  # the walls stand beyond the table's edges
        room = RoomSpec(floor_z_m=-_u(child, r.room_table_height_m),
                        walls_m=(-max(x0, half[0] + 0.3), max(x1, half[0] + 0.3), -max(y0, half[1] + 0.3), max(y1, half[1] + 0.3)),
                        wall_color=tint(_u(child, r.room_wall_albedo)), wall_roughness=_u(child, r.room_roughness),
                        floor_color=tint(_u(child, r.room_floor_albedo)), floor_roughness=_u(child, r.room_roughness),
                        texture_scale=_u(child, (2.0, 10.0)), texture_contrast=_u(child, r.room_texture_contrast),
                        sky_color=tuple(_u(child, r.sky_color) for _ in range(3)))
    distractors = []
    for d in spec.distractors:
        if r.everyday_shapes and child.random() < r.everyday_fraction:
            d = dataclasses.replace(d, shape=r.everyday_shapes[int(child.integers(len(r.everyday_shapes)))])
        distractors.append(d)
    return dataclasses.replace(spec, room=room, distractors=tuple(distractors))
