"""Real Cycles renders at small size: the camera and projector models are exact."""
import dataclasses

import numpy as np
import pytest

from gen.core import detect

from gen.core import geometry as geo

from gen.core import pattern as pat
from gen.core.camera_pipeline import CameraPipeline, apply
from gen.config import scene_from_config
from gen.render import render_cycles_frame, render_linear
from gen.core.spec import RenderSettings

from conftest import SAMPLES, small_config

SETTINGS = RenderSettings(samples=SAMPLES)


@pytest.fixture(scope="module")
def frames(small_spec):
    """sRGB frames of the small default scene at a few believed offsets (m, camera frame)."""
    out = {}
    for off in [(0.0, 0.0), (0.006, 0.004), (-0.004, 0.007)]:
        T_b = geo.apply_offset(small_spec.projector.T, off)
        out[off] = (T_b, apply(render_cycles_frame(small_spec, SETTINGS, T_b), CameraPipeline(), None))
    return out


@pytest.mark.parametrize("size, K", [
    ((400, 300), (450.0, 470.0, 190.3, 160.7)),   # wide image, fx != fy, off-centre
    ((240, 360), (500.0, 480.0, 130.2, 170.9)),   # tall image: Blender's vertical sensor fit
])
def test_blender_camera_matches_K(size, K):
    """Blender's own projection of world points equals the pinhole K (no render)."""
    import blender_scenes
    from blender_scenes.scene import build_scene

    cfg = small_config(width=size[0], height=size[1], fx=K[0], fy=K[1], cx=K[2], cy=K[3])
    spec = scene_from_config(cfg)
    build_scene(spec, np.zeros((spec.projector.height, spec.projector.width, 3), np.float32), SETTINGS)
    X = geo.transform_points(spec.tag.T, geo.square_corners(0.2))
    ours = geo.project(spec.camera.K, geo.transform_points(geo.invert_T(spec.camera.T), X))
    assert np.abs(ours - blender_scenes.world_to_camera_px(spec, X)).max() < 1e-3


def test_detected_tag_corners_match_geometry(small_spec, frames):
    """cv2.aruco (APRILTAG refinement, origin-corrected) finds the tag where K_cam and the
    tag pose put it. 0.5 px: the issue's bound; measured here up to 0.33 px at 64 spp."""
    _, img = frames[(0.0, 0.0)]
    dets = detect.detect_tags(img)
    assert [d.tag_id for d in dets] == [small_spec.tag.tag_id]
    err = np.abs(dets[0].corners_px - pat.tag_corners_px(small_spec))
    assert err.max() < 0.5, err


def test_projector_spots_land_where_geometry_says():
    """Single lit projector pixels: each spot's centroid in the camera lands where the true
    projector's ray through that pixel meets the table, projected by K_cam. 0.5 px bound;
    the centroid's own error is the sampling noise of a ~1 px spot."""
    cfg = small_config()
    cfg = dataclasses.replace(cfg, lights=(), world=dataclasses.replace(cfg.world, strength=0.0),
                              table=dataclasses.replace(cfg.table, texture="plain"))
    spec = scene_from_config(cfg)
    p = spec.projector
    # projector pixels that light the table at chosen camera pixels around the tag
    cam_px = np.array([[60.0, 60.0], [260.0, 70.0], [70.0, 250.0], [250.0, 260.0], [160.0, 90.0], [100.0, 170.0]])
    X_cam = geo.intersect_plane(np.zeros(3), geo.backproject_rays(spec.camera.K, cam_px),
                                geo.invert_T(spec.camera.T))
    pix = np.round(geo.project(p.K, geo.transform_points(p.T, X_cam))).astype(int)
    em = np.zeros((p.height, p.width, 3), np.float32)
    em[pix[:, 1], pix[:, 0]] = 40.0  # bright: one projector pixel is ~0.2 camera px of area
    img = render_linear(spec, em, SETTINGS)["Combined"][..., :3].sum(axis=2)
    want = pat.proj_pixels_to_cam_px(spec, pix, T_world_from_plane=np.eye(4))
    for (u, v) in want:
        x0, y0 = int(round(u)) - 3, int(round(v)) - 3
        win = img[y0:y0 + 7, x0:x0 + 7]
        yy, xx = np.mgrid[y0:y0 + 7, x0:x0 + 7]
        got = np.array([(win * xx).sum(), (win * yy).sum()]) / win.sum()
        assert win.max() > 0.05, "spot not found"
        assert np.abs(got - [u, v]).max() < 0.5, (got, (u, v))


