"""Build a SceneSpec in Blender and render it with Cycles (headless).

Conventions (gen.core.geometry): the spec uses OpenCV camera frames; Blender's cameras and
lights look down their local -Z with +Y up. The single conversion is
``matrix_world = T_world_from_cv @ T_BLENDER_FROM_CV``.
"""
from __future__ import annotations

import contextlib
import math
import os
import sys
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from gen.core import geometry as geo
from gen.core.spec import RenderSettings, SceneSpec
from gen.core.tagimage import tag_texture

#: Light groups: the projector, the world, and one per lamp (``lamp_<i>``, spec.lights order),
#: so the ambient light is their sum and each can be re-weighted at composite time
#: (gen.core.transport.Bases, docs/design.md#render-once-relight-many).
PROJECTOR, WORLD = "projector", "world"


def lamp_group(i: int) -> str:
    """Light-group name of ``spec.lights[i]``."""
    return f"lamp_{i}"


def light_groups(spec: SceneSpec) -> list[str]:
    """Every light group of a scene: projector, world, lamp_0..lamp_{n-1}."""
    return [PROJECTOR, WORLD] + [lamp_group(i) for i in range(len(spec.lights))]


def _matrix(T: np.ndarray) -> Matrix:
    return Matrix([list(map(float, row)) for row in np.asarray(T)])


