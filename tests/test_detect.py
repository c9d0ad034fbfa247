"""Tag detection a rig would get (gen.core.detect.find_tag) and refused scene geometry."""
import dataclasses

import numpy as np
import pytest

from gen.config import load_config, override, scene_from_config
from gen.core.errors import ProcamError

from conftest import DEFAULT_CONFIG, ROOT, run_cli


def test_find_tag_in_dim_far_rooms_with_small_tags():
    """Scenes of configs/far_dim.toml (light level 0.3-1.6, camera 0.85-1.5 m, tags
    0.06-0.16 m) at 560 px (the smallest tags span about 22 px, under 3 px a cell), 8 samples:
    find_tag finds the tag in every one of 10 scenes, with corners within 1.5 px of the true
    projection (ECC's error at these sizes and noise levels: measured up to ~0.6 px at 700
    px; the bound allows for the smaller tags). The plain detector on the same frames is
    printed beside it; benchmarks/detection.py measures both rates at full size. Below
    about 2.5 px a cell, in the darkest rooms, a tag can be truly unreadable (seen at 480 px:
    a 0.06 m tag at 1.47 m, light level 0.37): such a trial is a tag miss."""
    from eval.closed_loop import trial_rng
    from eval.rig import SimRig
    from gen.core.detect import detect_tags, find_tag
    from gen.core.pattern import tag_corners_px
    from gen.randomize import sample_config
    from gen.render import FrameRenderer

    cfg = override(load_config(ROOT / "configs" / "far_dim.toml"), width=560, height=560, samples=8)
    old = new = 0
    for i in range(10):
        spec, pipe, _ = sample_config(cfg, trial_rng(123, i))
        fr = FrameRenderer(spec, cfg.render, "transport")
        black = np.zeros((spec.projector.height, spec.projector.width, 3), np.float32)
        amb = SimRig(spec, fr, pipe, np.random.default_rng(i)).project_capture(black)
        old += any(d.tag_id == spec.tag.tag_id for d in detect_tags(amb, spec.tag.family))
        c = find_tag(amb, spec.tag.family, spec.tag.tag_id)
        assert c is not None, (i, spec.tag.size_m, float(amb.mean()))
        err = np.abs(c - tag_corners_px(spec)).max()
        assert err < 1.5, (i, err)
        new += 1
    print(f"plain detector {old}/10, find_tag {new}/10")


def test_tag_marker_is_one_bit_pattern_at_every_scale_and_decodes_to_its_id():
    """gen.core.tagimage.tag_marker, the bit pattern the texture, ECC's template and the
    tag-plane input share: at p px a cell it is the 1-px-a-cell pattern blown up exactly
    (np.kron), its one-cell border is all ink, and OpenCV's detector reads it back as its
    own id (the decoder is the independent check that the pattern is the dictionary's)."""
    import cv2

    from gen.core.tagimage import CELLS, tag_marker

    for tag_id in (0, 7, 586):
        one = tag_marker("tag36h11", tag_id)
        assert one.shape == (CELLS["tag36h11"],) * 2 and set(np.unique(one)) <= {0, 255}
        assert not one[0].any() and not one[-1].any() and not one[:, 0].any() and not one[:, -1].any()
        for ppc in (3, 10):
            np.testing.assert_array_equal(tag_marker("tag36h11", tag_id, ppc), np.kron(one, np.ones((ppc, ppc), np.uint8)))
        img = np.pad(tag_marker("tag36h11", tag_id, 10), 20, constant_values=255)
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11))
        _, ids, _ = det.detectMarkers(img)
        assert ids is not None and ids.ravel().tolist() == [tag_id]