def test_red_region_at_zero_offset_matches_the_tag(small_spec, frames):
    """Offset 0: the highlight covers exactly the tag's black square.

    1.0 px bound: here every highlight edge lies on the ink/paper edge, where a mixed
    pixel's redness is not linear in coverage (lit ink beside unlit paper reads as ~5 %),
    so the detected edge moves up to half a pixel inwards (measured 0.45-0.83 px), on top
    of ~0.3 px of sampling noise. Away from albedo edges the bound is 0.5 px (below)."""
    _, img = frames[(0.0, 0.0)]
    tag = pat.tag_corners_px(small_spec)
    red = detect.highlight_corners(img, tag)
    assert red is not None
    assert np.abs(red - tag).max() < 1.0


@pytest.mark.parametrize("off", [(0.006, 0.004), (-0.004, 0.007)])
def test_red_region_with_offset_matches_highlight_corners(small_spec, frames, off):
    """With an offset the red corners land on highlight_corners_px (0.5 px, measured
    <= 0.4 px), and they moved away from the tag against the offset (the sign of docs/design.md, "Frames and sign conventions")."""
    T_b, img = frames[off]
    tag = pat.tag_corners_px(small_spec)
    want = pat.highlight_corners_px(small_spec, T_b)
    red = detect.highlight_corners(img, tag)
    assert red is not None
    assert np.abs(red - want).max() < 0.5, red - want
    # the shift is several px, so the comparison above is not the zero-offset one again
    shift = (red - tag).mean(axis=0)
    assert np.linalg.norm(shift) > 3.0
    # believed moved +x/+y in the camera frame -> highlight moves -x/-y in the image
    # (camera x right, y down: image axes follow the camera's)
    assert np.sign(shift[0]) == -np.sign(off[0]) and np.sign(shift[1]) == -np.sign(off[1])


def test_camera_pipeline_meter_gain():
    """meter(): mean linear luma to the target; the pipeline applies it before exposure."""
    from gen.core.camera_pipeline import meter

    img = np.full((8, 8, 3), 0.045, np.float32)
    assert np.isclose(meter(img, 0.18), 4.0)
    spot = img.copy()
    spot[0, 0] = (0.5, 0.0, 0.0)  # a bright red highlight: protected at 0.7 of full scale
    hi = float(np.percentile(spot.max(axis=-1), 99.9))
    assert np.isclose(meter(spot, 0.18), 0.7 / hi) and np.isclose(meter(spot, 0.18, headroom=None), 0.18 / float(np.mean(spot @ np.asarray((0.2126, 0.7152, 0.0722)))))
    assert meter(np.zeros((4, 4, 3), np.float32)) == 64.0  # black: capped at +6 stops
    a = apply(img, CameraPipeline(meter_gain=4.0), None)
    b = apply(img * 4.0, CameraPipeline(), None)
    assert np.array_equal(a, b)
    c = apply(img, CameraPipeline(meter_gain=4.0, exposure_ev=1.0), None)
    assert np.array_equal(c, apply(img * 8.0, CameraPipeline(), None))