def blender_camera_params(K: np.ndarray, width: int, height: int, sensor_mm: float = 36.0) -> dict:
    """Blender camera settings reproducing pinhole ``K`` on a width x height image.

    Returns lens (mm), sensor size (mm), sensor fit, shift_x/shift_y and the pixel
    aspect. Blender's pixel (i, j) covers [i, i + 1]; OpenCV's pixel centre i is Blender's
    i + 0.5, so cx maps to cx + 0.5.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ycor = fx / fy  # pixel_aspect_y / pixel_aspect_x
    asp_x, asp_y = (1.0, ycor) if ycor >= 1 else (1.0 / ycor, 1.0)
    horizontal = asp_x * width >= asp_y * height
    viewfac = width if horizontal else ycor * height
    return dict(
        sensor_fit="HORIZONTAL" if horizontal else "VERTICAL",
        sensor_width=sensor_mm, sensor_height=sensor_mm,
        lens=fx * sensor_mm / viewfac,
        shift_x=(width / 2.0 - (cx + 0.5)) / viewfac,
        shift_y=((cy + 0.5) - height / 2.0) * ycor / viewfac,
        pixel_aspect_x=asp_x, pixel_aspect_y=asp_y,
    )


def _reset():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    for coll in (bpy.data.images, bpy.data.materials, bpy.data.meshes, bpy.data.lights, bpy.data.cameras):
        for block in list(coll):
            coll.remove(block)


def _image(name: str, rgb: np.ndarray, colorspace: str = "Non-Color"):
    """A float Blender image from an (H, W, 3|1) array whose row 0 is the top."""
    rgb = np.asarray(rgb, np.float32)
    if rgb.ndim == 2:
        rgb = rgb[..., None]
    if rgb.shape[2] == 1:
        rgb = np.repeat(rgb, 3, axis=2)
    h, w = rgb.shape[:2]
    img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    img.colorspace_settings.name = colorspace
    rgba = np.concatenate([rgb, np.ones((h, w, 1), np.float32)], axis=2)[::-1]  # Blender: bottom row first
    img.pixels.foreach_set(np.ascontiguousarray(rgba).ravel())
    img.update()
    img.pack()
    return img


def _principled(name, color, roughness, specular):
    mat = bpy.data.materials.new(name)
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Specular IOR Level"].default_value = specular
    return mat, bsdf


def _plane(name, sx, sy, uv_scale=(1.0, 1.0)):
    """A plane of sx x sy metres centred on its origin, UVs [0,1] scaled about the centre."""
    mesh = bpy.data.meshes.new(name)
    hx, hy = sx / 2, sy / 2
    verts = [(-hx, -hy, 0), (hx, -hy, 0), (hx, hy, 0), (-hx, hy, 0)]
    mesh.from_pydata(verts, [], [(0, 1, 2, 3)])
    uv = mesh.uv_layers.new(name="UVMap")
    ux, uy = uv_scale
    for loop, (u, v) in zip(uv.data, [(0, 0), (1, 0), (1, 1), (0, 1)]):
        loop.uv = (0.5 + (u - 0.5) * ux, 0.5 + (v - 0.5) * uy)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _table(spec: SceneSpec):
    t = spec.table
    obj = _plane("table", *t.size_m)
    mat, bsdf = _principled("table", t.color, t.roughness, t.specular)
    if t.texture != "plain":
        nt = mat.node_tree
        coord = nt.nodes.new("ShaderNodeTexCoord")
        if t.texture == "wood":
            tex = nt.nodes.new("ShaderNodeTexWave")
            tex.wave_type = "RINGS"
            tex.inputs["Distortion"].default_value = 4.0
            tex.inputs["Detail"].default_value = 3.0
            out = tex.outputs["Fac"]
        elif t.texture == "noise":
            tex = nt.nodes.new("ShaderNodeTexNoise")
            tex.inputs["Detail"].default_value = 6.0
            out = tex.outputs["Fac"]
        elif t.texture == "checker":
            tex = nt.nodes.new("ShaderNodeTexChecker")
            tex.inputs["Color1"].default_value = (1.0, 1.0, 1.0, 1.0)
            tex.inputs["Color2"].default_value = (0.0, 0.0, 0.0, 1.0)
            out = tex.outputs["Fac"]
        else:
            tex = nt.nodes.new("ShaderNodeTexVoronoi")
            out = tex.outputs["Distance"]
        tex.inputs["Scale"].default_value = t.texture_scale
        nt.links.new(coord.outputs["Object"], tex.inputs["Vector"])
        mix = nt.nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        mix.blend_type = "MULTIPLY"
        mix.inputs["Factor"].default_value = t.texture_contrast
        mix.inputs["A"].default_value = (*t.color, 1.0)
        nt.links.new(out, mix.inputs["B"])
        nt.links.new(mix.outputs["Result"], bsdf.inputs["Base Color"])
    obj.data.materials.append(mat)
    return obj


def _tag(spec: SceneSpec):
    tag = spec.tag
    tex, tex_side = tag_texture(tag)
    paper = tag.paper_size_m
    obj = _plane("tag", paper, paper, uv_scale=(paper / tex_side, paper / tex_side))
    obj.matrix_world = _matrix(tag.T)
    mat, bsdf = _principled("paper", (tag.paper_albedo,) * 3, tag.roughness, tag.specular)
    nt = mat.node_tree
    img_node = nt.nodes.new("ShaderNodeTexImage")
    img_node.image = _image("tag_texture", tex)
    img_node.interpolation = "Closest"
    img_node.extension = "EXTEND"
    mix = nt.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    mix.inputs["A"].default_value = (tag.ink_albedo,) * 3 + (1.0,)
    mix.inputs["B"].default_value = (tag.paper_albedo,) * 3 + (1.0,)
    nt.links.new(img_node.outputs["Color"], mix.inputs["Factor"])
    nt.links.new(mix.outputs["Result"], bsdf.inputs["Base Color"])
    obj.data.materials.append(mat)
    return obj


def _everyday(d) -> "bpy.types.Object":
    """An everyday shape fitted into the distractor's size_m x size_m x height_m box (base
    at z = 0, centred on x, y = 0); modifiers are applied to the mesh."""
    s, h = d.size_m, d.height_m
    if d.shape == "cone":
        bpy.ops.mesh.primitive_cone_add(radius1=s / 2, radius2=s / 10, depth=h, vertices=48)
    elif d.shape == "torus":
        bpy.ops.mesh.primitive_torus_add(major_radius=0.35 * s, minor_radius=0.15 * s, major_segments=48, minor_segments=16)
    elif d.shape == "monkey":
        bpy.ops.mesh.primitive_monkey_add(size=1.0)  # Suzanne, upright, facing -y
    elif d.shape == "cup":
        bpy.ops.mesh.primitive_cylinder_add(radius=s / 2, depth=h, vertices=48, end_fill_type="NOTHING")
        mod = bpy.context.active_object.modifiers.new("wall", "SOLIDIFY")
        mod.thickness = 0.1 * s
        mod.offset = -1.0
    else:  # rounded_box
        bpy.ops.mesh.primitive_cube_add(size=1.0)
        bpy.context.active_object.data.transform(Matrix.Diagonal((s, s, h, 1.0)))
        mod = bpy.context.active_object.modifiers.new("round", "BEVEL")
        mod.width = 0.2 * min(s, h)
        mod.segments = 4
    obj = bpy.context.active_object
    for mod in list(obj.modifiers):
        bpy.ops.object.modifier_apply(modifier=mod.name)
    if d.shape == "monkey":
        smooth = obj.modifiers.new("smooth", "SUBSURF")
        smooth.levels = smooth.render_levels = 1
        bpy.ops.object.modifier_apply(modifier=smooth.name)
    co = np.array([v.co[:] for v in obj.data.vertices])
    lo, hi = co.min(axis=0), co.max(axis=0)
    ext = np.maximum(hi - lo, 1e-9)
    k = np.array([s, s, h]) / ext
    if d.shape in ("monkey", "torus"):  # keep the shape, fit it in the box
        k[:] = k.min()
    c = (lo + hi) / 2
    obj.data.transform(Matrix.Diagonal((*k, 1.0)) @ Matrix.Translation((-c[0], -c[1], -lo[2])))
    for p in obj.data.polygons:
        p.use_smooth = d.shape in ("monkey", "torus", "cup", "cone")
    return obj


def _distractors(spec: SceneSpec):
    for i, d in enumerate(spec.distractors):
        r = d.size_m / 2
        z = 0.0
        if d.shape == "cube":
            bpy.ops.mesh.primitive_cube_add(size=1.0)
            obj = bpy.context.active_object
            obj.scale = (d.size_m, d.size_m, d.height_m)
            z = d.height_m / 2
        elif d.shape == "cylinder":
            bpy.ops.mesh.primitive_cylinder_add(radius=r, depth=d.height_m, vertices=48)
            obj = bpy.context.active_object
            z = d.height_m / 2
        elif d.shape == "sphere":
            bpy.ops.mesh.primitive_uv_sphere_add(radius=r, segments=48, ring_count=24)
            obj = bpy.context.active_object
            z = r
        else:
            obj = _everyday(d)
        obj.location = (d.position[0], d.position[1], d.position[2] + z)
        obj.rotation_euler = (0.0, 0.0, d.yaw)
        obj.name = f"distractor_{i}"
        mat, _ = _principled(f"distractor_{i}", d.color, d.roughness, 0.5)
        obj.data.materials.append(mat)


def _noisy_material(name, color, roughness, scale, contrast):
    """Principled material whose base colour a 3-D noise darkens by up to ``contrast``."""
    mat, bsdf = _principled(name, color, roughness, 0.3)
    nt = mat.node_tree
    coord = nt.nodes.new("ShaderNodeTexCoord")
    tex = nt.nodes.new("ShaderNodeTexNoise")
    tex.inputs["Scale"].default_value = scale
    tex.inputs["Detail"].default_value = 4.0
    nt.links.new(coord.outputs["Object"], tex.inputs["Vector"])
    mix = nt.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    mix.blend_type = "MULTIPLY"
    mix.inputs["Factor"].default_value = contrast
    mix.inputs["A"].default_value = (*color, 1.0)
    nt.links.new(tex.outputs["Fac"], mix.inputs["B"])
    nt.links.new(mix.outputs["Result"], bsdf.inputs["Base Color"])
    return mat


def _camera_only(obj):
    """Seen by camera rays only: indirect, glossy and shadow rays pass through it (the room is
    a backdrop: the table's light stays the world's and the lamps', and a render costs about
    what it did without the room; with full visibility, 3.3x at 256 px, 16 samples)."""
    obj.visible_diffuse = obj.visible_glossy = obj.visible_transmission = False
    obj.visible_volume_scatter = obj.visible_shadow = False


def _room(spec: SceneSpec):
    """Floor, four walls and the table's edge as a thin slab, all camera-only (:func:`_camera_only`)."""
    room = spec.room
    if room is None:
        return
    x0, x1, y0, y1 = room.walls_m
    z0, hgt = room.floor_z_m, room.wall_height_m
    floor = _plane("floor", x1 - x0, y1 - y0)
    floor.location = ((x0 + x1) / 2, (y0 + y1) / 2, z0)
    floor.data.materials.append(_noisy_material("floor", room.floor_color, room.floor_roughness,
                                                room.texture_scale, room.texture_contrast))
    _camera_only(floor)
    wall_mat = _noisy_material("walls", room.wall_color, room.wall_roughness, room.texture_scale, room.texture_contrast)
    for name, (cx, cy), width, yaw in (("wall_xmin", (x0, (y0 + y1) / 2), y1 - y0, math.pi / 2),
                                       ("wall_xmax", (x1, (y0 + y1) / 2), y1 - y0, -math.pi / 2),
                                       ("wall_ymin", ((x0 + x1) / 2, y0), x1 - x0, 0.0),
                                       ("wall_ymax", ((x0 + x1) / 2, y1), x1 - x0, math.pi)):
        w = _plane(name, width, hgt)
        w.rotation_euler = (math.pi / 2, 0.0, yaw)  # upright: the plane's local y becomes world z
        w.location = (cx, cy, z0 + hgt / 2)
        w.data.materials.append(wall_mat)
        _camera_only(w)
    # the table top's thickness, so its edge is not paper-thin against the floor
    sx, sy = spec.table.size_m
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    slab = bpy.context.active_object
    slab.name = "table_edge"
    slab.data.transform(Matrix.Diagonal((sx, sy, 0.03, 1.0)))
    slab.location = (0.0, 0.0, -0.015 - 1e-4)
    mat, _ = _principled("table_edge", spec.table.color, spec.table.roughness, spec.table.specular)
    slab.data.materials.append(mat)
    _camera_only(slab)