def _glossy_tag_frame(spot: float):
    """(frame, ambient) sRGB uint8 400 x 360, the tag-plane position (tx, ty) of each pixel
    (tag sides, x right, y up) and the true corners: tag36h11 id 7 seen through a homography
    (about 14 px a cell), 4 x 4 supersampled; room light 0.2 on paper (albedo 0.8), ink (0.1,
    one cell of white margin) and table (0.4); a red projector square adding 0.4 x albedo over
    |x|, |y| <= 0.55 tag sides (its edges on the margin); a lamp's mirror image, a Gaussian of
    peak ``spot`` (linear, sigma 0.15 tag side) at (0.4, 0.1), added alike to both frames."""
    import cv2

    from gen.core.camera_pipeline import linear_to_srgb, to_u8
    from gen.core.tagimage import tag_marker

    corners = np.array([[150.0, 120.0], [262.0, 131.0], [255.0, 236.0], [142.0, 228.0]])
    sq = np.float32([[-0.5, 0.5], [0.5, 0.5], [0.5, -0.5], [-0.5, -0.5]])
    Hinv = np.linalg.inv(cv2.getPerspectiveTransform(sq, corners.astype(np.float32)).astype(float))
    bits = tag_marker("tag36h11", 7) > 127
    yy, xx = np.mgrid[0:360, 0:400].astype(float)

    def plane(px, py):
        q = Hinv @ np.stack([px.ravel(), py.ravel(), np.ones(px.size)])
        return (q[0] / q[2]).reshape(px.shape), (q[1] / q[2]).reshape(px.shape)

    alb, lit, sub = np.zeros_like(xx), np.zeros_like(xx), 4
    for k in range(sub * sub):
        tx, ty = plane(xx + (k % sub + 0.5) / sub - 0.5, yy + (k // sub + 0.5) / sub - 0.5)
        col, row = np.floor((tx + 0.5) * 8).astype(int), np.floor((0.5 - ty) * 8).astype(int)
        inside = (col >= 0) & (col < 8) & (row >= 0) & (row < 8)
        paper = np.where(inside, bits[row.clip(0, 7), col.clip(0, 7)], True)
        on_tag = (np.abs(tx) <= 0.625) & (np.abs(ty) <= 0.625)
        alb += np.where(on_tag, np.where(paper, 0.8, 0.1), 0.4) / sub**2
        lit += ((np.abs(tx) <= 0.55) & (np.abs(ty) <= 0.55)) / sub**2
    tx, ty = plane(xx, yy)
    amb = (alb * 0.2 + spot * np.exp(-0.5 * ((tx - 0.4) ** 2 + (ty - 0.1) ** 2) / 0.15**2))[..., None] * np.ones(3)
    frame = amb + (alb * 0.4 * lit)[..., None] * np.array([1.0, 0.0, 0.0])
    return to_u8(linear_to_srgb(frame)), to_u8(linear_to_srgb(amb)), (tx, ty), corners


def test_geometric_reads_the_ambient_under_a_lamps_reflection_as_the_tags_own_level():
    """gen.core.detect.specular_free_ambient_frame, the tag-plane model's specular clamp laid
    on the frame for the geometric baseline's ratio (redness). Known answers on a synthetic
    glossy tag: with no reflection the ambient comes back bit for bit; beyond the pattern's
    known area (half a cell of margin, plus 1.5 px for the nearest-pixel warp) it is unchanged
    under the reflection too; deep inside ink and paper cells (0.3 cell plus 1.5 px from any
    edge) it is at most 1.5x the cell kind's unreflected level, 0.02 and 0.16 (+ 5 % for the
    8-bit rounding of 0.02 in sRGB: one level there is 0.0012), where the reflection raised
    it above 0.12 and 0.3 (on 60 and 7 pixels). What it buys: with the highlight's edge under the reflection the
    worst corner found is 0.90 px off with the plain ratio and 0.46 px with the clamp (the 1.5x
    allowance leaves the plateau there at 2/3 of its unreflected value, so the half-level edge
    sits about a quarter pixel in); asserted as under 0.6 px against over 0.75. With no
    reflection the worst corner is 0.16 px off either way (the contour's 1/8 px grid and the
    sides' line fits)."""
    from gen.core.camera_pipeline import srgb_to_linear
    from gen.core.detect import highlight_corners, specular_free_ambient_frame

    img0, amb0, _, corners = _glossy_tag_frame(0.0)
    a0 = srgb_to_linear(amb0)
    np.testing.assert_array_equal(specular_free_ambient_frame(a0, corners, "tag36h11", 7), a0)
    img, amb, (tx, ty), _ = _glossy_tag_frame(0.4)
    a = srgb_to_linear(amb)
    lvl = specular_free_ambient_frame(a, corners, "tag36h11", 7)
    px = 1.0 / 112  # a frame pixel in tag sides (the tag spans about 112 px)
    far = np.maximum(np.abs(tx), np.abs(ty)) > 0.5625 + 1.5 * px
    np.testing.assert_array_equal(lvl[far], a[far])
    u, v = (tx + 0.5) * 8, (0.5 - ty) * 8  # cell coordinates
    deep = (np.abs(u - np.floor(u) - 0.5) < 0.5 - 0.3 - 1.5 * 8 * px) & (np.abs(v - np.floor(v) - 0.5) < 0.5 - 0.3 - 1.5 * 8 * px)
    from gen.core.tagimage import tag_marker

    bits = tag_marker("tag36h11", 7) > 127
    inside = (u >= 0) & (u < 8) & (v >= 0) & (v < 8)
    paper = bits[np.floor(v).astype(int).clip(0, 7), np.floor(u).astype(int).clip(0, 7)]
    ink_core, paper_core = deep & inside & ~paper, deep & inside & paper
    hot = a[..., 0] > 0.1 + 0.02
    assert (ink_core & hot).sum() > 20 and (paper_core & (a[..., 0] > 0.3)).sum() >= 5  # not vacuous
    assert lvl[ink_core].max() <= 1.5 * 0.02 * 1.05 and lvl[paper_core].max() <= 1.5 * 0.16 * 1.05
    truth = np.array([[-0.55, 0.55], [0.55, 0.55], [0.55, -0.55], [-0.55, -0.55]])
    import cv2

    H = cv2.getPerspectiveTransform(np.float32([[-0.5, 0.5], [0.5, 0.5], [0.5, -0.5], [-0.5, -0.5]]),
                                    corners.astype(np.float32))
    truth = cv2.perspectiveTransform(truth[None].astype(np.float32), H)[0]
    plain = highlight_corners(img, corners, (1.0, 0.0, 0.0), ambient_rgb_u8=amb)
    clamped = highlight_corners(img, corners, (1.0, 0.0, 0.0), ambient_rgb_u8=amb, ambient_level=lvl)
    e_plain, e_clamp = (float(np.abs(c - truth).max()) for c in (plain, clamped))
    assert e_clamp < 0.6 < 0.75 < e_plain, (e_clamp, e_plain)


def test_find_tag_maps_scaled_corners_back_to_pixel_centres():
    """Corners found on a 2x-upscaled frame map back with (x + 0.5) / 2 - 0.5: on a clean
    synthetic tag the scaled search and the direct one agree within 0.1 px."""
    import cv2

    from gen.core.detect import _detect, find_tag
    from gen.core.tagimage import aruco_dictionary

    marker = cv2.aruco.generateImageMarker(aruco_dictionary("tag36h11"), 5, 80, borderBits=1)
    img = np.full((200, 200), 255, np.uint8)
    img[60:140, 50:130] = marker
    rgb = np.repeat(img[..., None], 3, axis=2)
    direct = find_tag(rgb, "tag36h11", 5, ecc=False)
    big = cv2.resize(img, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
    (d,) = [d for d in _detect(big, "tag36h11", "apriltag") if d.tag_id == 5]
    assert np.abs((d.corners_px + 0.5) / 2 - 0.5 - direct).max() < 0.1


def test_devices_below_the_table_or_occluded_are_refused(tmp_path):
    """A camera under the table, a projector behind the tag's plane, or a distractor standing
    between the camera and the tag: exit 2, one line naming the field, nothing written."""
    cfg = load_config(DEFAULT_CONFIG)
    with pytest.raises(ProcamError) as e:
        scene_from_config(dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, position=(0.0, 0.55, -0.85))))
    assert e.value.field == "camera.position" and "below the table" in str(e.value)
    with pytest.raises(ProcamError) as e:
        scene_from_config(dataclasses.replace(cfg, projector=dataclasses.replace(cfg.projector, position=(0.3, -0.5, -0.02))))
    assert e.value.field == "projector.position"
    from gen.core.spec import DistractorSpec

    # a 0.2 m box halfway along the camera's line of sight to the tag
    mid = np.asarray(cfg.camera.position) * 0.5
    box = DistractorSpec(shape="cube", position=(float(mid[0]), float(mid[1]), 0.0), size_m=0.2, height_m=float(mid[2]) + 0.1)
    with pytest.raises(ProcamError) as e:
        scene_from_config(dataclasses.replace(cfg, distractors=(box,)))
    assert e.value.field == "camera" and "distractors[0]" in str(e.value)
    # the same box moved aside does not block
    aside = dataclasses.replace(box, position=(0.45, 0.3, 0.0), size_m=0.05, height_m=0.05)
    scene_from_config(dataclasses.replace(cfg, distractors=(aside,)))

    below = tmp_path / "below.toml"
    below.write_text(f'extends = "{DEFAULT_CONFIG}"\n[camera]\nposition = [0.0, 0.55, -0.85]\n')
    r = run_cli("render-frame", "--config", below, "--out", tmp_path / "o", "--width", "64", "--height", "64")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "camera.position" in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


def test_non_finite_numbers_are_refused(tmp_path):
    """NaN or infinity on the command line or in a config: exit 2, one line naming the flag
    or key, nothing written."""
    r = run_cli("render-frame", "--config", DEFAULT_CONFIG, "--offset", "nan", "0", "--out", tmp_path / "o")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--offset" in r.stderr, r.stderr
    r = run_cli("eval", "--config", DEFAULT_CONFIG, "--policy", "oracle", "--step", "inf", "--out", tmp_path / "e")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--step" in r.stderr, r.stderr
    for key, val in (("[projector]\npower_w", "nan"), ("[tag]\nsize_m", "inf"), ("[camera]\nposition", "[0.0, -0.55, nan]")):
        bad = tmp_path / "bad.toml"
        bad.write_text(f'extends = "{DEFAULT_CONFIG}"\n{key} = {val}\n')
        r = run_cli("gen", "--config", bad, "--out", tmp_path / "d", "--sequences", "1")
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert key.split("\n")[1] in r.stderr and "finite" in r.stderr, r.stderr
    assert not (tmp_path / "o").exists() and not (tmp_path / "e").exists() and not (tmp_path / "d").exists()


def _glossy_tag(glare_amp: float, gx: float, gy: float, seed: int = 0, blur: float = 0.8, falloff: float = 0.0,
                sigma: float = 5.0, tint: tuple[float, float, float] = (1.0, 1.0, 1.0), level: float = 1.0,
                camera=None, frames: int = 1):
    """A synthetic linear-light tag (0.55 white, 0.04 ink, on a 0.15 table) in a 240 px
    frame under a known homography, 8x supersampled (so its edges are box-filtered like a
    pixel), blurred by sigma ``blur`` px, lit with a gain of 1 + ``falloff`` * x / (the tag's
    side) (x from the tag's centre: a lamp off to one side) and by ``level`` (all the diffuse
    light), with a Gaussian reflection (sigma ``sigma`` px; ``glare_amp`` in linear units,
    times ``tint`` per channel: the lamp's colour) at (gx, gy) and sensor noise 0.004, or
    ``camera`` (a CameraPipeline: its noise, ``frames`` of it averaged by camera_pipeline.capture);
    returns (sRGB uint8 (240, 240, 3), true corners (4, 2) px)."""
    import cv2

    from gen.core.camera_pipeline import linear_to_srgb_u8
    from gen.core.tagimage import aruco_dictionary

    ss, n, m = 8, 240, 40
    marker = cv2.aruco.generateImageMarker(aruco_dictionary("tag36h11"), 3, 400, borderBits=1) / 255.0
    paper = np.pad(marker, m, constant_values=1.0).astype(np.float32)
    src = np.array([[m, m], [m + 400, m], [m + 400, m + 400], [m, m + 400]], np.float32) - 0.5
    corners = np.array([[62.3, 58.1], [171.7, 64.9], [176.2, 170.4], [57.9, 166.8]], np.float32)
    H = cv2.getPerspectiveTransform(src, (corners + 0.5) * ss - 0.5)
    big = cv2.warpPerspective(paper * 0.55 + 0.04, H, (n * ss, n * ss), flags=cv2.INTER_LINEAR, borderValue=-1)
    lin = cv2.resize(np.where(big < 0, 0.15, big), (n, n), interpolation=cv2.INTER_AREA)
    lin = cv2.GaussianBlur(lin, (0, 0), blur)
    yy, xx = np.mgrid[0:n, 0:n]
    side = float(np.mean(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))
    lin = level * lin * (1.0 + falloff * (xx - corners[:, 0].mean()) / side)
    bump = glare_amp * np.exp(-((xx - gx) ** 2 + (yy - gy) ** 2) / (2 * sigma ** 2))
    lin = lin[..., None] + bump[..., None] * np.asarray(tint)
    if camera is not None:
        from gen.core.camera_pipeline import capture

        return capture(lin.astype(np.float32), camera, np.random.default_rng(seed), frames), corners
    lin = lin + np.random.default_rng(seed).normal(0, 0.004, lin.shape)
    rgb = linear_to_srgb_u8(np.clip(lin, 0, 1).astype(np.float32))
    return rgb, corners


@pytest.mark.parametrize("glare", [(0.8, 70, 64), (0.8, 118, 62), (1.5, 100, 110), (0.4, 65, 110)])
def test_ecc_aligns_a_glossy_tag_around_its_reflection(glare):
    """A lamp's reflection on a glossy tag drags the detector's corners and plain ECC (the
    reflection is brighter than the paper, or lights up ink): measured 0.1-1.7 px here.
    ECC without the glare pixels (gen.core.detect.glare_mask) lands within 0.1 px of the
    true corners: the clean tag's ECC error here is about 0.01 px, and a reflection over
    an edge hides a few of its pixels, so 0.1 px is the bound (measured at most 0.05).
    The same tag without the reflection takes the plain path (no mask) with the same corners."""
    from gen.core import detect as D

    rgb, truth = _glossy_tag(*glare)
    (det,) = [d for d in D.detect_tags(rgb, "tag36h11") if d.tag_id == 3]
    masked = D.refine_corners_ecc(rgb, det)
    assert np.abs(masked - truth).max() < 0.1
    plain = D.refine_corners_ecc(rgb, det, mask_glare=False, image_model=False)
    assert np.abs(plain - truth).max() > 0.1  # the reflection is a real error for plain ECC
    clean, truth = _glossy_tag(0.0, 0, 0)
    (det,) = [d for d in D.detect_tags(clean, "tag36h11") if d.tag_id == 3]
    c = D.refine_corners_ecc(clean, det)
    assert np.abs(c - truth).max() < 0.05
    assert np.array_equal(D.refine_corners_ecc(clean, det, mask_glare=False), c)


@pytest.mark.parametrize("level,sigma,amp", [(0.3, 20.0, 0.5), (0.5, 20.0, 0.8), (0.3, 16.0, 0.8)])
def test_find_tag_reads_a_tag_under_a_coloured_reflection(level, sigma, amp):
    """A warm lamp's broad reflection (linear RGB (1, 0.6, 0.1) times ``amp``, a Gaussian of
    σ 16-20 px over the centre of a 110 px tag lit to 0.3-0.5 of the usual diffuse level; no
    channel clips) drowns the code in the luma: every luma pass of find_tag misses it (the
    pseudo-real proxy's trials 12 and 19 of seed 100 are such tags). The blue channel carries
    a tenth of the reflection and still shows the code, so find_tag's channel passes find it.
    Its corners, refined by ECC on the luma with the glare mask, were measured 0.05-0.14 px
    from the truth over noise seeds 0-2 (the blue channel's own detector corners 0.08-0.14
    px); the bound is 0.2 px."""
    from gen.core import detect as D

    rgb, truth = _glossy_tag(amp, 117, 112, 0, sigma=sigma, tint=(1.0, 0.6, 0.1), level=level)
    assert D.find_tag(rgb, "tag36h11", 3, ecc=False, channels=False) is None  # the luma alone misses it
    c = D.find_tag(rgb, "tag36h11", 3)
    assert c is not None and np.abs(c - truth).max() < 0.2


def test_import_reads_a_tag_found_only_in_a_colour_channel():
    """`procam import-real` finds a sequence's tag with the rig's detector: a tag under a warm
    reflection that the luma misses (the first case of the test above) imports with the
    corners find_tag gives (0.05-0.14 px from the truth there; bound 0.2 px), and a frame
    without the tag is still refused with the sequence's name."""
    from gen.core import detect as D
    from gen.core.errors import ProcamError
    from gen.sim2real.capture import Capture, sequence_tag_corners

    rgb, truth = _glossy_tag(0.5, 117, 112, 0, sigma=20.0, tint=(1.0, 0.6, 0.1), level=0.3)
    assert D.find_tag(rgb, "tag36h11", 3, ecc=False, channels=False) is None
    cap = Capture(camera_size=(240, 240), K_cam=np.eye(3), dist_cam=np.zeros(5), proj_size=(64, 64),
                  K_proj=np.eye(3), T_proj_from_cam=np.eye(4), tag_family="tag36h11", tag_id=3,
                  tag_size_m=0.1, highlight_size_m=0.1, highlight_color=(1.0, 0.0, 0.0), dof="xy", proxy=True)
    c = sequence_tag_corners([rgb], cap, "sequence 's005'")
    assert np.abs(c - truth).max() < 0.2
    with pytest.raises(ProcamError, match="s005"):
        sequence_tag_corners([np.full_like(rgb, 128)], cap, "sequence 's005'")


@pytest.mark.parametrize("k", [0.5, 2.0, 3.0])
def test_ecc_recovers_detector_corners_off_by_more_than_a_pixel(k):
    """On a dark, noisy frame the detector's own corners can be more than a pixel off (1.17 px
    on a pseudo-real ambient frame of seed 100), and an ECC that may move them by at most
    1 px (the previous release) kept them as found. The cap is now a quarter of a cell
    (3.4 px on this 110 px tag): detector corners k px off converge to the same alignment as
    from the true ones (within 0.02 px of the truth; the clean tag's ECC error here is about
    0.005-0.01 px), and a 1 px cap returns them unchanged beyond 1 px."""
    from gen.core import detect as D

    rgb, truth = _glossy_tag(0.0, 0, 0)
    off = np.array([[1.5, -0.8], [-1.2, 1.4], [0.9, 1.6], [-1.6, -1.1]]) / 1.6  # worst corner 1 px
    start = D.Detection(3, truth + k * off)
    assert np.abs(D.refine_corners_ecc(rgb, start) - truth).max() < 0.02
    capped = D.refine_corners_ecc(rgb, start, max_shift_px=1.0)
    if k > 1:
        assert np.array_equal(capped, start.corners_px)


@pytest.mark.parametrize("blur,falloff", [(1.2, 0.0), (0.5, 0.3), (1.2, 0.3), (0.8, -0.4)])
def test_ecc_image_model_removes_the_blur_and_light_falloff_bias(blur, falloff):
    """Plain ECC (a sharp template, one gain and offset over the tag) is biased on a blurred,
    unevenly lit tag. On this 110 px tag it was measured at -2.1 to -2.5e-4 of the side under
    a blur of σ 1.2 px, which is +0.3 mm of depth at 1.3 m and grows as 1/side². Under a light
    fall-off of 30-40 % across the tag a corner was 0.3-0.45 px off, towards the dark side.
    The default ECC fits the light (affine gain and offset) and the blur (σ by its
    correlation), and lands within 0.03 px and 0.6e-4 of the side. It was measured at most
    0.014 px and 0.3e-4 over noise seeds 0-2. The bounds are twice that, and are still far
    below the plain fit's bias. Sensor noise alone leaves 0.005-0.01 px here (the glossy test's clean tag)."""
    from gen.core import detect as D

    def side(c):
        return float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))

    rgb, truth = _glossy_tag(0.0, 0, 0, blur=blur, falloff=falloff)
    (det,) = [d for d in D.detect_tags(rgb, "tag36h11") if d.tag_id == 3]
    fitted = D.refine_corners_ecc(rgb, det)
    assert np.abs(fitted - truth).max() < 0.03
    assert abs(side(fitted) / side(truth) - 1) < 0.6e-4
    plain = D.refine_corners_ecc(rgb, det, image_model=False)
    if falloff:
        assert np.abs(plain - truth).max() > 0.25  # the dark side pulls the plain fit
    else:
        assert side(plain) / side(truth) - 1 < -1.5e-4  # blur shrinks the plain fit


