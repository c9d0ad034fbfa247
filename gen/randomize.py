"""Seeded domain randomization: config ranges -> a SceneSpec and a camera pipeline (no bpy).

Every draw comes from the ``np.random.Generator`` passed in; the same generator state gives
the same spec. A range is ``[min, max]`` (equal ends fix the value).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from gen.config import RandomizeConfig, scene_from_config
from gen.core import geometry as geo
from gen.core.camera_pipeline import CameraPipeline, kelvin_to_rgb
from gen.core.draws import uniform
from gen.core.errors import ProcamError
from gen.core.spec import DistractorSpec, LightSpec, RoomSpec, Vec3

def _i(rng, r):
    return int(rng.integers(r[0], r[1] + 1))


def sample_config(base, rng: np.random.Generator, max_tries: int = 50):
    """A randomized copy of config ``base`` (gen.config.Config), and its scene spec.

    Draws until both devices see the tag (at most ``max_tries``); returns
    (SceneSpec, CameraPipeline, factors dict for reporting).
    """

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
            exposure_ev=uniform(rng, r.exposure_ev),
            white_balance=tuple(uniform(rng, r.white_balance) for _ in range(3)),
            vignetting=uniform(rng, r.vignetting), blur_px=uniform(rng, r.blur_px),
            shot_noise=uniform(rng, r.shot_noise), read_noise=uniform(rng, r.read_noise),
            jpeg_quality=_i(rng, r.jpeg_quality),
        )
        # drawn last, and only when set: unset ranges draw nothing, so older seeds keep
        # their scenes, offsets and noise
        response = {}
        for k in ("black_level", "gamma", "blur_px"):
            rng_k = getattr(r, f"projector_{k}")
            if rng_k is not None:
                response[k] = uniform(rng, rng_k)
        if response:
            spec = dataclasses.replace(spec, projector=dataclasses.replace(spec.projector, **response))
        spec = _furnish(spec, r, rng)
        spec = _gloss(spec, r, rng)
        p = spec.projector
        factors = dict(factors, tag_roughness=spec.tag.roughness, projector_black_level=p.black_level,
                       projector_gamma=p.gamma, projector_blur_px=p.blur_px)
        return spec, pipe, factors
    raise ProcamError("randomize", f"no visible scene in {max_tries} draws: {last}")


def _draw(base, r: RandomizeConfig, rng):
    tag_xy = (uniform(rng, r.tag_position_m), uniform(rng, r.tag_position_m))
    tag_size = uniform(rng, r.tag_size_m)
    tag = dataclasses.replace(base.tag, position=tag_xy, yaw=uniform(rng, r.tag_yaw_rad), tag_id=_i(rng, r.tag_id),
                              size_m=tag_size, margin_m=tag_size / 8.0, roughness=uniform(rng, r.tag_roughness),
                              specular=uniform(rng, r.tag_specular))
    dist, elev, azim = uniform(rng, r.camera_distance_m), math.radians(uniform(rng, r.camera_elevation_deg)), math.radians(uniform(rng, r.camera_azimuth_deg))
    target = np.array([tag_xy[0] + rng.uniform(-1, 1) * r.camera_target_jitter_m,
                       tag_xy[1] + rng.uniform(-1, 1) * r.camera_target_jitter_m, 0.0])
    cam_pos = np.array([tag_xy[0] + dist * math.cos(elev) * math.sin(azim),
                        tag_xy[1] - dist * math.cos(elev) * math.cos(azim), dist * math.sin(elev)])
    fs = uniform(rng, r.camera_f_scale)
    camera = dataclasses.replace(base.camera, position=tuple(cam_pos), target=tuple(target),
                                 fx=base.camera.fx * fs, fy=base.camera.fy * fs)
    cam_x = geo.look_at(cam_pos, target)[:3, 0]
    baseline = uniform(rng, r.projector_baseline_m)
    proj_pos = cam_pos + baseline * cam_x + rng.uniform(-1, 1, 3) * r.projector_jitter_m
    proj_target = np.array([tag_xy[0], tag_xy[1], 0.0]) + np.r_[rng.uniform(-1, 1, 2) * 0.03, 0.0]
    power_scale = uniform(rng, r.projector_power_scale)
    projector = dataclasses.replace(base.projector, position=tuple(proj_pos), target=tuple(proj_target),
                                    power_w=base.projector.power_w * power_scale)
    texture = r.table_textures[int(rng.integers(len(r.table_textures)))]
    albedo = uniform(rng, r.table_albedo)
    table = dataclasses.replace(base.table, color=tuple(min(1.0, albedo * uniform(rng, r.table_tint)) for _ in range(3)),
                                roughness=uniform(rng, r.table_roughness), specular=uniform(rng, r.table_specular),
                                texture=texture, texture_scale=uniform(rng, r.table_texture_scale),
                                texture_contrast=uniform(rng, r.table_texture_contrast))
    level = uniform(rng, r.light_level)
    world = dataclasses.replace(base.world, strength=uniform(rng, r.world_strength) * level,
                                color=tuple(uniform(rng, r.world_color) for _ in range(3)))
    lights = []
    for _ in range(_i(rng, r.n_lights)):
        kind = r.light_kinds[int(rng.integers(len(r.light_kinds)))]
        a = rng.uniform(0, 2 * math.pi)
        pos = (1.0 * math.cos(a), 1.0 * math.sin(a), rng.uniform(1.0, 1.8))
        lights.append(LightSpec(kind=kind, position=pos, target=(tag_xy[0], tag_xy[1], 0.0),
                                power_w=uniform(rng, r.light_power_w) * level,
                                color=kelvin_to_rgb(uniform(rng, r.light_temperature_k)), size_m=rng.uniform(0.05, 0.5)))
    distractors = []
    for _ in range(_i(rng, r.n_distractors)):
        # on the table, outside a disc around the tag so the tag stays unoccluded
        a, rad = rng.uniform(0, 2 * math.pi), rng.uniform(0.15, 0.4)
        distractors.append(DistractorSpec(
            shape=("cube", "cylinder", "sphere")[int(rng.integers(3))],
            position=(tag_xy[0] + rad * math.cos(a), tag_xy[1] + rad * math.sin(a), 0.0),
            size_m=uniform(rng, r.distractor_size_m), height_m=uniform(rng, r.distractor_height_m),
            yaw=rng.uniform(0, math.pi), color=tuple(rng.uniform(0.05, 0.8, 3).tolist()),
            roughness=rng.uniform(0.2, 0.9)))
    color = r.highlight_colors[int(rng.integers(len(r.highlight_colors)))]
    highlight = dataclasses.replace(base.highlight, size_m=tag_size * uniform(rng, r.highlight_size_scale), color=tuple(color))
    cfg = dataclasses.replace(base, camera=camera, projector=projector, tag=tag, table=table, world=world,
                              lights=tuple(lights), distractors=tuple(distractors), highlight=highlight)
    factors = dict(light_level=level, table_texture=texture, tag_roughness=tag.roughness, tag_size_m=tag_size,
                   camera_distance_m=dist, projector_baseline_m=baseline, n_distractors=len(distractors),
                   n_lights=len(lights), projector_power_scale=power_scale)
    return cfg, factors


def _gloss(spec, r: RandomizeConfig, rng: np.random.Generator):
    """``spec`` with a glossy tag for a ``r.glossy_tag_fraction`` share of scenes, drawn from a
    child of ``rng`` spawned after :func:`_furnish`'s (``rng`` itself draws nothing more)."""
    if r.glossy_tag_fraction <= 0:
        return spec
    child = rng.spawn(1)[0]
    if child.random() >= r.glossy_tag_fraction:
        return spec
    return dataclasses.replace(spec, tag=dataclasses.replace(
        spec.tag, roughness=uniform(child, r.glossy_tag_roughness), specular=uniform(child, r.glossy_tag_specular)))