def _camera(spec: SceneSpec):
    c = spec.camera
    cam = bpy.data.cameras.new("camera")
    p = blender_camera_params(c.K, c.width, c.height)
    cam.sensor_fit = p["sensor_fit"]
    cam.sensor_width, cam.sensor_height = p["sensor_width"], p["sensor_height"]
    cam.lens = p["lens"]
    cam.shift_x, cam.shift_y = p["shift_x"], p["shift_y"]
    cam.clip_start, cam.clip_end = 0.01, 100.0
    obj = bpy.data.objects.new("camera", cam)
    bpy.context.scene.collection.objects.link(obj)
    obj.matrix_world = _matrix(c.T @ geo.T_BLENDER_FROM_CV)
    scene = bpy.context.scene
    scene.camera = obj
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = c.width, c.height, 100
    r.pixel_aspect_x, r.pixel_aspect_y = p["pixel_aspect_x"], p["pixel_aspect_y"]
    return obj


def _projector(spec: SceneSpec, emission: np.ndarray):
    """Spot light of radius 0 whose node tree is the pinhole K_proj over the pattern."""
    p = spec.projector
    light = bpy.data.lights.new("projector", type="SPOT")
    light.energy = p.power_w
    light.color = (1.0, 1.0, 1.0)
    light.shadow_soft_size = 0.0
    light.use_shadow = True
    light.use_soft_falloff = False
    light.spot_blend = 0.0
    # Cone wide enough for the image's farthest corner, plus a margin; CLIP does the rest.
    corners = np.array([[-0.5, -0.5], [p.width - 0.5, -0.5], [-0.5, p.height - 0.5], [p.width - 0.5, p.height - 0.5]])
    rays = geo.backproject_rays(p.K, corners)
    half = max(math.atan(math.hypot(x, y)) for x, y, _ in rays)
    light.spot_size = min(2 * half + math.radians(4), math.radians(179))
    light.use_nodes = True
    nt = light.node_tree
    nodes, links = nt.nodes, nt.links
    emit = next(n for n in nodes if n.type == "EMISSION")
    coord = nodes.new("ShaderNodeTexCoord")
    sep = nodes.new("ShaderNodeSeparateXYZ")
    links.new(coord.outputs["Normal"], sep.inputs["Vector"])

    def math_node(op, a, b=None, c=None):
        n = nodes.new("ShaderNodeMath")
        n.operation = op
        for i, v in enumerate((a, b, c)):
            if v is None:
                continue
            if isinstance(v, (int, float)):
                n.inputs[i].default_value = float(v)
            else:
                links.new(v, n.inputs[i])
        return n.outputs[0]

    # Light-local direction (x, y, z), z < 0 in front. OpenCV: d = (x, -y, -z), so
    # u = fx * x / -z + cx, v = fy * y / z + cy; texture U = (u + .5)/W, V = 1 - (v + .5)/H.
    a = math_node("DIVIDE", sep.outputs["X"], sep.outputs["Z"])
    b = math_node("DIVIDE", sep.outputs["Y"], sep.outputs["Z"])
    U = math_node("MULTIPLY_ADD", a, -p.fx / p.width, (p.cx + 0.5) / p.width)
    V = math_node("MULTIPLY_ADD", b, -p.fy / p.height, 1.0 - (p.cy + 0.5) / p.height)
    comb = nodes.new("ShaderNodeCombineXYZ")
    links.new(U, comb.inputs["X"])
    links.new(V, comb.inputs["Y"])
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = _image("pattern", emission)
    tex.interpolation = p.interpolation
    tex.extension = "CLIP"
    links.new(comb.outputs["Vector"], tex.inputs["Vector"])
    links.new(tex.outputs["Color"], emit.inputs["Color"])
    emit.inputs["Strength"].default_value = 1.0
    obj = bpy.data.objects.new("projector", light)
    bpy.context.scene.collection.objects.link(obj)
    obj.matrix_world = _matrix(spec.T_world_from_proj @ geo.T_BLENDER_FROM_CV)
    obj.lightgroup = PROJECTOR
    return obj


