"""Render once, relight many: composites agree with full Cycles renders."""
import dataclasses

import cv2
import numpy as np
import pytest

from gen.core import detect

from gen.core import geometry as geo

from gen.core import pattern as pat
from gen.core.camera_pipeline import CameraPipeline, apply
from gen.config import scene_from_config
from gen.render import FrameRenderer, render_linear
from gen.core.spec import DistractorSpec, RenderSettings
from gen.core.transport import (Bases, Compositor, draw_lighting, expected_bright, highlight_regions, projector_lit_mask,
                           region_errors, stripe_contrast)

from conftest import SAMPLES, small_config

SETTINGS = RenderSettings(samples=SAMPLES)


def psnr_u8(a, b):
    return 10 * np.log10(255.0 ** 2 / np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))


#: How far transport's linear RMS against an independent-seed Cycles render may exceed the
#: Cycles-vs-Cycles two-seed floor on the same pixels (64 samples), per region (a PSNR at
#: most 20·log10(tol) dB below the floor's). Measured on this scene (320², offset (6, 4) mm)
#: with the default bases (16 samples, light groups denoised by OIDN "balanced" with
#: prefiltered guides): edge 0.82, interior 1.21, rest 0.75 (4-sample bases, "fast", guides
#: not prefiltered: 1.00, 2.62, 0.99, so that faster setting fails the interior here: its
#: tag-texture edges, 93 % of the interior's error, blur); without the pixel
#: filter the edge is 2.7. The edge bound is issue 15's bar; a 5 % projector-intensity
#: error gives interior 1.5-1.6, a 0.25 px edge shift gives edge 2.5-2.8, so both fail.
TOL = {"interior": 1.30, "edge": 1.25, "rest": 1.10}
OFFSET = [0.006, 0.004]


@pytest.fixture(scope="module")
def renderers(small_spec):
    return (FrameRenderer(small_spec, SETTINGS, "transport"), FrameRenderer(small_spec, SETTINGS, "cycles"),
            FrameRenderer(dataclasses.replace(small_spec, seed=1), SETTINGS, "cycles"))


@pytest.fixture(scope="module")
def fidelity(small_spec, renderers):
    """Transport (seed-0 bases) and Cycles at seeds 0 and 1, linear, with the regions."""
    tr, cy, cy1 = renderers
    T_b = geo.apply_offset(small_spec.projector.T, OFFSET)
    regions = highlight_regions(small_spec, T_b)
    c0, c1 = cy.frame(T_b), cy1.frame(T_b)
    return dict(T_b=T_b, regions=regions, transport=tr.frame(T_b), c0=c0, c1=c1,
                floor=region_errors(c0, c1, regions))


def region_failures(frame, fid, tol=TOL):
    """Regions where ``frame``'s PSNR against the seed-1 Cycles render falls more than
    20·log10(tol) dB below the two-seed floor's."""
    got = region_errors(frame, fid["c1"], fid["regions"])
    return {k: round(fid["floor"][k]["psnr_db"] - got[k]["psnr_db"], 2) for k in tol
            if got[k]["psnr_db"] < fid["floor"][k]["psnr_db"] - 20 * np.log10(tol[k])}


def test_regions_cover_the_highlight(fidelity):
    r = fidelity["regions"]
    assert r["edge"].sum() > 400 and r["interior"].sum() > 2000  # the highlight spans ~60 px
    assert not (r["edge"] & r["interior"]).any() and (r["edge"] | r["interior"] | r["rest"]).all()


def test_transport_matches_cycles_region_by_region(small_spec, fidelity):
    """Against an independent-seed Cycles render, on the edge band, the lit interior and
    the rest, transport is within TOL of the two-seed floor (PSNR, linear)."""
    assert region_failures(fidelity["transport"], fidelity) == {}
    # red-region corners: one detector on both frames, 0.25 px (measured 0.18 px)
    a = apply(fidelity["transport"], CameraPipeline(), None)
    b = apply(fidelity["c0"], CameraPipeline(), None)
    tag = pat.tag_corners_px(small_spec)
    ra, rb = detect.highlight_corners(a, tag), detect.highlight_corners(b, tag)
    assert np.abs(ra - rb).max() < 0.25


