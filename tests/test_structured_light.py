"""The classical reference: Gray-code structured-light calibration through the transport path."""
import dataclasses
import json

import numpy as np
import pytest

from eval import structured_light as sl
from eval.rig import RigView, SimRig
from gen.core import geometry as geo
from gen.core.camera_pipeline import CameraPipeline
from gen.render import FrameRenderer
from eval.config import EvalConfig
from gen.core.spec import RenderSettings

from conftest import DEFAULT_CONFIG, SAMPLES, run_cli

#: Low camera noise (linear full scale): the clean scene's captures.
CLEAN = CameraPipeline(read_noise=0.002, shot_noise=0.0005)


@pytest.fixture(scope="module")
def fr(small_spec):
    """One transport render of the small default scene (320 x 320, 64 samples)."""
    r = FrameRenderer(small_spec, RenderSettings(samples=SAMPLES), "transport")
    r.compositor  # the bases, rendered once for the module
    return r


def with_projector(spec, **kw):
    return dataclasses.replace(spec, projector=dataclasses.replace(spec.projector, **kw))


def rig_of(spec, fr, seed):
    """What a policy is handed: the rig's view (no truth) and the simulated rig to drive."""
    return RigView.from_spec(spec, "xy"), SimRig(spec, fr, CLEAN, np.random.default_rng(seed))


def test_gray_code_sequence_is_pattern_inverse_pairs():
    """OpenCV's sequence for 1024 x 768: 10 + 10 bits, each as a pattern and its inverse,
    in that order (40 images); with white and black, 42 per calibration."""
    _, pats, white, black = sl.gray_code(1024, 768)
    assert len(pats) == 40
    for a, b in zip(pats[0::2], pats[1::2]):
        assert np.array_equal(a.astype(int) + b, np.full(a.shape, 255))
    assert white.min() == 255 and black.max() == 0


def test_clean_scene_recovers_the_true_extrinsic(small_spec, fr):
    """Clean scene, true tag pose, low noise: within 0.5 mm and 0.05 degrees of the true
    extrinsic, projector reprojection error under 0.5 px (the issue's bounds; measured
    0.07 mm, 0.006 degrees, 0.04 px). The method is never handed a believed extrinsic:
    it measures from the captures alone."""
    pol = sl.StructuredLightPolicy("xy")
    T, images = pol.calibrate(*rig_of(small_spec, fr, 0), small_spec.T_cam_from_tag)
    c = pol.history[-1]
    e = geo.extrinsic_error(T, small_spec.projector.T)
    dt_mm, dr_deg = np.linalg.norm(e[:3]) * 1e3, np.degrees(np.linalg.norm(e[3:]))
    print(f"clean: {dt_mm:.3f} mm, {dr_deg:.4f} deg, reprojection {c.rms_px:.3f} px, {c.n_decoded} decoded px, "
          f"{c.n_inliers} points, render {c.render_s:.2f} s, decode {c.decode_s:.2f} s")
    assert images == 42 == c.images
    assert dt_mm < 0.5 and dr_deg < 0.05
    assert c.rms_px < 0.5


