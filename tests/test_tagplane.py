"""The tag-plane formulation: rectification, targets, the shared Jacobian, the network and policy."""
import dataclasses

import numpy as np
import pytest
import torch

from gen.core import geometry as geo
from gen.core.detect import highlight_displacement, tag_plane_points
from gen.core.pattern import highlight_corners_px, tag_corners_px
from train.roi import tag_plane_crop, tag_plane_crop_matrix, tag_plane_window
from train.tagplane import TagPlaneInput, is_visible

from conftest import DEFAULT_CONFIG, run_cli


def _ctx(spec, T_b, dof="xy"):
    from eval.closed_loop import Context
    from eval.rig import RigView

    return Context(RigView.from_spec(spec, dof), None, T_b, None, tag_corners_px(spec), spec.T_cam_from_tag)


def test_crop_matrix_puts_the_tag_corners_where_the_span_says():
    """Known answer: crop pixel centres are integers, the tag (side 1 in tag units) spans
    ``size / span`` crop px about the crop's centre, upright. The homography is exact, so
    the tolerance is float rounding (1e-6 px)."""
    corners = np.array([[210.3, 180.7], [305.1, 190.2], [298.4, 286.9], [200.2, 270.5]])
    size, span = 160, 2.0
    M = tag_plane_crop_matrix(corners, span, size)
    h = 0.5 * size / span  # tag half side in crop px
    c = (size - 1) / 2.0
    want = np.array([[c - h, c - h], [c + h, c - h], [c + h, c + h], [c - h, c + h]])  # TL, TR, BR, BL upright
    q = np.c_[want, np.ones(4)] @ M.T
    np.testing.assert_allclose(q[:, :2] / q[:, 2:], corners, atol=1e-6)
    # the window it reads contains the crop's whole footprint in the image
    x0, y0, x1, y1 = tag_plane_window(corners, span, size, 700, 700)
    assert x0 % 8 == 0 and y0 % 8 == 0 and x0 <= corners[:, 0].min() - 40 and x1 >= corners[:, 0].max() + 40


def test_tag_plane_points_invert_the_projection(small_spec):
    """Points of the tag plane projected by the true camera come back to where they were
    (metres, tag frame), within 1e-6 m: the homography of four exact corners is exact."""
    X = np.array([[0.01, -0.02, 0.0], [0.07, 0.05, 0.0], [-0.12, 0.09, 0.0]])
    px = geo.project(small_spec.camera.K, geo.transform_points(small_spec.T_cam_from_tag, X))
    back = tag_plane_points(px, tag_corners_px(small_spec), small_spec.tag.size_m)
    np.testing.assert_allclose(back, X[:, :2], atol=1e-6)


@pytest.mark.parametrize("offset", [(0.004, 0.0), (0.0, -0.003), (0.0025, 0.002), (-0.02, 0.015)])
def test_displacement_jacobian_recovers_the_correction(small_spec, offset):
    """Sign convention: believed = true ⊕ offset puts the highlight off the tag by a
    displacement d (geometry, no rendering); the shared Jacobian (believed ray, plane normal)
    maps d back to the correction ``label = -offset``. First order in the offset: the error
    is under 2% of |offset| + 2 µm (the ray's direction changes by |offset| / 1 m)."""
    from gen.core.geometry import correction_from_displacement

    o = np.array(offset)
    T_b = geo.apply_offset(small_spec.projector.T, o)
    hl = highlight_corners_px(small_spec, T_b)
    d = highlight_displacement(hl, tag_corners_px(small_spec), small_spec.tag.size_m)
    assert np.linalg.norm(d) > 0.5 * np.linalg.norm(o)  # the offset moves the highlight on the table
    c = correction_from_displacement(d, small_spec.T_cam_from_tag, T_b, "xy")
    assert np.linalg.norm(c + o) < 0.02 * np.linalg.norm(o) + 2e-6, (c, -o)
    # applying the correction puts the highlight back on the tag
    T_fixed = geo.apply_correction(T_b, c)
    d2 = highlight_displacement(highlight_corners_px(small_spec, T_fixed), tag_corners_px(small_spec),
                                small_spec.tag.size_m)
    assert np.linalg.norm(d2) < 0.05 * np.linalg.norm(d) + 2e-6


def test_visibility_label():
    """The centre at least a quarter highlight inside the crop's edge (span 2 tag sides,
    highlight = tag: |d| up to 0.75 tag sides is visible)."""
    assert is_visible(np.array([0.74, 0.0]), 2.0, 1.0)
    assert not is_visible(np.array([0.0, -0.76]), 2.0, 1.0)
    assert is_visible(np.array([2.0, 2.0]), 6.0, 1.0) and not is_visible(np.array([2.8, 0.0]), 6.0, 1.0)


@pytest.fixture(scope="module")
def compositor(small_spec):
    from gen.render import FrameRenderer
    from gen.core.spec import RenderSettings

    return FrameRenderer(small_spec, RenderSettings(samples=16), "transport").compositor


@pytest.mark.parametrize("offset", [(0.006, 0.004), (-0.03, 0.02)])
def test_highlight_lands_in_the_crop_where_the_target_says(small_spec, compositor, offset):
    """Known answer on a rendered scene (320², tag about 65 px): the pattern as each camera
    pixel sees it (the compositor's footprint-filtered sample, free of the surface's albedo),
    rectified to the tag plane (160 px over 2 tag sides, 0.8 camera px per crop px),
    its intensity-weighted centroid is the area centroid of the true highlight corners mapped
    to the tag plane, within 0.15 crop px (a symmetric pixel filter moves no centroid; what
    is left is the bilinear resampling of the edges and the pattern's projector pixels). The training target is the corners' mean, which is the
    same point for a parallelogram: at (6, 4) mm the two differ by 0.01 crop px, at (-30, 20)
    mm the perspective-distorted highlight puts them 0.4 px apart, so both are checked."""
    from gen.core.pattern import highlight_emission

    inp = TagPlaneInput()
    T_b = geo.apply_offset(small_spec.projector.T, np.array(offset))
    s = compositor.sample(highlight_emission(small_spec, T_b))[..., 0]
    crop = tag_plane_crop(s, tag_corners_px(small_spec), inp.span, inp.size)
    yy, xx = np.mgrid[: crop.shape[0], : crop.shape[1]]
    size = small_spec.tag.size_m
    hl = highlight_corners_px(small_spec, T_b)
    q = tag_plane_points(hl, tag_corners_px(small_spec), size) / size
    x, y = q[:, 0], q[:, 1]
    cr = x * np.roll(y, -1) - np.roll(x, -1) * y  # shoelace: area centroid of the quadrilateral
    area = cr.sum() / 2
    cen = np.array([((x + np.roll(x, -1)) * cr).sum(), ((y + np.roll(y, -1)) * cr).sum()]) / (6 * area)
    S = inp.size

    def to_crop(p):
        return np.array([(0.5 + p[0] / inp.span) * S - 0.5, (0.5 - p[1] / inp.span) * S - 0.5])

    got = np.array([(crop * xx).sum(), (crop * yy).sum()]) / crop.sum()
    assert np.linalg.norm(got - to_crop(cen)) < 0.15, (got, to_crop(cen))
    d = highlight_displacement(hl, tag_corners_px(small_spec), size) / size  # the target
    assert np.linalg.norm(to_crop(d) - to_crop(cen)) < (0.05 if abs(offset[0]) < 0.01 else 0.6)