def _lights(spec: SceneSpec):
    for i, l in enumerate(spec.lights):
        kind = {"point": "POINT", "spot": "SPOT", "area": "AREA", "sun": "SUN"}[l.kind]
        light = bpy.data.lights.new(f"light_{i}", type=kind)
        light.energy = l.power_w
        light.color = l.color
        if kind == "AREA":
            light.size = l.size_m
        elif kind in ("POINT", "SPOT"):
            light.shadow_soft_size = l.size_m
        if kind == "SPOT":
            light.spot_size = math.radians(60)
            light.spot_blend = 0.3
        obj = bpy.data.objects.new(f"light_{i}", light)
        bpy.context.scene.collection.objects.link(obj)
        T = geo.look_at(l.position, l.target)
        obj.matrix_world = _matrix(T @ geo.T_BLENDER_FROM_CV)
        obj.lightgroup = lamp_group(i)


def _world(spec: SceneSpec):
    world = bpy.data.worlds.new("world")
    nt = world.node_tree
    bg = nt.nodes["Background"]
    bg.inputs["Color"].default_value = (*spec.world.color, 1.0)
    bg.inputs["Strength"].default_value = spec.world.strength
    if spec.room is not None:  # horizon (world colour) to zenith (sky colour) with elevation
        coord = nt.nodes.new("ShaderNodeTexCoord")
        sep = nt.nodes.new("ShaderNodeSeparateXYZ")
        nt.links.new(coord.outputs["Generated"], sep.inputs["Vector"])
        ramp = nt.nodes.new("ShaderNodeMapRange")
        ramp.clamp = True
        ramp.inputs["From Min"].default_value = 0.0
        ramp.inputs["From Max"].default_value = 1.0
        nt.links.new(sep.outputs["Z"], ramp.inputs["Value"])
        mix = nt.nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        mix.inputs["A"].default_value = (*spec.world.color, 1.0)
        mix.inputs["B"].default_value = (*spec.room.sky_color, 1.0)
        nt.links.new(ramp.outputs["Result"], mix.inputs["Factor"])
        nt.links.new(mix.outputs["Result"], bg.inputs["Color"])
        # a textured world gets an importance map; Auto (1024) made a 256 px, 16-sample render
        # 2.4x slower here, a 64 px map costs ~18 %
        world.cycles.sampling_method = "MANUAL"
        world.cycles.sample_map_resolution = 64
    bpy.context.scene.world = world
    world.lightgroup = WORLD