def test_decoded_pixels_land_where_geometry_says(small_spec, fr):
    """On the tag's paper (where the tag plane is the surface exactly), the decoded
    projector pixel of a camera pixel is the one containing geo.project(K_proj,
    T_proj_from_cam X) for the plane point X. A camera pixel here spans about 2.6 projector
    pixels (1.6 mm against 0.6 mm on the table), and the compositor integrates its footprint
    as Cycles' pixel filter does, so the finest bit (a 2 px period) is averaged to grey and
    decodes by noise: the median lies within the pixel's own square (0.5 px), 99 % within
    one flip of that bit (1.0 px), all within 2.0 px (the next bit near its own edges).
    Measured: median 0.35, 99 % 0.83, max 1.62 (with point sampling, which no camera does:
    95 % within 0.5, max 0.67). The local homographies' sub-pixel values average that
    noise out: median under 0.1 px, max under 0.25 px (measured 0.04 and 0.11 before the
    footprint filter)."""
    T = small_spec.T_cam_from_tag
    view, rig = rig_of(small_spec, fr, 1)
    cap = sl.capture(view, rig)
    dec = sl.decode(cap, view, sl.region_mask(view, T, 0.4, cap.white.shape))

    def truth(cam_px):
        X = geo.intersect_plane(np.zeros(3), geo.backproject_rays(small_spec.camera.K, cam_px), T)
        on_paper = np.abs(geo.transform_points(geo.invert_T(T), X)[:, :2]).max(axis=1) < small_spec.tag.paper_size_m / 2
        return geo.project(small_spec.projector.K, geo.transform_points(small_spec.projector.T, X)), on_paper

    uv, paper = truth(dec.cam_px)
    assert paper.sum() > 2000
    err = np.abs(dec.proj_px - uv).max(axis=1)[paper]
    assert np.median(err) <= 0.5 and np.percentile(err, 99) <= 1.0 and err.max() < 2.0, \
        np.percentile(err, [50, 90, 99, 100])
    cam, proj = sl.local_homographies(dec, stride=4, half=4)
    uv, paper = truth(cam)
    assert paper.sum() > 200
    e = np.linalg.norm(proj - uv, axis=1)[paper]
    assert np.median(e) < 0.1 and e.max() < 0.25, np.percentile(e, [50, 90, 100])


