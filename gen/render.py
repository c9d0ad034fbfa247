"""The render entry of the generation layer: Cycles through blender_scenes, imported lazily.

``render_cycles_frame`` renders one frame of a spec with a given believed extrinsic;
``gen.core.dataset_format.frame_labels`` gives the ground truth that goes with it.
"""
from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path

import numpy as np

from gen.core import geometry as geo
from gen.core import pattern as pat
from gen.core.io import read_exr
from gen.core.spec import RenderSettings, SceneSpec


def render_exr(spec: SceneSpec, emission: np.ndarray, settings: RenderSettings, exr_path,
               data_passes: bool = False) -> dict[str, np.ndarray]:
    """Render with Cycles and return the EXR's layers (see blender_scenes.render)."""
    import blender_scenes  # the only bpy importer, loaded on first use

    with _device_errors(settings.device):
        blender_scenes.render(spec, emission, settings, exr_path, data_passes=data_passes)
    layers = read_exr(exr_path)
    if data_passes and settings.bases_denoise:  # denoised light groups replace the rendered ones
        from gen.denoise import denoise_groups

        groups = [k[len("Combined_"):] for k in layers if k.startswith("Combined_")]
        layers.update(denoise_groups(layers, groups, settings.bases_denoise_quality, settings.bases_denoise_prefilter))
    return layers


@contextlib.contextmanager
def _device_errors(device: str):
    """blender_scenes.RenderDeviceError -> a one-line ProcamError naming --render-device."""
    import blender_scenes

    try:
        yield
    except blender_scenes.RenderDeviceError as e:
        from gen.core.errors import ProcamError

        raise ProcamError("--render-device", str(e), device, hint="use --render-device cpu") from None


def check_render_device(device: str) -> None:
    """ProcamError('--render-device') unless Cycles has that device here (cpu always works)."""
    if device == "cpu":
        return
    import blender_scenes

    with _device_errors(device):
        blender_scenes.check_device(device)


def render_linear(spec: SceneSpec, emission: np.ndarray, settings: RenderSettings,
                  data_passes: bool = False) -> dict[str, np.ndarray]:
    """As :func:`render_exr`, through a temporary file that is removed afterwards."""
    with tempfile.TemporaryDirectory(prefix="procam_") as d:
        return render_exr(spec, emission, settings, Path(d) / "render.exr", data_passes)


def render_cycles_frame(spec: SceneSpec, settings: RenderSettings, T_proj_from_cam_believed: np.ndarray,
                        T_cam_from_tag: np.ndarray | None = None) -> np.ndarray:
    """A full Cycles render of the highlight placed with the believed extrinsic.

    Returns the linear Combined pass (H, W, 3) float32.
    """
    layers = render_linear(spec, pat.highlight_emission(spec, T_proj_from_cam_believed, T_cam_from_tag), settings)
    return layers["Combined"][..., :3]


def meter_scene(fr: "FrameRenderer", target: float) -> float:
    """A rig camera's auto-exposure, locked for a scene or trial: the gain
    (gen.core.camera_pipeline.meter) that brings the mean luma of the scene, lit by its ambient
    light and the projector showing the highlight on the tag (true extrinsic), to ``target``.

    It meters the composite of that frame from the scene's bases, with either renderer (the
    cycles renderer renders the bases for this alone), so a scene's gain and its labels do
    not depend on --renderer, and no render is spent on metering. Deterministic for a spec."""
    from gen.core.camera_pipeline import meter

    return meter(fr.composite(fr.spec.projector.T), target)


def lock_exposure(cfg, fr: "FrameRenderer", pipe):
    """``pipe`` with its auto-exposure locked for the scene of ``fr`` (meter_scene at the
    config's ``randomize.meter_target``), or unchanged when metering is off. Used by datasets
    and by closed-loop trials alike, so both see frames exposed the same way. Draws nothing."""
    import dataclasses

    if cfg.randomize.enabled and cfg.randomize.meter_target > 0:
        return dataclasses.replace(pipe, meter_gain=meter_scene(fr, cfg.randomize.meter_target))
    return pipe


def render_bases(spec: SceneSpec, settings: RenderSettings):
    """One Cycles render with the projector emitting white -> transport Bases (light groups
    per emitter, Position and Normal passes), at ``settings.bases()``: by default 16 samples
    with the light groups denoised by gen.denoise (benchmarks/relight.py measures the fidelity)."""
    from gen.core.transport import Bases

    white = np.ones((spec.projector.height, spec.projector.width, 3), np.float32)
    return Bases.from_render(render_linear(spec, white, settings.bases(), data_passes=True))


class FrameRenderer:
    """One interface over both renderers for a scene: ``frame(T_believed) -> linear``.

    ``transport`` renders the bases once (lazily) and composites every frame;
    ``cycles`` runs a full Cycles render per frame (the reference).
    """

    def __init__(self, spec: SceneSpec, settings: RenderSettings, renderer: str = "transport", bases=None):
        if renderer not in ("transport", "cycles"):
            from gen.core.errors import ProcamError

            raise ProcamError("--renderer", "must be transport or cycles", renderer)
        self.spec, self.settings, self.renderer = spec, settings, renderer
        self._compositor = None
        if bases is not None:
            from gen.core.transport import Compositor

            self._compositor = Compositor(spec, bases)

    @property
    def compositor(self):
        if self._compositor is None:
            from gen.core.transport import Compositor

            self._compositor = Compositor(self.spec, render_bases(self.spec, self.settings))
        return self._compositor

    def emission(self, T_proj_from_cam_believed, T_cam_from_tag=None) -> np.ndarray:
        return pat.highlight_emission(self.spec, T_proj_from_cam_believed, T_cam_from_tag)

    def frame_emission(self, emission: np.ndarray) -> np.ndarray:
        """Linear frame for any projector emission (H_p, W_p, 3)."""
        if self.renderer == "cycles":
            return render_linear(self.spec, emission, self.settings)["Combined"][..., :3]
        return self.compositor.composite(emission)

    def frame(self, T_proj_from_cam_believed, T_cam_from_tag=None) -> np.ndarray:
        """Linear (H, W, 3) float32 frame of the highlight placed with the believed extrinsic."""
        if self.renderer == "cycles":
            return render_cycles_frame(self.spec, self.settings, T_proj_from_cam_believed, T_cam_from_tag)
        return self.composite(T_proj_from_cam_believed, T_cam_from_tag)

    def composite(self, T_proj_from_cam_believed, T_cam_from_tag=None) -> np.ndarray:
        """The same frame through the bases, whatever the renderer (what the meter reads):
        composited only over the window the highlight can reach (the same frame bit for bit)."""
        support = pat.highlight_support(self.spec, T_proj_from_cam_believed, T_cam_from_tag)
        return self.compositor.composite(self.emission(T_proj_from_cam_believed, T_cam_from_tag), support=support)