#: The pseudo-real proxy's sensor noise (configs/pseudo_real.toml: shot 0.006-0.01, read 0.008-0.012).
PROXY_NOISE = dict(shot_noise=0.008, read_noise=0.010)


@pytest.mark.parametrize("frames", [1, 8])
def test_unbiased_linear_reads_a_noisy_dark_level_as_its_light(frames):
    """Known answer: a uniform patch of true linear level x through the camera pipeline (the
    proxy's noise, clipped at black, 8-bit sRGB, ``frames`` averaged) reads x on average through
    gen.core.detect.unbiased_linear, at every level from black to 0.3. Measured within 1.2e-4;
    the bound 3e-4 is the patch mean's own scatter (std about 4e-5 over 120 000 values) plus
    the table's normal approximation of an 8-frame mean. The plain linearisation reads the
    dark levels 2-4e-3 too bright (the clip), which the bound 1.5e-3 separates."""
    from gen.core import detect as D
    from gen.core.camera_pipeline import CameraPipeline, capture, srgb_to_linear

    cam = CameraPipeline(**PROXY_NOISE)
    noise = D.SensorNoise(cam.shot_noise, cam.read_noise, frames)
    for i, x in enumerate((0.0, 0.002, 0.01, 0.05, 0.3)):
        img = capture(np.full((200, 200, 3), x, np.float32), cam, np.random.default_rng(i), frames)
        assert abs(float(D.unbiased_linear(img, noise).mean()) - x) < 3e-4, (x, frames)
        if x <= 0.002:
            assert float(srgb_to_linear(img).mean()) - x > 1.5e-3, (x, frames)
    assert np.array_equal(D.unbiased_linear(img, None), srgb_to_linear(img))