def build_scene(spec: SceneSpec, emission: np.ndarray, settings: RenderSettings):
    """Build ``spec`` in a fresh Blender scene with the projector emitting ``emission``.

    ``emission`` is (H_p, W_p, 3) linear emitted fraction (gen.core.pattern.projector_emission).
    """
    _reset()
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    vl = scene.view_layers[0]
    for name in light_groups(spec):
        vl.lightgroups.add(name=name)
    _world(spec)
    _table(spec)
    _tag(spec)
    _distractors(spec)
    _room(spec)
    _lights(spec)
    _camera(spec)
    _projector(spec, emission)
    cy = scene.cycles
    cy.samples = settings.samples
    cy.seed = spec.seed
    cy.use_animated_seed = False
    cy.use_adaptive_sampling = False
    cy.use_denoising = settings.denoise
    cy.max_bounces = settings.max_bounces
    cy.use_light_tree = settings.light_tree
    cy.sample_clamp_indirect = 10.0  # tames fireflies from small glossy highlights
    _device(scene, settings)
    r = scene.render
    if settings.threads:
        r.threads_mode, r.threads = "FIXED", settings.threads
    else:
        r.threads_mode = "AUTO"
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    r.film_transparent = False
    return scene


class RenderDeviceError(RuntimeError):
    """The requested Cycles device is not present."""