def test_region_check_fails_a_five_percent_intensity_error(renderers, fidelity):
    amb = renderers[0].compositor.bases.ambient
    brighter = amb + 1.05 * (fidelity["transport"] - amb)
    assert "interior" in region_failures(brighter, fidelity)
    dimmer = amb + 0.95 * (fidelity["transport"] - amb)
    assert "interior" in region_failures(dimmer, fidelity)


@pytest.mark.parametrize("axis", [0, 1])
def test_region_check_fails_a_quarter_pixel_edge_shift(small_spec, renderers, fidelity, axis):
    """The projected pattern moved by 0.25 camera px along x or y (through each pixel's
    footprint Jacobian), everything else unchanged."""
    comp = renderers[0].compositor
    shifted = Compositor(small_spec, comp.bases)
    J = shifted.jacobian
    shifted.map_u = shifted.map_u + 0.25 * J[..., axis]
    shifted.map_v = shifted.map_v + 0.25 * J[..., 2 + axis]
    shifted._m1, shifted._m2 = cv2.convertMaps(shifted.map_u, shifted.map_v, cv2.CV_16SC2)
    frame = shifted.composite(renderers[0].emission(fidelity["T_b"]))
    assert "edge" in region_failures(frame, fidelity)


def test_point_sampling_fails_the_edge_check(small_spec, renderers, fidelity):
    """The pixel filter is what makes the edges right: without it the edge band fails."""
    point = Compositor(small_spec, renderers[0].compositor.bases, footprint=False)
    assert "edge" in region_failures(point.composite(renderers[0].emission(fidelity["T_b"])), fidelity)


def test_finest_gray_code_bit_contrast_matches_cycles(small_spec, renderers):
    """OpenCV's finest column Gray-code bit (2 projector px stripes, ~1.1 camera px here)
    and its inverse: contrast within 20 % of Cycles' (issue 15). 16 samples suffice: the
    signed contrast averages the noise out. Measured (against 64 samples) 0.133 (transport)
    vs 0.139 (Cycles); point sampling gives 0.47."""
    from eval.structured_light import gray_code

    comp = renderers[0].compositor
    p = small_spec.projector
    _, patterns, _, _ = gray_code(p.width, p.height)
    pt, inv = (patterns[18].astype(np.float32) / 255.0, patterns[19].astype(np.float32) / 255.0)
    rgb = lambda a: np.repeat(a[..., None], 3, axis=2)  # noqa: E731
    settings = RenderSettings(samples=16)
    spec1 = dataclasses.replace(small_spec, seed=1)
    cyc = [render_linear(spec1, rgb(a), settings)["Combined"][..., :3] for a in (pt, inv)]
    mask = projector_lit_mask(comp.bases)
    expected = expected_bright(comp, pt)
    c_cycles = stripe_contrast(*cyc, expected, mask)
    c_transport = stripe_contrast(comp.composite(rgb(pt)), comp.composite(rgb(inv)), expected, mask)
    point = Compositor(small_spec, comp.bases, footprint=False)
    c_point = stripe_contrast(point.composite(rgb(pt)), point.composite(rgb(inv)), expected, mask)
    assert abs(c_transport / c_cycles - 1) < 0.2, (c_transport, c_cycles)
    assert c_point / c_cycles > 1.5  # the check can fail


