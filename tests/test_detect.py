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