def test_averaged_captures_cut_the_noise_by_the_square_root_of_their_count():
    """capture(frames=N): N noise draws averaged, so the noise's std falls as 1/sqrt(N).

    A flat grey of linear 0.18 under read noise 0.02 alone: the sRGB curve's slope there is
    about 305 per unit, so one frame's noise is about 6.1 of 255, sixteen frames' 1.52; the
    average's own rounding adds 1/sqrt(12) of a level in quadrature, so the expected ratio is
    sqrt(1.52² + 0.083) / sqrt(6.1² + 0.083) = 0.254 (each frame's rounding averages out with
    the noise). Over 64 x 64 x 3 values a std is known to within about 1 %, so the ratio is
    asserted in 0.254 ± 0.012 (over 3 % of it in each direction, 3 of those standard errors).
    One frame is apply() itself, with the same draws.
    """
    from gen.core.camera_pipeline import capture

    img = np.full((64, 64, 3), 0.18, np.float32)
    cam = CameraPipeline(read_noise=0.02)
    one = capture(img, cam, np.random.default_rng(3), frames=1)
    assert np.array_equal(one, apply(img, cam, np.random.default_rng(3)))
    sixteen = capture(img, cam, np.random.default_rng(3), frames=16)
    assert sixteen.dtype == np.uint8 and sixteen.shape == img.shape
    assert abs(float(sixteen.mean()) - float(one.mean())) < 0.5  # the level is kept
    ratio = float(sixteen.astype(float).std()) / float(one.astype(float).std())
    assert abs(ratio - 0.254) < 0.012, ratio
    with pytest.raises(ValueError, match="frames"):
        capture(img, cam, np.random.default_rng(3), frames=0)


def test_an_averaged_capture_is_the_mean_of_its_frames_bit_for_bit():
    """capture(frames=N) computes the optics and the noise's std once for the N frames; its
    result must still be, bit for bit, the rounded mean of N calls of apply() drawing from
    the same stream, with every stage on (metering, white balance, vignetting, blur, shot
    and read noise, JPEG), and on a frame whose values clip at both ends."""
    from gen.core.camera_pipeline import capture

    rng = np.random.default_rng(11)
    img = (rng.random((48, 40, 3)) * 1.6 - 0.1).astype(np.float32)
    cam = CameraPipeline(exposure_ev=0.3, white_balance=(1.1, 1.0, 0.9), vignetting=0.3, blur_px=0.9,
                         shot_noise=0.008, read_noise=0.01, jpeg_quality=65, meter_gain=0.8)
    for n in (1, 3, 8):
        ref_rng = np.random.default_rng(5)
        acc = np.zeros(img.shape, np.float32)
        for _ in range(n):
            acc += apply(img, cam, ref_rng)
        ref = np.clip(np.rint(acc * np.float32(1.0 / n)), 0, 255).astype(np.uint8)
        got_rng = np.random.default_rng(5)
        assert np.array_equal(capture(img, cam, got_rng, frames=n), ref), n
        # the same draws, consumed to the same point
        assert got_rng.random() == ref_rng.random()
    quiet = CameraPipeline(blur_px=0.5, jpeg_quality=90)  # no noise: no generator needed
    assert np.array_equal(capture(img, quiet, None, frames=4), apply(img, quiet, None))


HEADROOM_BAND = (-0.03, 0.03)


def test_scene_metering_exposes_for_mid_grey(small_spec):
    """The meter reads the composite of the scene's bases (ambient light plus the highlight
    at the true pose) and sets a full Cycles render of that frame to the target mean linear
    luma within 3 % (the 4-sample bases' mean over the frame's pixels is well inside that;
    measured below 1 %), the same gain from a second bases render."""
    from gen.core.camera_pipeline import LUMA, METER_HEADROOM
    from gen.render import FrameRenderer, meter_scene

    g = meter_scene(FrameRenderer(small_spec, SETTINGS), 0.18)
    assert g == meter_scene(FrameRenderer(small_spec, SETTINGS), 0.18)
    lin = render_cycles_frame(small_spec, RenderSettings(samples=16), small_spec.projector.T)
    mean_ok = abs(float(np.mean(lin @ np.asarray(LUMA))) * g / 0.18 - 1) < 0.03
    # or the highlight protection set the gain: the brightest 0.1 % of the frame sits at the
    # headroom and nothing of the highlight clips. Both frames are full size now; the
    # denoised bases' 99.9th percentile differs from a 16-sample render's by its noise:
    # over seeds 0-9 of this scene the render's sat -1.0 % to -1.4 % from the headroom
    # (bpy 5.3.1), so a band of ±3 %.
    hi = float(np.percentile(lin.max(axis=-1), 99.9)) * g
    assert mean_ok or HEADROOM_BAND[0] < hi / METER_HEADROOM - 1 < HEADROOM_BAND[1], (g, hi)
    assert hi <= METER_HEADROOM * (1 + HEADROOM_BAND[1]) and np.mean(lin.max(axis=-1) * g >= 1.0) < 1e-3