def test_relit_composite_matches_a_cycles_render_of_that_lighting(small_spec, renderers, fidelity):
    """One render, another lighting: world and lamp re-drawn (strength, colour, colour
    temperature) at composite time agree with Cycles renders of the relit scene, region by
    region, as the unlit composite does (32 samples for the relit pair)."""
    from gen.config import RandomizeConfig

    comp = renderers[0].compositor
    assert comp.bases.group_names() == ("world", "lamp_0")
    light = draw_lighting(small_spec, np.random.default_rng(3), RandomizeConfig())
    relit = light.apply(small_spec)
    assert relit.lights[0].color != small_spec.lights[0].color and relit.world.strength != small_spec.world.strength
    T_b = fidelity["T_b"]
    st = RenderSettings(samples=32)
    r0 = FrameRenderer(relit, st, "cycles").frame(T_b)
    r1 = FrameRenderer(dataclasses.replace(relit, seed=1), st, "cycles").frame(T_b)
    fid = dict(regions=fidelity["regions"], c1=r1, floor=region_errors(r0, r1, fidelity["regions"]))
    frame = comp.composite(renderers[0].emission(T_b), gains=light.gains(small_spec))
    assert region_failures(frame, fid) == {}
    # and the unrelit composite is not that lighting
    assert "rest" in region_failures(fidelity["transport"], fid)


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
    from gen.core.transport import draw_frame

    comp = renderers[0].compositor
    rng = np.random.default_rng(5)
    img, label = draw_frame(comp, rng, offset_range_m=0.02, dof="xy")
    assert img.shape == (small_spec.camera.height, small_spec.camera.width, 3) and img.dtype == np.uint8
    T_b = np.array(label["T_proj_from_cam_believed"])
    assert np.allclose(geo.apply_correction(T_b, label["label"]), small_spec.projector.T, atol=1e-12)
    img2, label2 = draw_frame(comp, np.random.default_rng(5), offset_range_m=0.02, dof="xy")
    assert label2 == label and np.array_equal(img, img2)
    # relit (training's default): the same offset and labels, another light
    from gen.config import RandomizeConfig

    img3, label3 = draw_frame(comp, np.random.default_rng(5), offset_range_m=0.02, dof="xy", relight=RandomizeConfig())
    assert label3 == label and not np.array_equal(img, img3)
    # bases stored without light groups (before issue 15) relight the ambient light as one
    old = Compositor(small_spec, dataclasses.replace(comp.bases, groups=()))
    img4, label4 = draw_frame(old, np.random.default_rng(5), offset_range_m=0.02, dof="xy", relight=RandomizeConfig())
    assert label4 == label and not np.array_equal(img, img4)


@pytest.mark.parametrize("kind", ["veil", "glare"])
def test_a_veil_adds_the_same_room_light_to_both_frames(small_spec, renderers, kind):
    """draw_frame's veil v adds v x the window's mean ambient (linear RGB) to every pixel of
    the frame and of the ambient frame, and its glare (x, y, radius, peak) adds peak x that
    mean x exp(-r²/2 radius²) about frame pixel (x, y); they change nothing else: with a
    noise-free camera the veiled frames, back in linear light, are the plain ones plus that
    light, to the sRGB quantisation (half a code step per frame: 0.5/255 times the slope of
    the sRGB curve at the pixel's level, in linear light), and the draws (offset, labels) are the same."""
    from gen.core.camera_pipeline import CameraPipeline, srgb_to_linear
    from gen.core.transport import draw_frame

    comp = renderers[0].compositor
    region = (32, 24, 224, 216)
    cam = CameraPipeline()
    mean = comp.ambient(None, region).reshape(-1, 3).mean(axis=0)
    if kind == "veil":
        extra, sheen = dict(veil=0.5), 0.5 * mean
    else:  # a glare of peak 2 centred at frame pixel (100, 90), radius 30 px
        extra = dict(glare=(100.0, 90.0, 30.0, 2.0))
        ys, xs = np.mgrid[region[1]:region[3], region[0]:region[2]]
        sheen = 2.0 * np.exp(-0.5 * ((xs - 100.0) ** 2 + (ys - 90.0) ** 2) / 30.0 ** 2)[..., None] * mean
    plain = draw_frame(comp, np.random.default_rng(7), 0.01, "xy", pipeline=cam, region=region, ambient=True)
    veiled = draw_frame(comp, np.random.default_rng(7), 0.01, "xy", pipeline=cam, region=region, ambient=True, **extra)
    assert veiled[1] == plain[1]
    assert np.reshape(sheen, (-1, 3)).max(axis=0).min() > 0.01  # well above the quantisation, in every channel
    def half_step(u8):  # half an sRGB code step in linear light (slope of the curve, 2 % margin)
        x = u8.astype(np.float64) / 255.0
        slope = np.where(x <= 0.04045, 1 / 12.92, 2.4 / 1.055 * ((x + 0.055) / 1.055) ** 1.4)
        return 1.02 * 0.5 / 255.0 * slope

    tol = {}
    for k in (0, 2):  # the frame and the ambient frame
        a, b = srgb_to_linear(plain[k]), srgb_to_linear(veiled[k])
        tol[k] = half_step(plain[k]) + half_step(veiled[k])
        ok = veiled[k] < 255  # away from the clip at white
        assert ok.mean() > 0.99 and np.all(np.abs((b - a) - sheen)[ok] <= tol[k][ok])
        assert np.abs((b - a) - sheen)[ok].max() < 0.5 * np.max(sheen)  # the light is there, not just within tolerance
    # the projector's added light is unchanged, to the four frames' quantisation
    added = lambda f: srgb_to_linear(f[0]) - srgb_to_linear(f[2])  # noqa: E731
    ok = (veiled[0] < 255) & (veiled[2] < 255)
    assert np.all(np.abs(added(veiled) - added(plain))[ok] <= (tol[0] + tol[2])[ok])


