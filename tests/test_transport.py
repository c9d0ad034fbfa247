"""Render once, relight many: composites agree with full Cycles renders."""
import dataclasses

import numpy as np
import pytest

from gen import detect, geometry as geo, pattern as pat
from gen.camera_pipeline import CameraPipeline, apply
from gen.config import scene_from_config
from gen.render import FrameRenderer, render_linear
from gen.spec import DistractorSpec, RenderSettings
from gen.transport import Bases, Compositor

from conftest import SAMPLES, small_config

SETTINGS = RenderSettings(samples=SAMPLES)


def psnr_u8(a, b):
    return 10 * np.log10(255.0 ** 2 / np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))


@pytest.fixture(scope="module")
def renderers(small_spec):
    return (FrameRenderer(small_spec, SETTINGS, "transport"), FrameRenderer(small_spec, SETTINGS, "cycles"),
            FrameRenderer(dataclasses.replace(small_spec, seed=1), SETTINGS, "cycles"))


def test_transport_matches_cycles(small_spec, renderers):
    """Same scene, pattern, seed and samples: the composite agrees with a full render to
    >= 35 dB sRGB PSNR. Noise floor (two Cycles renders, seeds 0 and 1) measured ~43 dB;
    transport vs Cycles with the same seed ~57 dB (their noise is correlated)."""
    tr, cy, cy_other_seed = renderers
    T_b = geo.apply_offset(small_spec.projector.T, [0.006, 0.004])
    a = apply(tr.frame(T_b), CameraPipeline(), None)
    b = apply(cy.frame(T_b), CameraPipeline(), None)
    c = apply(cy_other_seed.frame(T_b), CameraPipeline(), None)
    noise_floor = psnr_u8(b, c)
    assert psnr_u8(a, b) >= 35.0
    assert psnr_u8(a, b) > noise_floor  # better than Cycles against itself
    # red-region corners: one detector on both frames, 0.25 px (measured 0.18 px)
    tag = pat.tag_corners_px(small_spec)
    ra, rb = detect.highlight_corners(a, tag), detect.highlight_corners(b, tag)
    assert np.abs(ra - rb).max() < 0.25


def test_bases_round_trip_through_exr(small_spec, renderers, tmp_path):
    tr = renderers[0]
    tr.compositor.bases.save(tmp_path / "bases.exr")
    back = Bases.load(tmp_path / "bases.exr")
    assert np.array_equal(back.position, tr.compositor.bases.position)  # float32, exact
    assert np.allclose(back.ambient, tr.compositor.bases.ambient, rtol=1e-3, atol=1e-4)  # half float


def test_position_pass_is_the_geometry(small_spec, renderers):
    """The Position pass at the tag's centre pixel is the tag's centre (m): within 1 mm,
    the extent of a pixel's footprint (~1.5 mm) averaged over its samples."""
    pos = renderers[0].compositor.bases.position
    u, v = np.round(geo.project(small_spec.camera.K, small_spec.T_cam_from_tag[:3, 3][None])[0]).astype(int)
    X_pix = geo.intersect_plane(np.zeros(3), geo.backproject_rays(small_spec.camera.K, [[u, v]]), small_spec.T_cam_from_tag)
    X_world = geo.transform_points(small_spec.camera.T, X_pix)[0]
    assert np.abs(pos[v, u] - X_world).max() < 1e-3


def _segment_hits_box(a, b, lo, hi):
    """Does the segment a->b (3,) pass through the axis-aligned box [lo, hi]?"""
    d = b - a
    t0, t1 = 0.0, 1.0
    for k in range(3):
        if abs(d[k]) < 1e-12:
            if not lo[k] <= a[k] <= hi[k]:
                return False
            continue
        ta, tb = sorted(((lo[k] - a[k]) / d[k], (hi[k] - a[k]) / d[k]))
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return False
    return True