def test_everyday_distractors_fit_their_boxes():
    """Each everyday shape is built inside its size_m x size_m x height_m box on the table
    (the box the visibility checks use), and the room stands around the table."""
    import bpy

    from blender_scenes.scene import build_scene
    from gen.core.spec import DISTRACTOR_SHAPES, DistractorSpec, RoomSpec

    shapes = [s for s in DISTRACTOR_SHAPES if s not in ("cube", "cylinder", "sphere")]
    ds = tuple(DistractorSpec(shape=s, position=(0.3, -0.3 + 0.15 * k, 0.0), size_m=0.06, height_m=0.09, yaw=0.0)
               for k, s in enumerate(shapes))
    spec = dataclasses.replace(scene_from_config(small_config()), distractors=ds, room=RoomSpec())
    build_scene(spec, np.zeros((spec.projector.height, spec.projector.width, 3), np.float32), SETTINGS)
    for k, d in enumerate(ds):
        obj = bpy.data.objects[f"distractor_{k}"]
        co = np.array([(obj.matrix_world @ v.co)[:] for v in obj.data.vertices])
        lo, hi = co.min(axis=0), co.max(axis=0)
        assert np.all(lo >= np.array([d.position[0] - 0.03, d.position[1] - 0.03, 0.0]) - 1e-6), d.shape
        assert np.all(hi <= np.array([d.position[0] + 0.03, d.position[1] + 0.03, 0.09]) + 1e-6), d.shape
        assert (hi - lo).max() > 0.05, d.shape  # and fills it
    for name in ("floor", "wall_xmin", "wall_xmax", "wall_ymin", "wall_ymax"):
        obj = bpy.data.objects[name]
        assert obj.visible_camera and not obj.visible_diffuse and not obj.visible_shadow


def test_room_and_everyday_shapes_keep_older_seeds():
    """The room and the everyday shapes come from a spawned child generator: every other
    value of a scene, and every later draw from the scene's generator, stay as before."""
    from gen.config import load_config
    from gen.sequence import scene_rng
    from gen.randomize import sample_config

    from conftest import DEFAULT_CONFIG

    cfg = load_config(DEFAULT_CONFIG)
    old = dataclasses.replace(cfg, randomize=dataclasses.replace(cfg.randomize, room=False, everyday_fraction=0.0))
    shapes = set()
    for i in range(12):
        ra, rb = scene_rng(5, i), scene_rng(5, i)
        a, pa, _ = sample_config(cfg, ra)
        b, pb, _ = sample_config(old, rb)
        assert b.room is None and a.room is not None and pa == pb
        assert ra.random() == rb.random()  # the sequence's offset and noise draws follow unchanged
        strip = dataclasses.replace(a, room=None, distractors=tuple(dataclasses.replace(d, shape=e.shape)
                                                                    for d, e in zip(a.distractors, b.distractors)))
        assert strip == b
        shapes |= {d.shape for d in a.distractors}
        x0, x1, y0, y1 = a.room.walls_m
        assert x0 <= -1.1 and x1 >= 1.1 and y0 <= -0.8 and y1 >= 0.8
    assert shapes & {"cone", "torus", "monkey", "cup", "rounded_box"}