def _furnish(spec, r: RandomizeConfig, rng: np.random.Generator):
    """The room and the everyday distractor shapes, drawn from a child of ``rng`` (spawned,
    so ``rng`` itself draws nothing more and older seeds keep every later draw)."""
    if not r.room and not (r.everyday_fraction > 0 and r.everyday_shapes and spec.distractors):
        return spec
    child = rng.spawn(1)[0]
    room = None
    if r.room:
        tint = lambda a: tuple(min(1.0, a * uniform(child, r.room_tint)) for _ in range(3))  # noqa: E731
        x0, x1, y0, y1 = (uniform(child, r.room_wall_distance_m) for _ in range(4))
        half = [s / 2 for s in spec.table.size_m]  # the walls stand beyond the table's edges
        room = RoomSpec(floor_z_m=-uniform(child, r.room_table_height_m),
                        walls_m=(-max(x0, half[0] + 0.3), max(x1, half[0] + 0.3), -max(y0, half[1] + 0.3), max(y1, half[1] + 0.3)),
                        wall_color=tint(uniform(child, r.room_wall_albedo)), wall_roughness=uniform(child, r.room_roughness),
                        floor_color=tint(uniform(child, r.room_floor_albedo)), floor_roughness=uniform(child, r.room_roughness),
                        texture_scale=uniform(child, (2.0, 10.0)), texture_contrast=uniform(child, r.room_texture_contrast),
                        sky_color=tuple(uniform(child, r.sky_color) for _ in range(3)))
    distractors = []
    for d in spec.distractors:
        if r.everyday_shapes and child.random() < r.everyday_fraction:
            d = dataclasses.replace(d, shape=r.everyday_shapes[int(child.integers(len(r.everyday_shapes)))])
        distractors.append(d)
    return dataclasses.replace(spec, room=room, distractors=tuple(distractors))