def _constant_tagplane_checkpoint(path, bias, dof="xy"):
    """A real TagPlaneNet whose head ignores the image: fc weights 0, fc bias = ``bias``."""
    from train.model import TagPlaneNet, save_checkpoint

    net = TagPlaneNet("resnet18")
    with torch.no_grad():
        net.net.fc.weight.zero_()
        net.net.fc.bias.copy_(torch.tensor(bias, dtype=torch.float32))
    axes = list(geo.DOF_AXES[dof])
    meta = {"backbone": "resnet18", "dof": dof, "axes": axes, "label_scale": 1000.0, "input": "tagplane",
            "full_size": 700, "roi_size": 128, "roi_side_m": 0.25, "tp_size": 64, "tp_span": 2.0,
            "tp_coarse_span": 6.0, "in_channels": 6}
    save_checkpoint(path, net, None, None, 0, 0, meta, 0.0)
    return path


def test_model_policy_units_coarse_step_and_lost(small_spec, tmp_path):
    """Known answers through the real Predictor and policy, with a network whose outputs are
    fixed by its bias: (dx, dy) = (5, -2.5) percent of the fine crop (2 tag sides) is a
    displacement of (0.1, -0.05) tag sides, i.e. (10, -5) mm on the 0.10 m tag, which the
    policy turns into the shared Jacobian's correction; a visibility logit of -9 in both views
    makes the policy lost (None) instead of predicting a small correction."""
    from eval.policies import ModelPolicy
    from gen.core.geometry import correction_from_displacement
    from train.predict import Predictor

    img = np.zeros((small_spec.camera.height, small_spec.camera.width, 3), np.uint8)
    ctx = _ctx(small_spec, small_spec.projector.T)
    ctx = dataclasses.replace(ctx, image=img, ambient=img)
    pol = ModelPolicy(Predictor(_constant_tagplane_checkpoint(tmp_path / "a.pt", [5.0, -2.5, 9.0, 0.0])))
    d, p, sigma = pol.predictor.displacement(img, img, ctx.tag_corners_px)
    np.testing.assert_allclose(d, [0.1, -0.05], atol=1e-6)
    assert p > 0.99 and abs(sigma - 0.02) < 1e-6  # exp(0) percent of 2 tag sides
    c = pol(ctx)
    np.testing.assert_allclose(c, correction_from_displacement(np.array([0.010, -0.005]), ctx.T_cam_from_tag,
                                                            ctx.T_believed, "xy"), atol=1e-9)
    # the expected error the loop records with the prediction: 0.02 tag sides of the 0.10 m tag
    assert abs(pol.last_sigma_m - 0.002) < 1e-9
    # the coarse view (6 tag sides) reads the same output as three times the displacement
    d_c, _, _ = pol.predictor.displacement(img, img, ctx.tag_corners_px, coarse=True)
    np.testing.assert_allclose(d_c, [0.3, -0.15], atol=1e-6)
    blind = ModelPolicy(Predictor(_constant_tagplane_checkpoint(tmp_path / "b.pt", [0.0, 0.0, -9.0, 0.0])))
    assert blind(ctx) is None and blind.last_sigma_m is None


def test_blind_shift_known_answers():
    """The centroid shift that clipped pixels cause, on a 160-px crop of 2 tag sides: the
    highlight's square (1 tag side, d = 0) is columns and rows 40-119. A red-clipped band over
    its 20 left columns leaves 3/4 of it visible, whose centroid sits at x = +0.125 tag sides
    (the mean of columns 60-119's centres), which is f |r| / (1 - f) = (1/4)(0.375)/(3/4)."""
    from train.tagplane import blind_shift

    crop = np.full((160, 160, 3), 120, np.uint8)
    assert blind_shift(crop, np.zeros(2), 2.0, 1.0, (1.0, 0.0, 0.0)) == 0.0
    band = crop.copy()
    band[40:120, 40:60, 0] = 255
    assert abs(blind_shift(band, np.zeros(2), 2.0, 1.0, (1.0, 0.0, 0.0)) - 0.125) < 1e-9
    # a white highlight shows in green and blue there: not blind
    assert blind_shift(band, np.zeros(2), 2.0, 1.0, None) == 0.0
    # the square moved half a side to the right no longer covers the band
    assert blind_shift(band, np.array([0.5, 0.0]), 2.0, 1.0, (1.0, 0.0, 0.0)) == 0.0
    # a green clip does not hide a red highlight; one over the whole square hides it all
    green = crop.copy()
    green[..., 1] = 255
    assert blind_shift(green, np.zeros(2), 2.0, 1.0, (1.0, 0.0, 0.0)) == 0.0
    assert blind_shift(green, np.zeros(2), 2.0, 1.0, (0.0, 1.0, 0.0)) == float("inf")


def test_model_policy_is_unsure_where_clipping_hides_the_highlight(small_spec, tmp_path):
    """Through the policy: red clipped over the whole tag (where the red highlight sits at the
    goal) makes the expected error infinite, so the loop's sigma gate cannot stop on it; a
    green clip there, or a red one far from the tag, leaves the network's own 0.002 m."""
    import cv2

    from eval.policies import ModelPolicy
    from train.predict import Predictor

    h, w = small_spec.camera.height, small_spec.camera.width
    ctx = _ctx(small_spec, small_spec.projector.T)
    pol = ModelPolicy(Predictor(_constant_tagplane_checkpoint(tmp_path / "a.pt", [0.0, 0.0, 9.0, 0.0])))

    def sigma_with(channel, where):
        img = np.full((h, w, 3), 100, np.uint8)
        mask = np.zeros((h, w), np.uint8)
        if where == "tag":  # the tag's square, grown by 2 px so its edge pixels are clipped too
            c = ctx.tag_corners_px
            c = c + 2.0 * (c - c.mean(axis=0)) / np.linalg.norm(c - c.mean(axis=0), axis=1, keepdims=True)
            cv2.fillConvexPoly(mask, np.round(c).astype(np.int32), 1)
        else:
            mask[:4, :4] = 1
        img[mask > 0, channel] = 255
        assert pol(dataclasses.replace(ctx, image=img, ambient=img)) is not None
        return pol.last_sigma_m

    assert sigma_with(0, "tag") == float("inf")
    assert abs(sigma_with(1, "tag") - 0.002) < 1e-9
    assert abs(sigma_with(0, "corner") - 0.002) < 1e-9