def check_device(device: str) -> None:
    """Raise RenderDeviceError unless Cycles can render on ``device`` (cpu|cuda|optix)."""
    if device != "cpu":
        _device(bpy.context.scene, RenderSettings(device=device))


def _device(scene, settings: RenderSettings):
    if settings.device == "cpu":
        scene.cycles.device = "CPU"
        return
    prefs = bpy.context.preferences.addons["cycles"].preferences
    try:
        prefs.compute_device_type = settings.device.upper()
        prefs.refresh_devices()
    except TypeError:  # this build of Cycles was compiled without that backend
        raise RenderDeviceError(f"this Cycles build has no {settings.device.upper()} support") from None
    devices = [d for d in prefs.devices if d.type == settings.device.upper()]
    if not devices:
        raise RenderDeviceError(f"Cycles finds no {settings.device.upper()} device on this machine")
    for d in prefs.devices:
        d.use = d.type == settings.device.upper()
    scene.cycles.device = "GPU"


def render(spec: SceneSpec, emission: np.ndarray, settings: RenderSettings, exr_path: str | os.PathLike,
           data_passes: bool = False) -> Path:
    """Render ``spec`` with Cycles to a multilayer EXR at ``exr_path``, uncompressed (a
    renderer's scratch file: ZIP cost ~0.5 s a write at 700², and the file is read once).

    Always writes the Combined pass and one light-group pass per emitter
    (``Combined_projector``, ``Combined_world``, ``Combined_lamp_<i>``: :func:`light_groups`);
    ``data_passes`` adds, as float32, Position (world, m; Cycles writes it from each pixel's
    first sample) and Normal (world, averaged over the samples) for the transport bases.
    With ``data_passes`` and ``settings.bases_denoise`` it also writes the Denoising Albedo
    and Denoising Normal passes that guide OpenImageDenoise on the light groups
    (gen.denoise); ``settings.denoise`` has Cycles denoise Combined itself.
    """
    scene = build_scene(spec, emission, settings)
    vl = scene.view_layers[0]
    vl.use_pass_combined = True
    vl.use_pass_position = data_passes
    vl.use_pass_normal = data_passes
    vl.cycles.denoising_store_passes = data_passes and settings.bases_denoise
    r = scene.render
    r.image_settings.media_type = "MULTI_LAYER_IMAGE"
    r.image_settings.file_format = "OPEN_EXR_MULTILAYER"
    r.image_settings.color_depth = "32" if data_passes else "16"
    r.image_settings.exr_codec = "NONE"
    exr_path = Path(exr_path)
    r.filepath = str(exr_path)
    r.use_file_extension = False
    with _quiet():
        bpy.ops.render.render(write_still=True)
    return exr_path


@contextlib.contextmanager
def _quiet():
    """Silence Blender's per-tile log on stdout (fd 1) unless PROCAM_BLENDER_LOG=1."""
    if os.environ.get("PROCAM_BLENDER_LOG") == "1":
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def world_to_camera_px(spec: SceneSpec, X_world: np.ndarray) -> np.ndarray:
    """Blender's own projection of world points (N, 3) into OpenCV pixels (N, 2)."""
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    scene = bpy.context.scene
    out = []
    for X in np.asarray(X_world, float):
        v = world_to_camera_view(scene, scene.camera, Vector(X))
        out.append(((v.x * spec.camera.width) - 0.5, ((1 - v.y) * spec.camera.height) - 0.5))
    return np.array(out)