def test_projector_gamma_breaks_the_uncompensated_decoder(small_spec, fr):
    """Projector gamma 2.2 and lens blur 1.2 px: thresholding each pattern at the mid-grey
    moves every stripe edge towards the bright side, so the threshold decoder's
    reprojection and extrinsic errors grow against (a) the same decoder with gamma 1 and
    (b) the inverse-pattern decoder with gamma 2.2, which is gamma-invariant, and (c) the
    threshold decoder told the gamma. Asserted on the reprojection error: more than twice
    (a)'s and (b)'s, and (c) under half of it (measured with the pixel-footprint compositor:
    0.43 px against 0.14, 0.07 and 0.17). The extrinsic errors are printed, not compared:
    since the compositor integrates each camera pixel's footprint (about 2 projector pixels
    here) as Cycles does, every decoder lands at 0.14-0.21 mm on this scene and the gamma
    bias is no longer the larger part of it (with point sampling it was 0.18-0.55 mm against
    <= 0.09 mm)."""
    T = small_spec.T_cam_from_tag
    runs = {
        "threshold, gamma 2.2": (with_projector(small_spec, gamma=2.2, blur_px=1.2), "threshold", None),
        "threshold, gamma 1.0": (with_projector(small_spec, gamma=1.0, blur_px=1.2), "threshold", None),
        "inverse, gamma 2.2": (with_projector(small_spec, gamma=2.2, blur_px=1.2), "inverse", None),
        "threshold, gamma 2.2 compensated": (with_projector(small_spec, gamma=2.2, blur_px=1.2), "threshold", 2.2),
    }
    out = {}
    for name, (spec, mode, gamma) in runs.items():
        c = sl.calibrate(*rig_of(spec, fr, 0), T, mode=mode, gamma=gamma)
        assert c.ok, name
        e = geo.extrinsic_error(c.T_proj_from_cam, small_spec.projector.T)
        out[name] = (c.rms_px, np.linalg.norm(e[:3]), c.images)
        print(f"{name:34s} {c.images} images: reprojection {c.rms_px:.3f} px, extrinsic {np.linalg.norm(e[:3]) * 1e3:.3f} mm, "
              f"{np.degrees(np.linalg.norm(e[3:])):.4f} deg")
    bad = out["threshold, gamma 2.2"]
    for ref in ("threshold, gamma 1.0", "inverse, gamma 2.2"):
        assert bad[0] > 2.0 * out[ref][0], (ref, out)
    # knowing the gamma and thresholding at 0.5**gamma removes most of the bias
    comp = out["threshold, gamma 2.2 compensated"]
    assert comp[0] < 0.5 * bad[0] and comp[2] == 22, out
    assert out["threshold, gamma 1.0"][2] == 22 and out["inverse, gamma 2.2"][2] == 42


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A 1-step resnet18 (its predictions are noise): enough to put a model row in the table."""
    from train.config import TrainConfig
    from train.loop import train

    d = tmp_path_factory.mktemp("tinymodel")
    r = run_cli("gen", "--config", DEFAULT_CONFIG, "--out", d / "ds", "--sequences", "2", "--width", "96",
                "--height", "96", "--samples", "2")
    assert r.returncode == 0, r.stderr
    train(TrainConfig(data=str(d / "ds"), out=str(d / "run"), backbone="resnet18", weights="none", input="roi",
                      roi_size=32, source="disk", max_steps=1, batch_size=2, workers=0), progress=False)
    return d / "run" / "best.pt"


def test_eval_table_has_every_policy_on_the_same_trials(tmp_path, tiny_model):
    """procam eval with structured-light beside model, geometric and oracle: one row each
    over the same 2 trials; structured-light captured 42 patterns per trial (each look
    EvalConfig.captures frames) and took time."""
    out = tmp_path / "rep"
    r = run_cli("eval", "--config", DEFAULT_CONFIG, "--trials", "2", "--out", out, "--model", tiny_model,
                "--policy", "model", "geometric", "structured-light", "oracle",
                "--width", "256", "--height", "256", "--samples", "8", "--max-iters", "6")
    assert r.returncode == 0, r.stderr
    summary = {s["policy"]: s for s in json.loads((out / "summary.json").read_text())}
    assert list(summary) == ["model", "geometric", "structured-light", "oracle"]
    assert {s["trials"] for s in summary.values()} == {2}
    s = summary["structured-light"]
    for p in summary.values():
        print(f"{p['policy']:17s} images {p['median_images']:4.0f}  final error {p['median_final_error_mm']:.3f} mm  "
              f"wall {p['median_wall_s']:.2f} s")
    # both calibrations decoded and landed within 2 mm, 0.6 camera px at 256 px (3.4 mm/px on
    # the table). Measured here: 0.53-0.83 mm on bpy 5.0.1 and 0.57-1.04 mm on 5.3.1; at this
    # size the finest Gray-code stripes are under half a camera pixel. Sub-0.5 mm accuracy is
    # tested at 320 px on a clean scene (test_clean_scene_recovers_the_true_extrinsic) and
    # measured at full size by benchmarks/structured_light.py.
    # 42 patterns, each look the mean of EvalConfig's default number of camera frames
    assert s["median_images"] == 42 * EvalConfig.captures and s["median_wall_s"] > 0
    assert s["lost"] == 0 and s["max_final_error_mm"] < 2.0, s
    trials = {}
    for line in (out / "trials.csv").read_text().splitlines()[1:]:
        cols = line.split(",")
        trials.setdefault(cols[1], set()).add(cols[0])
    assert len(set(map(frozenset, trials.values()))) == 1  # the same trial ids for every policy


def test_a_failed_decode_is_lost_not_converged(small_spec, fr):
    """A calibration that cannot decode enough points (here: it demands more points than
    the camera has pixels) returns None; the closed loop then counts the trial lost, never
    converged, and it is no success even if the believed extrinsic happened to be close."""
    from eval.closed_loop import EvalConfig, run_trial, summarize
    from gen.config import load_config, override

    view, rig = rig_of(small_spec, fr, 0)
    pol = sl.StructuredLightPolicy("xy", min_points=10**9)
    T, images = pol.calibrate(view, rig, small_spec.T_cam_from_tag)
    assert T is None and images == 42 and not pol.history[-1].ok
    cfg = override(load_config(DEFAULT_CONFIG), width=128, height=128, samples=4)
    ecfg = EvalConfig(trials=1, policies=("structured-light",), tag_pose="truth")
    (res,) = run_trial(cfg, ecfg, 0, {"structured-light": sl.StructuredLightPolicy("xy", min_points=10**9)})
    assert res.lost and not res.converged and res.final_error_m == res.errors_m[0]
    s = summarize([res], ecfg)[0]
    assert s["lost"] == 1 and s["success_rate"] == 0.0 and s["false_stops"] == 0