def _frame_pair(spec, compositor, T_b):
    """(frame, ambient) uint8 through a clean camera: the highlight placed with the believed
    extrinsic ``T_b``, and the projector black."""
    from gen.core.camera_pipeline import CameraPipeline, apply
    from gen.core.pattern import highlight_emission, projector_emission

    black = projector_emission(spec.projector, np.zeros((spec.projector.height, spec.projector.width, 1), np.float32))
    rng = np.random.default_rng(0)
    amb = apply(compositor.composite(black), CameraPipeline(), rng)
    img = apply(compositor.composite(highlight_emission(spec, T_b)), CameraPipeline(), rng)
    return img, amb


def test_predict_cli_tagplane_known_answer(small_spec, compositor, tmp_path):
    """`procam predict` with a tag-plane model: the tag found in --ambient, the displacement
    read from the network (the fixed-output checkpoint above: (10, -5) mm on the 0.10 m tag),
    and with --rig the correction through the shared Jacobian, for the believed extrinsic
    the rig file gives; without --ambient it is a one-line error naming the flag (exit 2)."""
    import json

    import cv2

    from gen.core.geometry import correction_from_displacement
    from gen.core.detect import find_tag, tag_pose_from_corners

    T_b = geo.apply_offset(small_spec.projector.T, np.array([0.004, -0.002]))
    img, amb = _frame_pair(small_spec, compositor, T_b)
    for name, a in (("img.png", img), ("amb.png", amb)):
        cv2.imwrite(str(tmp_path / name), cv2.cvtColor(a, cv2.COLOR_RGB2BGR))
    (tmp_path / "rig.json").write_text(json.dumps({"K_cam": small_spec.camera.K.tolist(),
                                                   "T_proj_from_cam_believed": T_b.tolist()}))
    ck = _constant_tagplane_checkpoint(tmp_path / "m.pt", [5.0, -2.5, 9.0, 0.0])
    r = run_cli("predict", "--model", ck, "--image", tmp_path / "img.png", "--ambient", tmp_path / "amb.png",
                "--rig", tmp_path / "rig.json", "--tag-size", "0.1", "--device", "cpu", "--square-check", "0")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["view_used"] == "fine"
    assert (out["tag_family"], out["tag_id"]) == (small_spec.tag.family, small_spec.tag.tag_id)  # found without --tag-id
    np.testing.assert_allclose(out["fine"]["displacement_m"], [0.010, -0.005], atol=1e-7)
    corners = find_tag(amb, "tag36h11", None)
    want = correction_from_displacement(np.array([0.010, -0.005]),
                                        tag_pose_from_corners(corners, small_spec.camera.K, 0.1), T_b, "xy")
    np.testing.assert_allclose([out["correction"]["x"], out["correction"]["y"]], want, atol=1e-9)
    # with the square check (the default, 1 mm): the fixed network is 12 mm from the fit, so the
    # fine view gives the fit's reading with at least that distance as its expected error. The
    # fit reads a displacement of a few mm short, towards the tag's own edges (measured here
    # 0.75 mm of 4.3 mm; docs/design.md, "The square check"): within a quarter of it
    # (a loop's steps then shrink it to where the fit reads well)
    r = run_cli("predict", "--model", ck, "--image", tmp_path / "img.png", "--ambient", tmp_path / "amb.png",
                "--tag-size", "0.1", "--device", "cpu")
    assert r.returncode == 0, r.stderr
    fine = json.loads(r.stdout)["fine"]
    d_true = highlight_displacement(highlight_corners_px(small_spec, T_b), tag_corners_px(small_spec), 0.1)
    assert np.hypot(*(np.asarray(fine["displacement_m"]) - d_true)) < 0.25 * np.hypot(*d_true), (fine, d_true)
    assert fine["expected_error_m"] > 0.010
    r = run_cli("predict", "--model", ck, "--image", tmp_path / "img.png", "--device", "cpu")
    assert r.returncode == 2 and "--ambient" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    other = (small_spec.tag.tag_id + 1) % 587  # a tag the rig does not have
    r = run_cli("predict", "--model", ck, "--image", tmp_path / "img.png", "--ambient", tmp_path / "amb.png",
                "--tag-id", str(other), "--device", "cpu")
    assert r.returncode == 2 and f"no AprilTag {other}" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    # --flat (the projector white): on this matte tag the ambient's corners and the lit frame's
    # agree within FLAT_CHECK_PX, so the ambient's are used, exactly as without it; a flat
    # frame of another size and a negative check are one-line errors naming their flag
    from gen.core.camera_pipeline import CameraPipeline, apply
    from gen.core.detect import find_tag_checked, flat_field_frame
    from gen.core.pattern import projector_emission

    white = projector_emission(small_spec.projector, np.ones((small_spec.projector.height, small_spec.projector.width, 1),
                                                             np.float32))
    flat = apply(compositor.composite(white), CameraPipeline(), np.random.default_rng(1))
    cv2.imwrite(str(tmp_path / "flat.png"), cv2.cvtColor(flat, cv2.COLOR_RGB2BGR))
    assert find_tag_checked(amb, flat_field_frame(flat, amb), "tag36h11", small_spec.tag.tag_id)[1] == "ambient"
    base = ("predict", "--model", ck, "--image", tmp_path / "img.png", "--ambient", tmp_path / "amb.png",
            "--tag-size", "0.1", "--device", "cpu", "--square-check", "0")
    r = run_cli(*base, "--flat", tmp_path / "flat.png", "--tag-frame", "ambient")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["tag_source"] == "ambient" and np.array_equal(out["tag_corners_px"], corners.tolist())
    # --tag-frame lit: the lit frame's corners, where it finds the tag
    from gen.core.detect import find_tag

    r = run_cli(*base, "--flat", tmp_path / "flat.png", "--tag-frame", "lit")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    lit_corners = find_tag(flat_field_frame(flat, amb), "tag36h11", small_spec.tag.tag_id)
    assert out["tag_source"] == "flat" and np.array_equal(out["tag_corners_px"], lit_corners.tolist())
    # --tag-frame fused: the two frames agree here, so both's corners, weighted by their fits
    from gen.core.detect import fuse_corners

    r = run_cli(*base, "--flat", tmp_path / "flat.png", "--tag-frame", "fused")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    fits = ({}, {})
    pair = (find_tag(amb, "tag36h11", small_spec.tag.tag_id, fit=fits[0]),
            find_tag(flat_field_frame(flat, amb), "tag36h11", small_spec.tag.tag_id, fit=fits[1]))
    assert out["tag_source"] == "fused" and np.allclose(out["tag_corners_px"], fuse_corners(*pair, *fits), atol=1e-9)
    # --sensor-noise (the camera's calibrated noise): the ambient's corners as find_tag reads
    # them with that noise model, which moves them on this noisy frame
    from gen.core.detect import SensorNoise

    r = run_cli(*base, "--sensor-noise", "0.008", "0.01", "--frames", "2")
    assert r.returncode == 0, r.stderr
    want = find_tag(amb, "tag36h11", None, noise=SensorNoise(0.008, 0.01, 2))
    assert np.array_equal(json.loads(r.stdout)["tag_corners_px"], want.tolist())
    assert not np.array_equal(want, corners)
    cv2.imwrite(str(tmp_path / "small.png"), cv2.cvtColor(flat[:-2], cv2.COLOR_RGB2BGR))
    for extra, field in ((("--flat", tmp_path / "small.png"), "--flat"),
                         (("--flat", tmp_path / "flat.png", "--flat-check", "-1"), "--flat-check"),
                         (("--sensor-noise", "-1", "0.01"), "--sensor-noise"),
                         (("--sensor-noise", "0.008", "0.01", "--frames", "0"), "--frames")):
        r = run_cli(*base, *extra)
        assert r.returncode == 2 and field in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_camera_redraw_ranges_and_stream():
    """CameraRedraw: fraction 0 keeps the scene's pipeline, fraction 1 re-draws noise, blur
    and JPEG inside the stated ranges; either way it takes exactly 5 draws, so the rest of an
    item's stream (offset, relighting, noise) is the same whatever the outcome."""
    from gen.core.camera_pipeline import CameraPipeline
    from train.config import TrainConfig
    from train.tagplane import CameraRedraw

    pipe = CameraPipeline(exposure_ev=0.3, shot_noise=0.001, read_noise=0.002, blur_px=0.2, jpeg_quality=90)
    keep = CameraRedraw(0.0, 0.012, 1.3, 45)
    redraw = CameraRedraw.from_config(TrainConfig(tp_camera_fraction=1.0))
    assert redraw == CameraRedraw(1.0, 0.012, 1.3, 45)
    seen = []
    for s in range(200):
        a, b = np.random.default_rng(s), np.random.default_rng(s)
        assert keep(pipe, a) is pipe
        p = redraw(pipe, b)
        assert a.random() == b.random()  # the streams are aligned after the call
        assert 0 <= p.shot_noise <= 0.012 and 0 <= p.read_noise <= 0.012 and 0 <= p.blur_px <= 1.3
        assert 45 <= p.jpeg_quality <= 100 and p.exposure_ev == 0.3 and not p.check()
        seen.append(p.jpeg_quality)
    assert min(seen) <= 50 and max(seen) >= 95  # the range is used, not a point
    p1, p2 = redraw(pipe, np.random.default_rng(3)), redraw(pipe, np.random.default_rng(3))
    assert p1 == p2


