"""Blender/Cycles backend: the only package that imports bpy.

One narrow entry, :func:`render`, builds a :class:`gen.core.spec.SceneSpec` in a clean Blender
scene and renders it with Cycles to a multilayer linear EXR.
"""
from .scene import RenderDeviceError, check_device, render, build_scene, blender_camera_params, world_to_camera_px  # noqa: F401