def test_distractor_shadow_is_in_the_transport_frame():
    """A 4 x 4 x 10 cm box on the table: table points the camera sees but the projector
    cannot reach (both decided analytically) are dark in the composite, as in Cycles."""
    d = DistractorSpec(shape="cube", position=(0.12, -0.05, 0.0), size_m=0.04, height_m=0.10)
    cfg = dataclasses.replace(small_config(), distractors=(d,))
    spec = scene_from_config(cfg)
    lo = np.array([0.10, -0.07, 0.0])
    hi = np.array([0.14, -0.03, 0.10])
    P = spec.T_world_from_proj[:3, 3]
    C = spec.camera.T[:3, 3]
    shadow, lit = [], []
    for x in np.arange(0.0, 0.25, 0.004):
        for y in np.arange(-0.15, 0.12, 0.004):
            X = np.array([x, y, 0.0])
            if abs(x) < 0.07 and abs(y) < 0.07:
                continue  # the tag paper
            ring = [X + [dx, dy, 0] for dx in (-0.004, 0, 0.004) for dy in (-0.004, 0, 0.004)]
            seen = all(not _segment_hits_box(C, Y, lo, hi) for Y in ring)
            blocked = [_segment_hits_box(P, Y, lo, hi) for Y in ring]
            if seen and all(blocked):
                shadow.append(X)
            elif seen and not any(blocked) and np.linalg.norm(X[:2] - [0.12, -0.05]) < 0.12:
                lit.append(X)
    assert len(shadow) >= 5 and len(lit) >= 20
    white = np.ones((spec.projector.height, spec.projector.width, 3), np.float32)
    layers = render_linear(spec, white, SETTINGS, data_passes=True)
    comp = Compositor(spec, Bases.from_render(layers))
    frame = comp.composite(white)
    proj_only = frame - comp.bases.ambient
    full = layers["Combined"][..., :3]

    def at(img, Xs):
        uv = np.round(geo.project(spec.camera.K, geo.transform_points(geo.invert_T(spec.camera.T), np.array(Xs)))).astype(int)
        return img[uv[:, 1], uv[:, 0]].sum(axis=1)

    # projector light in the shadow: only what bounces there, under 10 % of the lit table
    assert np.median(at(proj_only, shadow)) < 0.1 * np.median(at(proj_only, lit))
    # and the full Cycles render shows the same dark region
    assert np.median(at(full, shadow)) < 0.5 * np.median(at(full, lit))
    assert np.allclose(np.median(at(frame, shadow)), np.median(at(full, shadow)), rtol=0.1, atol=2e-3)


def test_on_the_fly_frame_is_fast_and_labelled(small_spec, renderers):
    from gen.transport import draw_frame

    comp = renderers[0].compositor
    rng = np.random.default_rng(5)
    img, label = draw_frame(comp, rng, offset_range_m=0.02, dof="xy")
    assert img.shape == (small_spec.camera.height, small_spec.camera.width, 3) and img.dtype == np.uint8
    T_b = np.array(label["T_proj_from_cam_believed"])
    assert np.allclose(geo.apply_correction(T_b, label["label"]), small_spec.projector.T, atol=1e-12)
    img2, label2 = draw_frame(comp, np.random.default_rng(5), offset_range_m=0.02, dof="xy")
    assert label2 == label and np.array_equal(img, img2)


def test_region_composite_is_the_full_composite_cut_out(small_spec, renderers):
    from gen.camera_pipeline import CameraPipeline, apply as apply_pipe

    comp = renderers[0].compositor
    em = renderers[0].emission(geo.apply_offset(small_spec.projector.T, [0.004, -0.003]))
    full = comp.composite(em)
    reg = (64, 40, 250, 231)
    part = comp.composite(em, reg)
    assert np.array_equal(part, full[40:231, 64:250])
    cam = CameraPipeline(vignetting=0.3, exposure_ev=0.4)  # position-dependent, noise-free
    assert np.array_equal(apply_pipe(part, cam, None, origin=reg[:2], frame_size=(small_spec.camera.width, small_spec.camera.height)),
                          apply_pipe(full, cam, None)[40:231, 64:250])