def test_camera_redraw_joint_moves_the_camera_as_one():
    """TrainConfig.tp_camera_joint: at 1 one draw sets all four (the same fraction of each
    range: noise up, blur up, JPEG quality down, to JPEG's rounding of 0.5 / 55); at 0.5 the
    shot and read noise correlate by j^2 / (j^2 + (1 - j)^2) = 0.5 (a shared uniform weighted
    j, each its own weighted 1 - j), bound 0.35: 400 draws estimate it to about
    (1 - 0.5^2) / sqrt(400) = 0.04; either way exactly 6 draws, and 0 is the 5-draw stream
    of before."""
    from gen.core.camera_pipeline import CameraPipeline
    from train.config import TrainConfig
    from train.tagplane import CameraRedraw

    pipe = CameraPipeline(shot_noise=0.001, read_noise=0.002, blur_px=0.2, jpeg_quality=90)
    one = CameraRedraw.from_config(TrainConfig(tp_camera_fraction=1.0, tp_camera_joint=1.0))
    assert one == CameraRedraw(1.0, 0.012, 1.3, 45, 1.0)
    half = CameraRedraw(1.0, 0.012, 1.3, 45, 0.5)
    shot, read = [], []
    for s in range(400):
        a, b = np.random.default_rng(s), np.random.default_rng(s)
        p = one(pipe, a)
        b.random(6)
        assert a.random() == b.random()  # 6 draws
        q = p.shot_noise / 0.012
        assert abs(p.read_noise / 0.012 - q) < 1e-12 and abs(p.blur_px / 1.3 - q) < 1e-12
        assert abs((100 - p.jpeg_quality) / 55 - q) <= 0.5 / 55 + 1e-12
        h = half(pipe, np.random.default_rng(s))
        shot.append(h.shot_noise)
        read.append(h.read_noise)
    assert np.corrcoef(shot, read)[0, 1] > 0.35
    assert CameraRedraw(1.0, 0.012, 1.3, 45, 0.0)(pipe, np.random.default_rng(5)) == \
        CameraRedraw(1.0, 0.012, 1.3, 45)(pipe, np.random.default_rng(5))


@pytest.mark.parametrize("offset,jitter_px", [((0.006, 0.004), 0.0), ((-0.03, 0.02), 0.0), ((0.004, -0.002), 0.5)])
def test_footprints_centroids_are_the_true_quads(small_spec, offset, jitter_px):
    """Known answer (geometry, no rendering): the centroid head's training masks
    (train.tagplane.footprints) read back through its readout (train.model.footprint_displacement)
    give the area centroid of the true highlight quad minus the true tag's centre, both mapped
    into the crop through the homography of the corners the crop was rectified with (the
    true ones, or ones moved by ``jitter_px``, as in training). Tolerance 0.01 crop px: the
    coverage is exact for an axis-aligned edge, these edges turn by under a degree, and
    coverage is stored in 1/255 steps (a pixel-centre rasteriser is off by up to 0.5 px)."""
    from train.model import footprint_displacement
    from train.tagplane import footprints

    inp = TagPlaneInput()
    T_b = geo.apply_offset(small_spec.projector.T, np.array(offset))
    row = {"highlight_corners_px": highlight_corners_px(small_spec, T_b), "tag_corners_px": tag_corners_px(small_spec)}
    c = row["tag_corners_px"] + np.random.default_rng(3).normal(0.0, jitter_px, (4, 2))
    m = footprints(row, c, inp.span, inp.size)
    assert m.shape == (2, inp.size, inp.size) and m.dtype == np.uint8
    got = footprint_displacement(torch.logit(torch.from_numpy(m).float()[None] / 255.0, eps=1e-7))[0].numpy()
    Minv = np.linalg.inv(tag_plane_crop_matrix(c, inp.span, inp.size))

    def centroid_in_crop(px):  # shoelace area centroid of the quad in crop px
        q = np.c_[px, np.ones(4)] @ Minv.T
        x, y = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        cr = x * np.roll(y, -1) - np.roll(x, -1) * y
        return np.array([((x + np.roll(x, -1)) * cr).sum(), ((y + np.roll(y, -1)) * cr).sum()]) / (3 * cr.sum())

    d_px = centroid_in_crop(row["highlight_corners_px"]) - centroid_in_crop(row["tag_corners_px"])
    want = np.array([d_px[0], -d_px[1]]) / inp.size * 100.0  # percent of the crop, y up
    np.testing.assert_allclose(got, want, atol=0.01 / inp.size * 100.0)
    assert np.abs(want).max() > 0.5  # the highlight is off the tag, so this is not 0 = 0