def test_the_noise_model_removes_a_dark_tags_size_bias():
    """A tag whose paper is at 0.055 of full scale (the proxy's dark ambient frames: a camera
    metered for the projector's highlight) under the proxy's noise, 8 frames averaged: the
    clip at black lifts the ink's mean more than the edge's, so the plain fit sees the black
    square 8.4-9.3e-4 of its side larger (noise seeds 0-2): 0.8 mm of depth at 0.9 m, which
    δz·b/Z carries into the closed loop's final error. With the camera's noise
    model (SensorNoise, frames 8) the same fit was measured at +0.7 to +1.4e-4; the bound is
    3e-4, and the plain fit's bias stays above 6e-4."""
    from gen.core import detect as D
    from gen.core.camera_pipeline import CameraPipeline

    def side(c):
        return float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))

    cam = CameraPipeline(**PROXY_NOISE)
    noise = D.SensorNoise(cam.shot_noise, cam.read_noise, 8)
    for seed in (0, 1):
        rgb, truth = _glossy_tag(0.0, 0, 0, seed, blur=1.0, level=0.1, camera=cam, frames=8)
        (det,) = [d for d in D.detect_tags(rgb, "tag36h11") if d.tag_id == 3]
        plain = D.refine_corners_ecc(rgb, det)
        fitted = D.refine_corners_ecc(rgb, det, noise=noise)
        assert side(plain) / side(truth) - 1 > 6e-4, seed
        assert abs(side(fitted) / side(truth) - 1) < 3e-4, seed