def test_region_composite_is_the_full_composite_cut_out(small_spec, renderers):
    from gen.core.camera_pipeline import CameraPipeline, apply as apply_pipe

    comp = renderers[0].compositor
    em = renderers[0].emission(geo.apply_offset(small_spec.projector.T, [0.004, -0.003]))
    full = comp.composite(em)
    reg = (64, 40, 250, 231)
    part = comp.composite(em, reg)
    assert np.array_equal(part, full[40:231, 64:250])
    cam = CameraPipeline(vignetting=0.3, exposure_ev=0.4)  # position-dependent, noise-free
    assert np.array_equal(apply_pipe(part, cam, None, origin=reg[:2], frame_size=(small_spec.camera.width, small_spec.camera.height)),
                          apply_pipe(full, cam, None)[40:231, 64:250])


@pytest.mark.parametrize("off", [(0.0, 0.0), (0.006, 0.004), (-0.06, 0.03), (0.5, 0.0)])
def test_support_window_gives_the_same_frame_bit_for_bit(small_spec, renderers, off):
    """Compositing only the camera window that can see the highlight's projector box
    (Compositor.window) changes no pixel: the window is conservative by construction
    (footprint taps' reach through each pixel's Jacobian), so the frame is identical to the
    full-frame composite, including a highlight half off the tag and one off the image."""
    comp = renderers[0].compositor
    for spec in (small_spec, dataclasses.replace(
            small_spec, projector=dataclasses.replace(small_spec.projector, blur_px=1.5, gamma=2.2))):
        c = Compositor(spec, comp.bases)
        T_b = geo.apply_offset(spec.projector.T, list(off))
        em = pat.highlight_emission(spec, T_b)
        sup = pat.highlight_support(spec, T_b)
        full, win = c.composite(em), c.composite(em, support=sup)
        assert np.array_equal(full, win)
        w = c.window(sup)
        if off[0] == 0.5:  # 0.5 m off: the highlight misses the camera's view entirely
            assert w is None and np.array_equal(full, c.bases.ambient)
        else:
            x0, y0, x1, y1 = w
            assert (x1 - x0) * (y1 - y0) < 0.5 * full.shape[0] * full.shape[1]  # it is a window
    black = dataclasses.replace(small_spec, projector=dataclasses.replace(small_spec.projector, black_level=0.02))
    assert pat.highlight_support(black, small_spec.projector.T) is None  # lit everywhere: no box