def test_added_light_is_the_same_on_ink_and_paper_in_any_colour():
    """Known answer: ambient light 0.3 on ink (albedo 0.1) and paper (0.8), the projector adds
    P = A (g = 1) or 2 A (g = 2) in its colour's channels (none saturates); the channel reads
    255 g / (1 + g) = 127.5 and 170 on both, and 0 where the projector adds nothing.
    Tolerance 3.3 levels: 8-bit sRGB rounds ink's linear 0.03 by up to 1.3 %, which moves g by
    up to (1 + g) x 2.6 % and the channel by 255 x that / (1 + g)^2 = 3.3 (g = 1) or 2.2 levels."""
    from gen.core.camera_pipeline import linear_to_srgb, to_u8
    from train.tagplane import added_light

    S = 40
    albedo = np.where(np.arange(S)[None, :] < S // 2, 0.1, 0.8) * np.ones((S, 1))
    lit = np.zeros((S, S), bool)
    lit[10:30, 5:35] = True
    for colour, g in (((1.0, 0.0, 0.0), 1.0), ((0.0, 1.0, 1.0), 2.0)):
        amb = np.repeat((albedo * 0.3)[..., None], 3, axis=2)
        frame = amb * (1.0 + g * np.asarray(colour) * lit[..., None])
        x6 = np.concatenate([to_u8(linear_to_srgb(frame)), to_u8(linear_to_srgb(amb))], axis=2)
        a = added_light(x6).astype(float)
        want = 255.0 * g / (1.0 + g)
        err = [float(np.abs(a[lit & m] - want).max()) for m in (albedo < 0.5, albedo > 0.5)]
        assert max(err) <= 3.3, (colour, err)
        assert a[~lit].max() == 0


def test_tag_pattern_is_the_tags_own_cells_where_the_crop_shows_them():
    """Known answers: at span 1.25 and 80 px a cell is exactly 8 px and the black square starts
    at px 8, so the pattern is OpenCV's bit matrix blown up 8x, half a cell (4 px) of paper
    around it, unknown beyond. And a tag warped into a frame by a homography, rectified with
    its corners (train.roi.tag_plane_crop), is dark on every ``ink_core`` pixel and bright on
    every ``paper_core`` one: the cores keep 0.3 cell (3 crop px, about 2 frame px here) from
    any edge, farther than bilinear sampling reaches (1 px), so they read the pure values
    (thresholds at 20 % and 80 % of the range); a mirrored pattern fails this."""
    import cv2

    from gen.core.tagimage import aruco_dictionary
    from train.roi import tag_plane_crop
    from train.tagplane import tag_pattern

    bits = cv2.aruco.generateImageMarker(aruco_dictionary("tag36h11"), 7, 8, borderBits=1) > 127
    p = tag_pattern("tag36h11", 7, 1.25, 80)
    np.testing.assert_array_equal(p.paper[8:72, 8:72], np.kron(bits, np.ones((8, 8))))
    assert np.all(p.paper[4:8, 4:76] == 1.0) and np.all(p.paper[72:76, 4:76] == 1.0)
    assert np.all(np.isnan(p.paper[:4])) and np.all(np.isnan(p.paper[:, 76:]))
    assert p.margin_px == 2 and not p.paper.flags.writeable

    ppc = 24  # the tag drawn at 24 px a cell with a one-cell white margin
    tag = np.pad(cv2.aruco.generateImageMarker(aruco_dictionary("tag36h11"), 7, 8 * ppc, borderBits=1), ppc,
                 constant_values=255)
    a, b = ppc - 0.5, 9 * ppc - 0.5  # the black square's edges in the drawing's pixels
    corners = np.array([[150.0, 120.0], [262.0, 131.0], [255.0, 236.0], [142.0, 228.0]])  # aruco order
    H = cv2.getPerspectiveTransform(np.float32([[a, a], [b, a], [b, b], [a, b]]), corners.astype(np.float32))
    frame = cv2.warpPerspective(tag, H, (400, 360), flags=cv2.INTER_LINEAR, borderValue=255)
    crop = tag_plane_crop(np.repeat(frame[..., None], 3, axis=2), corners, 2.0, 160)[..., 0].astype(float)
    p = tag_pattern("tag36h11", 7, 2.0, 160)
    assert p.margin_px == 3 and p.ink_core.sum() > 2000 and p.paper_core.sum() > 400
    assert crop[p.ink_core].max() < 0.2 * 255 and crop[p.paper_core].min() > 0.8 * 255
    flipped = p.ink_core[::-1]
    assert crop[flipped].max() > 0.8 * 255


def _glossy_crop(spot: float, inp):
    """(x6 uint8, pattern, lit, frame and ambient in linear light): a crop of tag36h11 id 0,
    room light L = 0.2 on paper (albedo 0.8), ink (0.1) and table (0.4); a red projector
    square adding P = 2 L over the tag and its margin (|x|, |y| <= 0.55 tag sides); a lamp's
    mirror image, a Gaussian of peak ``spot`` (linear, sigma 14 px) at (0.1, 0.25) tag sides,
    added alike to ink, paper and both frames (nothing clips: paper under the peak with the
    projector reads 0.88 at ``spot`` 0.4)."""
    from gen.core.camera_pipeline import linear_to_srgb, to_u8

    pat = inp.pattern("tag36h11", 0)
    S = inp.size
    t = ((np.arange(S) + 0.5) / S - 0.5) * inp.span
    x, y = np.meshgrid(t, -t)
    albedo = np.where(np.isfinite(pat.paper), 0.1 + 0.7 * np.nan_to_num(pat.paper), 0.4)
    lit = (np.abs(x) <= 0.55) & (np.abs(y) <= 0.55)
    r2 = ((x - 0.1) ** 2 + (y - 0.25) ** 2) / (14 * inp.span / S) ** 2
    amb = (albedo * 0.2 + spot * np.exp(-0.5 * r2))[..., None] * np.ones(3)
    frame = amb + (albedo * 0.4 * lit)[..., None] * np.array([1.0, 0.0, 0.0])
    x6 = np.concatenate([to_u8(linear_to_srgb(frame)), to_u8(linear_to_srgb(amb))], axis=2)
    return x6, pat, lit, frame, amb


def _srgb_step(v):
    """The linear size of one 8-bit sRGB level at linear value ``v``."""
    from gen.core.camera_pipeline import linear_to_srgb, srgb_to_linear

    s = linear_to_srgb(np.asarray(v, float))
    return srgb_to_linear(np.minimum(s + 1 / 255, 1.0)) - srgb_to_linear(s)


def test_added_light_keeps_its_ratio_under_a_lamps_reflection_on_a_glossy_tag():
    """Known answer, per pixel: with the tag's pattern the ambient is read as at most 1.5x its
    cell's lower-quartile level (train.tagplane.specular_free_ambient), so on the scene's own
    linear light the channel must read 255 g / (1 + g) with g = (I - A) / min(A, 1.5 q_cell),
    q_cell the lower quartile of the linear ambient over the ink (or paper) cores. Tolerance
    per pixel: half an 8-bit level of the frame and of the ambient (their linear size at each
    pixel's brightness, :func:`_srgb_step`) moves g by g (dD / D + dA / A), which moves the
    channel by 255 dg / (1 + g)^2, plus its own rounding (0.5); under the reflection's peak
    that is a few levels on ink (its difference is 0.04 against a 0.4 ambient).
    What this buys: under a reflection of peak 0.4 (2.5x the paper's room light, 20x the
    ink's) the plain channel on ink falls under 40 (g ~ 0.1 instead of 2), the clamped one
    stays above 127.5 (g > 1) on every core pixel the projector lights. Outside the
    tag's known area, and with no reflection at all, the channel is the plain one, bit for bit."""
    from train.tagplane import TagPlaneInput, added_light

    inp = TagPlaneInput(added_light=True)
    x6, pat, lit, I, A = _glossy_crop(0.4, inp)
    core = (pat.ink_core | pat.paper_core) & lit
    plain, clamped = added_light(x6).astype(float), added_light(x6, pat).astype(float)
    A, D = A[..., 0], I[..., 0] - A[..., 0]
    q = np.where(pat.near_paper, np.quantile(A[pat.paper_core], 0.25), np.quantile(A[pat.ink_core], 0.25))
    A_eff, I, D = np.minimum(A, 1.5 * q)[core], I[..., 0][core], D[core]  # the lit core pixels (D > 0)
    g = D / A_eff
    want = 255.0 * g / (1.0 + g)
    dg = g * (0.5 * (_srgb_step(I) + _srgb_step(A[core])) / D + 0.5 * _srgb_step(A_eff) / A_eff)
    tol = 255.0 * dg / (1.0 + g) ** 2 + 0.5
    err = np.abs(clamped[core] - want) - tol
    assert err.max() <= 0.0, (float(err.max()), float(tol.max()))
    assert plain[core].min() < 40 and clamped[core].min() > 255 * 1.0 / 2.0
    unknown = ~np.isfinite(pat.paper)
    np.testing.assert_array_equal(clamped[unknown], plain[unknown])
    x0, pat, *_ = _glossy_crop(0.0, inp)
    np.testing.assert_array_equal(added_light(x0, pat), added_light(x0))
    np.testing.assert_array_equal(added_light(x6, pat, clamp=0.0), added_light(x6))
    # the network's input: its seventh channel is the clamped one when the pattern is given
    np.testing.assert_array_equal(np.round(inp.tensor(x6, pat)[6].numpy() * 255), clamped)


def test_rgb_weights_onto_seven_channels(tmp_path):
    """An RGB backbone's first filters (ImageNet's, or any torchvision state dict) go onto the
    frame and the ambient frame, halved on each so a frame equal to its ambient gives the RGB
    response, and the added-light channel starts at 0; the centroid decoder stays new."""
    import torchvision

    from train.model import TagPlaneNet, load_backbone_weights

    rgb = torchvision.models.resnet18(weights=None).state_dict()
    torch.save(rgb, tmp_path / "rgb.pt")
    m = TagPlaneNet("resnet18", 7, "centroid")
    seg_before = m.out.weight.clone()
    load_backbone_weights(m, "resnet18", str(tmp_path / "rgb.pt"))
    w = m.net.conv1.weight
    assert w.shape[1] == 7
    assert torch.equal(w[:, :3], rgb["conv1.weight"] / 2) and torch.equal(w[:, 3:6], rgb["conv1.weight"] / 2)
    assert torch.count_nonzero(w[:, 6]) == 0 and torch.equal(m.out.weight, seg_before)


def test_shared_ambient_gives_the_same_frames_bit_for_bit(small_spec, compositor):
    """draw_frame's frame and ambient frame share one relit ambient (Compositor.composite's
    ``ambient``): the composite must be the one it computes itself, byte for byte, and the
    shared array must come out unchanged (both frames add to it)."""
    from gen.core.pattern import highlight_emission
    from gen.core.transport import Lighting

    spec = small_spec
    gains = Lighting(spec.world.strength * 0.7, (0.9, 1.0, 0.8), tuple(l.power_w * 1.3 for l in spec.lights),
                     tuple((1.0, 0.9, 0.8) for _ in spec.lights)).gains(spec)
    region = (48, 40, 272, 264)
    room = compositor.ambient(gains, region)
    before = room.copy()
    e = highlight_emission(spec, spec.projector.T)
    assert np.array_equal(compositor.composite(e, region, gains, ambient=room), compositor.composite(e, region, gains))
    assert np.array_equal(room, before)


def test_scene_cache_keeps_to_its_memory_budget(small_spec, compositor, tmp_path):
    """SceneItems keeps at most ``cache_mb`` of compositors, the oldest read out first; three
    stored copies of one scene, a budget of two and a half of them: the first read goes."""
    from gen.core.transport import BASES_FILE
    from train.data import SceneItems

    for sid in ("a", "b", "c"):
        d = tmp_path / "scenes" / sid
        d.mkdir(parents=True)
        (d / "spec.json").write_text(small_spec.to_json())
        compositor.bases.save(d / BASES_FILE)
    b = compositor.bases
    assert compositor.nbytes > sum(a.nbytes for a in (b.ambient, b.projector, b.position))  # counts the maps too
    items = SceneItems()
    items.root, items.cache_mb = tmp_path, 2.5 * compositor.nbytes / 2**20
    for sid in ("a", "b", "c"):
        items._compositor(sid)
    assert list(items._cache.items) == ["b", "c"] and items._cache.reads == 3
    assert items._compositor("b") is items._cache.items["b"] and items._cache.reads == 3  # a hit reads nothing
    big = SceneItems()
    big.root, big.cache_mb = tmp_path, 10 * compositor.nbytes / 2**20
    for sid in ("a", "b", "c"):
        big._compositor(sid)
    assert list(big._cache.items) == ["a", "b", "c"]


def test_footprint_prior_reads_the_added_light_from_the_detected_tag_centre(tmp_path):
    """Known answer (no training): with ``prior`` the centroid head starts from the analytic
    footprints, its decoder's correction at zero. A crop whose added-light channel is 0.8 on a
    60 px square shifted by (+7, +3) crop px (right, down) and 0 elsewhere: the highlight's
    footprint is sigmoid(12 (L - 0.45)) (TagPlaneNet.PRIOR_INIT), 0.985 on the square and
    0.0045 off it, so its centroid is the shift times 3600 (s_in - s_out) / (3600 s_in +
    22000 s_out) (the off-square pixels' own centroid is -3600 shift / 22000). The tag's
    footprint is the centred square of S / span px for each item's view, so its centroid is
    0 and its mass follows the view. Tolerance 1e-4 percent: float32 sums over 160^2 pixels."""
    from gen.core.errors import ProcamError
    from train.model import TagPlaneNet, check_checkpoint, footprint_displacement

    S = 160
    net = TagPlaneNet("resnet18", 7, "centroid", prior=True, spans=(2.0, 6.0)).eval()
    x = torch.rand(2, 7, S, S)
    x[:, 6] = 0.0
    x[:, 6, 50 + 3:110 + 3, 50 + 7:110 + 7] = 0.8
    with torch.no_grad():
        _, logits = net.maps(x, coarse=torch.tensor([False, True]))
    s_in, s_out = 1 / (1 + np.exp(-12 * (0.8 - 0.45))), 1 / (1 + np.exp(12 * 0.45))
    k = 3600 * (s_in - s_out) / (3600 * s_in + 22000 * s_out)
    want = np.array([7.0, -3.0]) * k / S * 100.0  # percent of the crop, y up
    np.testing.assert_allclose(footprint_displacement(logits).numpy(), [want, want], atol=1e-4)
    p = torch.sigmoid(logits[:, 1]).double()
    s6 = 1 / (1 + np.exp(-6.0))
    assert abs(p[0].sum().item() - (6400 * s6 + 19200 * (1 - s6))) < 0.05  # 80 px of 160: every pixel whole
    side = S / 6  # 26.7 px: the coarse view's tag, its rim pixels partly covered
    assert abs(p[1].sum().item() - p[0].sum().item()) > 1000 and p[1].sum().item() < side ** 2 + 4 * side + 25600 * 0.003
    # without the prior the same network is a plain centroid head, and a prior on the pooled head is refused
    with pytest.raises(ValueError, match="centroid head"):
        TagPlaneNet("resnet18", 7, "pooled", prior=True)
    meta = {"backbone": "resnet18", "dof": "xy", "axes": ["x", "y"], "label_scale": 1000.0, "input": "tagplane",
            "full_size": 700, "roi_size": 64, "roi_side_m": 0.25, "tp_size": 160, "tp_span": 2.0,
            "tp_coarse_span": 6.0, "in_channels": 6, "tp_head": "centroid", "tp_prior": True}
    ck = {"meta": meta, "model": {}, "optimizer": None, "scheduler": None, "epoch": 0, "step": 0, "best": 1.0}
    with pytest.raises(ProcamError, match="tp_prior needs"):
        check_checkpoint(ck, "--model", tmp_path / "x.pt")


def _drawn_pair(paper, tag_shift, centre, ink_gain, noise, rng, side=40.0):
    """A tag-plane crop pair (S, S, 6) uint8 drawn from the tag's own pattern: the tag moved
    by ``tag_shift`` px, paper 0.5 and ink 0.04 (linear) in the ambient, a square of ``side``
    px at ``centre`` (u, v) adding 0.4 on paper and ``ink_gain`` x 0.4 x 0.04 / 0.5 on ink
    (ink_gain 1: a matte tag, where the projector's light follows the albedo; 0: ink drowned
    under a glossy tag's reflection), Gaussian noise of ``noise`` (linear) on each frame."""
    from gen.core.camera_pipeline import linear_to_srgb
    from gen.core.squarefit import coverage, shift_pattern

    S = paper.shape[0]
    P = np.nan_to_num(shift_pattern(paper, *tag_shift), nan=1.0)
    albedo = 0.04 + (0.5 - 0.04) * P
    m = coverage(S, [centre[1]], side)[:, :1] * coverage(S, [centre[0]], side)[:, 0][None, :]
    lit = m * 0.4 * (P + ink_gain * (1.0 - P) * 0.04 / 0.5)
    amb = albedo + rng.normal(0.0, noise, (S, S))
    img = albedo + lit + rng.normal(0.0, noise, (S, S))
    to8 = lambda a: np.round(255.0 * linear_to_srgb(np.clip(a, 0.0, 1.0))).astype(np.uint8)
    return np.concatenate([np.repeat(to8(img)[..., None], 3, 2), np.repeat(to8(amb)[..., None], 3, 2)], axis=2)


@pytest.mark.parametrize("ink_gain", [1.0, 0.0])
def test_square_fit_finds_the_highlight_where_only_its_paper_shows(ink_gain):
    """Known answer on crops drawn from tag36h11's own cells (80 px, 2 tag sides: 40 px per
    side): the tag moved by (0.4, -0.3) px, the square at a known place. The fit's
    displacement (square centre minus fitted tag centre) is within 0.1 px of the truth: the fine
    grid is 1/8 px with a parabola, and with noise 0.005 per frame over some 1600 paper pixels
    the statistical error is a few hundredths of a pixel. With the ink drowned, the lit pixels'
    centroid (what a footprint reader returns) is over 1 px off, the square fit is not."""
    from gen.core.squarefit import added_difference, fit_square
    from gen.core.tagimage import tag_pattern

    S, span = 80, 2.0
    paper = tag_pattern("tag36h11", 0, span, S).paper
    rng = np.random.default_rng(3)
    for centre in [(40.0, 40.0), (41.3, 39.1), (37.7, 42.6)]:
        tag_shift = (0.4, -0.3)
        x6 = _drawn_pair(paper, tag_shift, centre, ink_gain, 0.005, rng)
        dI, luma = added_difference(x6)
        f = fit_square(dI, luma, paper, S / span)
        want = np.array([centre[0] - (S / 2 + tag_shift[0]), -(centre[1] - (S / 2 + tag_shift[1]))]) * span / S
        assert np.abs(f.displacement(S, span) - want).max() < 0.1 * span / S, (centre, f)
        assert np.hypot(f.tag_centre_px[0] - S / 2 - tag_shift[0], f.tag_centre_px[1] - S / 2 - tag_shift[1]) < 0.1
        if ink_gain == 0.0:
            w = np.clip(dI, 0, None) * (dI > 0.1)
            yy, xx = np.mgrid[0:S, 0:S] + 0.5
            lit_centroid = np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()
            assert np.hypot(*(lit_centroid - centre)) > 1.0
            assert f.gains[2] < 0.1 * f.gains[1]  # the fit says the ink shows nothing


def test_square_fit_leaves_out_clipped_pixels():
    """Known answer: a white margin (2.5 px wide here) clipped in both frames (sRGB 255, as a
    warm lamp's light clips red on some of the pseudo-real proxy's margins, docs/design.md
    "The square's side and clipped pixels") hides the edges of a square displaced 2 px onto
    it, so the added light there reads 0. Fitted over every pixel, the square is pulled back
    towards the tag by more than 0.5 px (the margin says "unlit"); over the readable pixels only
    (squarefit.readable) its edges are pinned by the matte ink border they cross, the side
    stays nominal (the hidden edge cannot move it: SIDE_TEST), and it lands within 0.15 px (the
    1/8 px grid and parabola, as above, with fewer pixels: some 40 border pixels per edge)."""
    from gen.core.squarefit import SIDE_STEPS, added_difference, fit_square, readable
    from gen.core.tagimage import tag_pattern

    S, span = 80, 2.0
    paper = tag_pattern("tag36h11", 0, span, S).paper
    t = (np.arange(S) + 0.5) / S * span - span / 2
    margin = np.isfinite(paper) & ~((np.abs(t)[:, None] < 0.5) & (np.abs(t)[None, :] < 0.5))
    rng = np.random.default_rng(5)
    for centre in [(42.0, 38.0), (38.0, 41.0)]:
        x6 = _drawn_pair(paper, (0.0, 0.0), centre, 1.0, 0.005, rng)
        x6[margin] = 255
        dI, luma = added_difference(x6)
        want = np.array([centre[0] - S / 2, -(centre[1] - S / 2)]) * span / S
        every = fit_square(dI, luma, paper, S / span).displacement(S, span)
        ok = readable(x6[..., :3])
        assert not ok[margin].any() and ok[~margin].all()
        kept = fit_square(dI, luma, paper, S / span, ok, sides=SIDE_STEPS).displacement(S, span)
        assert np.abs(every - want).max() > 0.5 * span / S, (centre, every, want)
        assert np.abs(kept - want).max() < 0.15 * span / S, (centre, kept, want)


def test_square_fit_takes_the_side_the_projector_shows():
    """Known answer: a projector's response shrinks the lit square (its gamma darkens the
    blurred rim; on the pseudo-real proxy 2-3 px of 80), drawn here as a square 1 px short of
    the nominal 40 px, displaced (1.5, -1.0) px. Its edge over the white margin shows 12 times
    more than the one over the matte ink, so with the side held nominal the fit lines up the
    margin's edge and reads the centre about half the shortfall (0.5 px) towards that side: over
    0.3 px off. With the side searched (SIDE_STEPS, 0.25 px here) it takes 39 px
    within a step and lands within 0.15 px (the grid and parabola, as above)."""
    from gen.core.squarefit import SIDE_STEPS, added_difference, fit_square_centre, fit_tag_shift, shift_pattern
    from gen.core.tagimage import tag_pattern

    S, span = 80, 2.0
    paper = tag_pattern("tag36h11", 0, span, S).paper
    rng = np.random.default_rng(11)
    centre = (41.5, 41.0)
    x6 = _drawn_pair(paper, (0.0, 0.0), centre, 1.0, 0.005, rng, side=39.0)
    dI, luma = added_difference(x6)
    pat = shift_pattern(paper, *fit_tag_shift(luma, paper))
    held = fit_square_centre(dI, pat, S / span)  # the square check's reader: the nominal side
    free = fit_square_centre(dI, pat, S / span, sides=SIDE_STEPS)
    assert held[3] == (40.0, 40.0)
    assert np.abs(np.subtract(held[0], centre)).max() > 0.3, held
    assert np.abs(np.subtract(free[0], centre)).max() < 0.15, free
    assert np.abs(np.subtract(free[3], 39.0)).max() <= 0.25 + 1e-9, free


def test_read_square_readers():
    """The check's two readers on the known answer above (a square 1 px short of 40 px,
    displaced (1.5, -1.0) px): ``nominal`` reads it over 0.3 px off, ``side`` within 0.15 px
    (the same bounds and reasons as the fits they call); an unknown reader is a one-line
    error naming the flag."""
    from gen.core.errors import ProcamError
    from gen.core.squarefit import read_square
    from gen.core.tagimage import tag_pattern

    S, span = 80, 2.0
    paper = tag_pattern("tag36h11", 0, span, S).paper
    centre = (41.5, 41.0)
    x6 = _drawn_pair(paper, (0.0, 0.0), centre, 1.0, 0.005, np.random.default_rng(11), side=39.0)
    want = np.array([centre[0] - S / 2, -(centre[1] - S / 2)]) * span / S
    px = S / span  # crop px per tag side
    assert np.abs(read_square(x6, paper, span, 1.0, reader="nominal") - want).max() * px > 0.3
    assert np.abs(read_square(x6, paper, span, 1.0, reader="side") - want).max() * px < 0.15
    with pytest.raises(ProcamError, match="--square-reader"):
        read_square(x6, paper, span, 1.0, reader="widest")


def test_model_policy_square_check_takes_the_fit_where_the_network_is_far_off(small_spec, compositor, tmp_path):
    """Through the real Predictor and policy, on a composited frame (320², tag about 65 px)
    with the highlight at a known offset: a network fixed at (10, -5) mm is 11 mm from the
    square fit, so with the check at 1 mm the policy steps by the fit's reading, with either
    reader (within 0.6 mm of the true displacement, 0.27 mm measured with both: the searched
    side stays nominal on this render, SIDE_TEST; a fifth of a crop pixel at this
    checkpoint's 32 px per tag side, about the fit's bias where the highlight's edges meet the
    ink's, 0.2-0.8 mm on default.toml's renders) and its expected error is at least the 11 mm
    gap, which the sigma gate refuses; a network that agrees with the fit within 1 mm keeps its
    own reading and its own sigma (2 mm)."""
    from eval.policies import ModelPolicy
    from gen.core.geometry import correction_from_displacement
    from gen.core.squarefit import SQUARE_READERS
    from train.predict import Predictor

    T_b = geo.apply_offset(small_spec.projector.T, np.array([0.002, -0.001]))
    img, amb = _frame_pair(small_spec, compositor, T_b)
    ctx = dataclasses.replace(_ctx(small_spec, T_b), image=img, ambient=amb)
    d_true = highlight_displacement(highlight_corners_px(small_spec, T_b), tag_corners_px(small_spec),
                                    small_spec.tag.size_m)
    J = lambda d: correction_from_displacement(np.asarray(d), small_spec.T_cam_from_tag, T_b, "xy")
    far = Predictor(_constant_tagplane_checkpoint(tmp_path / "far.pt", [5.0, -2.5, 9.0, 0.0]))
    off = ModelPolicy(far)
    np.testing.assert_allclose(off(ctx), J([0.010, -0.005]), atol=1e-9)
    for reader in SQUARE_READERS:  # either fit the check may read with
        on = ModelPolicy(far, square_check_m=1e-3, square_reader=reader)
        c = on(ctx)
        d_read = np.linalg.lstsq(np.c_[J([1.0, 0.0]), J([0.0, 1.0])], c, rcond=None)[0]  # J is linear in d
        print(f"square check's reading ({reader}) vs truth: {1e3 * np.hypot(*(d_read - d_true)):.3f} mm")
        assert np.hypot(*(d_read - d_true)) < 6e-4, (reader, d_read, d_true)
        assert on.last_sigma_m > 0.010
    near_pct = d_true / small_spec.tag.size_m / 2.0 * 100.0  # percent of the 2-tag-side crop
    near = ModelPolicy(Predictor(_constant_tagplane_checkpoint(tmp_path / "near.pt", [*near_pct, 9.0, 0.0])),
                       square_check_m=1e-3)
    np.testing.assert_allclose(near(ctx), J(d_true), atol=1e-9)
    assert abs(near.last_sigma_m - 0.002) < 1e-9