def test_tag_depth_error_sign_and_size(small_spec):
    """gen.core.detect.tag_depth_error: the true corners give δz ≈ 0; corners shrunk about
    their centre by a fraction ε make the tag look smaller, so farther (+), by about ε·Z
    (a tag's depth is its apparent size: Z ∝ 1/side); b/Z is the baseline over the distance."""
    from gen.core.detect import tag_depth_error
    from gen.core.geometry import proj_center_in_cam
    from gen.core.pattern import tag_corners_px

    c = tag_corners_px(small_spec)
    Z = float(np.linalg.norm(small_spec.T_cam_from_tag[:3, 3]))
    dz0, b_over_z = tag_depth_error(c, small_spec)
    assert abs(dz0) < 1e-6  # exact corners: IPPE recovers the pose to rounding
    assert b_over_z == pytest.approx(np.linalg.norm(proj_center_in_cam(small_spec.projector.T)) / Z)
    eps = 1e-3
    centre = c.mean(axis=0)
    dz, _ = tag_depth_error(centre + (c - centre) * (1 - eps), small_spec)
    assert dz > 0
    # Measured 1.000 of ε·Z (33 degrees of tilt at this camera). 2 %: the shrink is about the
    # corners' mean, not the tag's perspective centre, which moves the pose a little besides.
    assert dz == pytest.approx(eps * Z, rel=0.02)


def test_flat_field_frame_is_the_projectors_light_alone():
    """Known answer: with the ambient A (a tag under a lamp's bright reflection) and the flat
    frame A + 0.5·albedo (the projector's white, in linear light), flat_field_frame is the
    albedo alone, scaled so its 99.5th percentile is 0.5 (headroom: the paper must not clip):
    the reflection is gone. Tolerance:
    both frames are 8-bit sRGB, whose step is at most 1/255 of full scale near white and
    smaller below, so 0.02 of the albedo's scale."""
    from gen.core.camera_pipeline import linear_to_srgb_u8, srgb_to_linear
    from gen.core import detect as D

    yy, xx = np.mgrid[0:120, 0:160]
    albedo = np.where((xx // 20 + yy // 20) % 2 == 0, 0.8, 0.1)[..., None] * np.ones(3)
    glare = 0.4 * np.exp(-((xx - 90) ** 2 + (yy - 50) ** 2) / (2 * 15.0**2))[..., None]
    amb_lin = 0.1 * albedo + glare
    amb = linear_to_srgb_u8(amb_lin.astype(np.float32))
    flat = linear_to_srgb_u8((srgb_to_linear(amb) + 0.5 * albedo).astype(np.float32))
    lit = srgb_to_linear(D.flat_field_frame(flat, amb))
    want = 0.5 * albedo / np.quantile(albedo, 0.995)
    assert np.abs(lit - want).max() < 0.02
    assert lit.max() < 0.6  # no pixel clips: a clipped paper moved the corners 0.2 px (the earlier scaling)


def test_find_tag_checked_takes_the_lit_frames_corners_where_the_ambients_disagree():
    """The tag is found in the ambient frame and again in the projector's light alone
    (gen.core.detect.find_tag_checked). Known answers on the synthetic tag of the tests above
    (its ECC corners within 0.05 px of the truth):
    - the ambient's corners agree with the lit frame's: the ambient's, exactly;
    - the ambient's tag lies 2 px to the right of where the lit frame shows it (what a lamp's
      reflection that drags its corners does; FLAT_CHECK_PX is 1 px): the lit frame's, within
      0.1 px of the truth (the lit frame is a difference of two noisy frames);
    - the ambient shows no tag: the lit frame's; no flat frame, or a check of 0: the
      ambient's alone; a negative check is refused."""
    from gen.core.camera_pipeline import linear_to_srgb_u8, srgb_to_linear
    from gen.core import detect as D

    rgb, truth = _glossy_tag(0.0, 0, 0)
    tag_lin = srgb_to_linear(_glossy_tag(0.0, 0, 0, seed=1)[0])  # the projector's light: its own noise
    room = linear_to_srgb_u8(0.3 * srgb_to_linear(rgb))  # the same tag in a dim room

    def flat_of(amb):  # the tag in the projector's light alone, from a projector-white frame over ``amb``
        return D.flat_field_frame(linear_to_srgb_u8(np.clip(srgb_to_linear(amb) + tag_lin, 0, 1).astype(np.float32)),
                                  amb)

    amb_corners = D.find_tag(room, "tag36h11", 3)
    assert np.abs(amb_corners - truth).max() < 0.05
    c, src = D.find_tag_checked(room, flat_of(room), "tag36h11", 3)
    assert src == "ambient" and np.array_equal(c, amb_corners)
    dragged = np.roll(room, 2, axis=1)
    assert np.abs(D.find_tag(dragged, "tag36h11", 3) - (truth + [2.0, 0.0])).max() < 0.05
    c, src = D.find_tag_checked(dragged, flat_of(dragged), "tag36h11", 3)
    assert src == "flat" and np.abs(c - truth).max() < 0.1
    blank = np.full_like(rgb, 40)
    c, src = D.find_tag_checked(blank, flat_of(blank), "tag36h11", 3)
    assert src == "flat" and np.abs(c - truth).max() < 0.1
    for flat, check in ((None, 1.0), (flat_of(dragged), 0.0)):
        c, src = D.find_tag_checked(dragged, flat, "tag36h11", 3, check)
        assert src == "ambient" and np.abs(c - (truth + [2.0, 0.0])).max() < 0.05
    assert D.find_tag_checked(blank, None, "tag36h11", 3) == (None, "none")
    with pytest.raises(ValueError, match="check_px"):
        D.find_tag_checked(room, None, "tag36h11", 3, -1.0)


def test_lit_frame_takes_the_lit_frames_corners_wherever_it_finds_the_tag():
    """``frame="lit"`` (EvalConfig.tag_frame): the lit frame's corners even where the
    ambient's agree with them (so not the ambient's bit for bit, yet within 0.1 px of the
    truth, as above), with any check threshold; where the lit frame misses the tag (or there is
    none), the ambient's; neither finds it: none."""
    from gen.core.camera_pipeline import linear_to_srgb_u8, srgb_to_linear
    from gen.core import detect as D

    rgb, truth = _glossy_tag(0.0, 0, 0)
    tag_lin = srgb_to_linear(_glossy_tag(0.0, 0, 0, seed=1)[0])
    room = linear_to_srgb_u8(0.3 * srgb_to_linear(rgb))
    lit = D.flat_field_frame(linear_to_srgb_u8(np.clip(srgb_to_linear(room) + tag_lin, 0, 1).astype(np.float32)), room)
    amb_corners, lit_corners = D.find_tag(room, "tag36h11", 3), D.find_tag(lit, "tag36h11", 3)
    assert not np.array_equal(amb_corners, lit_corners) and np.abs(lit_corners - truth).max() < 0.1
    for check in (0.0, 1.0, 100.0):
        c, src = D.find_tag_checked(room, lit, "tag36h11", 3, check, frame="lit")
        assert src == "flat" and np.array_equal(c, lit_corners)
    blank = np.full_like(rgb, 40)
    for no_tag in (blank, None):
        c, src = D.find_tag_checked(room, no_tag, "tag36h11", 3, 0.0, frame="lit")
        assert src == "ambient" and np.array_equal(c, amb_corners)
    assert D.checked_corners(None, None, 0.0, frame="lit") == (None, "none")


def test_fused_corners_weight_each_frame_by_its_fits_precision():
    """``--tag-frame fused`` (gen.core.detect.fuse_corners, checked_corners' ``fits``): where the
    ambient's and the lit frame's corners agree within the check, both are measurements of the
    same corners, weighted by ``pixels / residual²`` (the inverse of each fit's corner variance
    up to a factor both frames share). Known answers: residuals 0.1 and 0.2 over as many pixels
    weigh 4 : 1; a frame without a fit (ECC did not converge: the detector's coarser corners)
    gives way to the other; with neither, the ambient's. The check still comes first: corners
    that disagree by more than it are the lit frame's alone ("flat"), and without fits (or
    with empty ones) nothing changes from the plain check."""
    from gen.core import detect as D

    a = np.array([[10.0, 10.0], [50.0, 10.0], [50.0, 50.0], [10.0, 50.0]])
    lit = a + [0.2, -0.1]
    good, worse = {"residual": 0.1, "pixels": 900}, {"residual": 0.2, "pixels": 900}
    np.testing.assert_allclose(D.fuse_corners(a, lit, good, worse), (4 * a + lit) / 5)
    np.testing.assert_allclose(D.fuse_corners(a, lit, worse, good), (a + 4 * lit) / 5)
    np.testing.assert_allclose(D.fuse_corners(a, lit, good, good), (a + lit) / 2)
    np.testing.assert_array_equal(D.fuse_corners(a, lit, {}, good), lit)
    np.testing.assert_array_equal(D.fuse_corners(a, lit, good, None), a)
    np.testing.assert_array_equal(D.fuse_corners(a, lit, None, {}), a)
    c, src = D.checked_corners(a, lit, 0.3, frame="fused", fits=(good, worse))
    assert src == "fused" and np.allclose(c, (4 * a + lit) / 5)
    c, src = D.checked_corners(a, a + [0.5, 0.0], 0.3, frame="fused", fits=(good, worse))  # dragged: the lit frame's alone
    assert src == "flat" and np.array_equal(c, a + [0.5, 0.0])
    for fits in (None, ({}, {})):
        c, src = D.checked_corners(a, lit, 0.3, frame="fused", fits=fits)
        assert src == "ambient" and np.array_equal(c, a)
    assert D.checked_corners(a, lit, 0.0, frame="fused", fits=(good, worse)) == (a, "ambient")  # no check: the ambient's alone
    assert D.checked_corners(None, lit, 0.3, frame="fused", fits=(good, worse))[1] == "flat"
    assert D.checked_corners(a, lit, 0.3, frame="ambient", fits=(good, worse)) == (a, "ambient")  # fits unused
    with pytest.raises(ValueError, match="frame"):
        D.checked_corners(a, lit, 0.3, frame="both")
    # the lit frame is looked for only where the check or the frame uses it
    assert [D.lit_frame_needed(f, c) for f, c in (("ambient", 0.0), ("fused", 0.0), ("lit", 0.0), ("fused", 0.3))] \
        == [False, False, True, True]
    # the closed loop's setting: fused is the default, and --flat-check 0 (no lit frame) is
    # still allowed, the ambient's corners alone; an unknown frame names its field
    from eval.config import EvalConfig

    assert EvalConfig().tag_frame == "fused" and EvalConfig(flat_check_px=0.0).check() == []
    assert [f for f, *_ in EvalConfig(tag_frame="bogus").check()] == ["tag_frame"]


def test_refinement_fit_residual_rises_with_the_frames_noise():
    """The precision ``fuse_corners`` weighs by: ``refine_corners_ecc``'s ``fit`` on the
    synthetic tag above (lit 1.5×: ink 0.06, paper 0.825, so read noise up to 0.06 clips
    little), with read noise s in each linear channel. Its residual is in units of the tag's
    contrast C = 0.765, and the luma the fit reads carries s·0.749 (Rec. 709 weights in
    quadrature). Known answer: the residual's excess over the near-noiseless fit's (its floor,
    the blur model's misfit at the edges: about 0.054 of the contrast) is that noise over C;
    measured 0.60-0.70 of it at s 0.015-0.06 (the fitted light and blur absorb part of the
    noise), so the bound is 0.5-1.0. So a frame at s 0.06 weighs about half as much as a
    near-noiseless one (residual 0.073-0.075 against 0.054), and two frames alike weigh within
    10 % of each other (their residuals within 5 %)."""
    from gen.core import detect as D
    from gen.core.camera_pipeline import CameraPipeline

    contrast, luma_noise = 1.5 * 0.51, float(np.sqrt(0.2126 ** 2 + 0.7152 ** 2 + 0.0722 ** 2))
    res = {}
    for s in (0.001, 0.03, 0.06):
        for seed in (0, 1):
            rgb, truth = _glossy_tag(0.0, 0, 0, seed=seed, level=1.5, camera=CameraPipeline(read_noise=s))
            fit = {}
            c = D.find_tag(rgb, "tag36h11", 3, fit=fit)
            assert np.abs(c - truth).max() < 0.05 and fit["pixels"] > 10000 and 0.3 < fit["sigma_px"] < 2.0
            res[s, seed] = fit["residual"]
    floor = res[0.001, 0]
    assert 0.04 < floor < 0.07 and abs(res[0.001, 1] / floor - 1) < 0.05
    for s in (0.03, 0.06):
        for seed in (0, 1):
            excess = np.sqrt(res[s, seed] ** 2 - floor ** 2)
            assert 0.5 < excess / (s * luma_noise / contrast) < 1.0, (s, seed, res[s, seed])
    assert res[0.03, 0] < res[0.06, 0] and res[0.03, 1] < res[0.06, 1]


def test_find_tag_checked_fuses_two_frames_that_agree():
    """``find_tag_checked(frame="fused")`` on the synthetic tag of the lit-frame tests: the two
    frames agree, so the corners are ``fuse_corners`` of each frame's own ``find_tag`` with its
    fit ("fused"), between the two (each corner's x and y within the pair's range) and within
    0.05 px of the truth; dragged by 2 px, the lit frame's alone, as without fusing."""
    from gen.core.camera_pipeline import linear_to_srgb_u8, srgb_to_linear
    from gen.core import detect as D

    rgb, truth = _glossy_tag(0.0, 0, 0)
    tag_lin = srgb_to_linear(_glossy_tag(0.0, 0, 0, seed=1)[0])
    room = linear_to_srgb_u8(0.3 * srgb_to_linear(rgb))

    def flat_of(amb):
        return D.flat_field_frame(linear_to_srgb_u8(np.clip(srgb_to_linear(amb) + tag_lin, 0, 1).astype(np.float32)),
                                  amb)

    fa, fl = {}, {}
    a, l = D.find_tag(room, "tag36h11", 3, fit=fa), D.find_tag(flat_of(room), "tag36h11", 3, fit=fl)
    assert fa and fl and not np.array_equal(a, l)
    c, src = D.find_tag_checked(room, flat_of(room), "tag36h11", 3, frame="fused")
    assert src == "fused" and np.array_equal(c, D.fuse_corners(a, l, fa, fl))
    assert np.all(c >= np.minimum(a, l) - 1e-9) and np.all(c <= np.maximum(a, l) + 1e-9)
    assert np.abs(c - truth).max() < 0.05
    dragged = np.roll(room, 2, axis=1)
    c, src = D.find_tag_checked(dragged, flat_of(dragged), "tag36h11", 3, frame="fused")
    assert src == "flat" and np.abs(c - truth).max() < 0.1
