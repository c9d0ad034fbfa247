"""Dataset generation: resume after SIGKILL, determinism, randomization, bad input."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gen.config import load_config
from gen.core.dataset_format import config_hash, load_manifest, read_labels, verify
from gen.sequence import scene_rng
from gen.randomize import sample_config

from conftest import DEFAULT_CONFIG, ROOT, run_cli

TINY = ["--width", "96", "--height", "96", "--samples", "4"]


def gen_cmd(out, n, *extra):
    return [sys.executable, "-m", "procam", "gen", "--config", str(DEFAULT_CONFIG), "--out", str(out),
            "--sequences", str(n), "--seed", "7", *TINY, *extra]


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "ds"
    r = subprocess.run(gen_cmd(out, 5), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return out


def test_killed_run_resumes_to_the_same_dataset(tmp_path, clean_run):
    out = tmp_path / "ds"
    p = subprocess.Popen(gen_cmd(out, 5), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not (out / "scenes" / "000001" / "labels.jsonl").exists():
        assert p.poll() is None and time.time() < deadline, "generation ended before it could be killed"
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not (out / "labels.jsonl").exists()  # killed midway: not finished
    r = subprocess.run(gen_cmd(out, 5), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert (out / "labels.jsonl").read_bytes() == (clean_run / "labels.jsonl").read_bytes()
    assert verify(out) == []
    leftovers = [p for p in out.rglob(".*") if p.is_file()]
    assert leftovers == []  # no temp files left behind
    # same machine, same seed: the same images too
    man_a, man_b = load_manifest(out), load_manifest(clean_run)
    assert man_a["checksums"] == man_b["checksums"]


def test_manifest_and_rows(clean_run):
    man = load_manifest(clean_run)
    assert man["seed"] == 7 and man["counts"]["sequences"] == 5 and man["counts"]["frames"] == 25
    assert man["split"] == {"train": ["000000", "000001", "000002", "000003"], "test": ["000004"]}
    from importlib.metadata import version

    assert man["versions"]["bpy"] == version("bpy") == "5.3.1" and man["versions"]["python"].startswith("3.13")
    rows = read_labels(clean_run)
    for k in ("scene_id", "step", "split", "frame", "K_cam", "K_proj", "T_proj_from_cam_true",
              "T_proj_from_cam_believed", "offset", "label", "image_size", "tag_id", "tag_size_m",
              "highlight_size_m", "tag_corners_px", "highlight_corners_px"):
        assert k in rows[0]
    # a sequence shrinks its offset to zero in equal steps (linear schedule, 5 steps)
    seq = [r for r in rows if r["scene_id"] == "000002"]
    o = np.array([r["offset"] for r in seq])
    assert np.allclose(o[-1], 0, atol=1e-12)
    assert np.allclose(o, o[0] * np.linspace(1, 0, 5)[:, None], atol=1e-12)
    assert np.allclose(np.array([r["label"] for r in seq]), -o)


def test_different_config_in_out_dir_is_refused(tmp_path, clean_run):
    cfg = tmp_path / "other.toml"
    cfg.write_text(f'extends = "{DEFAULT_CONFIG}"\n[sequence]\nsteps = 3\n')
    r = run_cli("gen", "--config", cfg, "--out", clean_run, "--sequences", "5", "--seed", "7", *TINY)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1
    assert "--out" in r.stderr and "new folder" in r.stderr and "--resume" in r.stderr
    assert verify(clean_run) == []  # untouched


def test_a_dataset_of_the_retired_format_is_refused_by_name(tmp_path, clean_run):
    """A format-1 dataset (the Python 3.11 stack's) is refused with one line that names its
    format and says to regenerate, both where a dataset is read (train) and resumed (gen)."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(clean_run, old)
    man = json.loads((old / "manifest.json").read_text())
    man["format"] = "procam-dataset/1"
    (old / "manifest.json").write_text(json.dumps(man))
    r = run_cli("train", "--data", old, "--out", tmp_path / "run", "--epochs", "1")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--data" in r.stderr and "procam-dataset/1" in r.stderr and "regenerate" in r.stderr
    r = run_cli("gen", "--config", DEFAULT_CONFIG, "--out", old, "--sequences", "5", "--seed", "7", *TINY)
    assert r.returncode == 2 and "--out" in r.stderr and "procam-dataset/1" in r.stderr, r.stderr
    assert not (tmp_path / "run").exists() and json.loads((old / "manifest.json").read_text()) == man


@pytest.mark.parametrize("toml, field", [
    ("[randomize]\nlight_power_w = [5.0, 1.0]\n", "randomize.light_power_w"),
    ("[randomize]\nn_lights = [-1, 2]\n", "randomize.n_lights"),
    ("[dataset]\nsequences = -3\n", "dataset.sequences"),
    ("[randomize]\nsparkle = 1\n", "randomize.sparkle"),
    ("[randomize]\nglossy_tag_fraction = 1.5\n", "randomize.glossy_tag_fraction"),
    ("[dataset]\ncaptures = 0\n", "dataset.captures"),
])
def test_gen_bad_input(tmp_path, toml, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(f'extends = "{DEFAULT_CONFIG}"\n' + toml)
    r = run_cli("gen", "--config", cfg, "--out", tmp_path / "o")
    assert r.returncode == 2 and field in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "o").exists()


def test_negative_sequences_flag(tmp_path):
    r = run_cli("gen", "--config", DEFAULT_CONFIG, "--out", tmp_path / "o", "--sequences", "-1")
    assert r.returncode == 2 and "--sequences" in r.stderr


def test_randomization_varies_within_ranges_and_reproduces():
    cfg = load_config(DEFAULT_CONFIG)
    r = cfg.randomize
    specs = [sample_config(cfg, scene_rng(3, i)) for i in range(40)]
    again = [sample_config(cfg, scene_rng(3, i)) for i in range(40)]
    assert [s.to_json() for s, _, _ in specs] == [s.to_json() for s, _, _ in again]
    assert [p for _, p, _ in specs] == [p for _, p, _ in again]

    def spread(values, lo, hi):
        v = np.asarray(values, float)
        assert v.min() >= lo - 1e-9 and v.max() <= hi + 1e-9
        assert v.max() - v.min() > 0.5 * (hi - lo), (v.min(), v.max(), lo, hi)  # really varies

    tags = [s.tag for s, _, _ in specs]
    spread([t.T[0, 3] for t in tags], *r.tag_position_m)
    spread([t.T[1, 3] for t in tags], *r.tag_position_m)
    spread([t.size_m for t in tags], *r.tag_size_m)
    spread([t.roughness for t in tags], *r.tag_roughness)
    spread([t.tag_id for t in tags], *r.tag_id)
    spread([f["light_level"] for _, _, f in specs], *r.light_level)
    spread([f["camera_distance_m"] for _, _, f in specs], *r.camera_distance_m)
    spread([f["projector_baseline_m"] for _, _, f in specs], *r.projector_baseline_m)
    spread([np.linalg.norm(np.linalg.inv(s.camera.T)[:3, :3] @ s.tag.T[:3, 3] + np.linalg.inv(s.camera.T)[:3, 3]) for s, _, _ in specs],
           r.camera_distance_m[0] - 0.01, r.camera_distance_m[1] + 0.01)
    spread([s.world.strength for s, _, _ in specs], r.world_strength[0] * r.light_level[0], r.world_strength[1] * r.light_level[1])
    spread([p.exposure_ev for _, p, _ in specs], *r.exposure_ev)
    spread([p.blur_px for _, p, _ in specs], *r.blur_px)
    spread([p.jpeg_quality for _, p, _ in specs], *r.jpeg_quality)
    assert {s.table.texture for s, _, _ in specs} == set(r.table_textures)
    assert {len(s.lights) for s, _, _ in specs} == set(range(r.n_lights[0], r.n_lights[1] + 1))
    assert {len(s.distractors) for s, _, _ in specs} == set(range(r.n_distractors[0], r.n_distractors[1] + 1))
    assert len({s.table.color for s, _, _ in specs}) == 40


def test_glossy_tags_change_only_the_chosen_tags_gloss():
    """glossy_tag_fraction draws from a child generator after every other draw: the same
    scenes, offsets and noise seeds as without it, and only the chosen tags' roughness and
    specular differ, inside the glossy ranges."""
    import dataclasses

    from gen.core.draws import draw_offset

    cfg = load_config(DEFAULT_CONFIG)
    glossy = dataclasses.replace(cfg, randomize=dataclasses.replace(cfg.randomize, glossy_tag_fraction=0.3))
    r = glossy.randomize
    n, chosen = 200, 0
    for i in range(n):
        rows = []
        for c in (cfg, glossy):
            rng = scene_rng(3, i)
            spec, pipe, factors = sample_config(c, rng)
            rows.append((spec, pipe, factors, draw_offset(rng, "xy", 0.02), int(rng.integers(0, 2**63 - 1))))
        (s0, p0, f0, o0, n0), (s1, p1, f1, o1, n1) = rows
        assert p0 == p1 and np.array_equal(o0, o1) and n0 == n1
        assert s0.room == s1.room and s0.distractors == s1.distractors
        plain = dataclasses.replace(s1, tag=dataclasses.replace(s1.tag, roughness=s0.tag.roughness, specular=s0.tag.specular))
        assert plain.to_json() == s0.to_json()
        assert f1["tag_roughness"] == s1.tag.roughness
        if s1.tag != s0.tag:
            chosen += 1
            assert r.glossy_tag_roughness[0] <= s1.tag.roughness <= r.glossy_tag_roughness[1]
            assert r.glossy_tag_specular[0] <= s1.tag.specular <= r.glossy_tag_specular[1]
    # binomial(200, 0.3): 60 expected, sd 6.5; 40-80 is beyond 3 sd either way
    assert 40 <= chosen <= 80, chosen


def test_transport_and_cycles_datasets_have_identical_labels(tmp_path, clean_run):
    out = tmp_path / "cyc"
    r = subprocess.run(gen_cmd(out, 5, "--renderer", "cycles"), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert (out / "labels.jsonl").read_bytes() == (clean_run / "labels.jsonl").read_bytes()
    assert load_manifest(out)["renderer"] == "cycles"


def test_averaged_captures_change_the_frames_not_the_labels(tmp_path, clean_run):
    """[dataset] captures = 4: every saved frame the mean of 4 camera frames (the frames'
    noise has a stream of its own, so the scenes, offsets and labels are the one-frame run's);
    each row records its count, and the one-frame rows say 1."""
    from gen.core.io import read_image_rgb

    cfg = tmp_path / "c4.toml"
    cfg.write_text(f'extends = "{DEFAULT_CONFIG}"\n[dataset]\ncaptures = 4\n')
    out = tmp_path / "c4"
    r = subprocess.run([*gen_cmd(out, 5)[:5], str(cfg), *gen_cmd(out, 5)[6:]], cwd=ROOT, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    four, one = read_labels(out), read_labels(clean_run)
    assert {r["captures"] for r in four} == {4} and {r["captures"] for r in one} == {1}
    strip = [{k: v for k, v in r.items() if k != "captures"} for r in four]
    assert strip == [{k: v for k, v in r.items() if k != "captures"} for r in one]
    assert not np.array_equal(read_image_rgb(out / four[0]["frame"]), read_image_rgb(clean_run / one[0]["frame"]))


def test_preview_contact_sheet(tmp_path, clean_run):
    from gen.core.io import read_image_rgb

    r = run_cli("preview", clean_run, "--out", tmp_path / "sheet.png")
    assert r.returncode == 0, r.stderr
    img = read_image_rgb(tmp_path / "sheet.png")
    assert img.shape[0] >= 256 and img.std() > 5.0


def test_torch_dataset_splits(clean_run):
    from train.data import FrameDataset

    tr, te = FrameDataset(clean_run, "train"), FrameDataset(clean_run, "test")
    assert len(tr) == 20 and len(te) == 5
    assert not {r["scene_id"] for r in tr.rows} & {r["scene_id"] for r in te.rows}
    x, y = tr[3]
    assert tuple(x.shape) == (3, 96, 96) and 0.0 <= float(x.min()) and float(x.max()) <= 1.0
    assert np.allclose(y.numpy(), tr.rows[3]["label"], atol=1e-7)


def test_missing_render_device_is_a_clear_error(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    r = run_cli("gen", "--config", DEFAULT_CONFIG, "--out", tmp_path / "o", "--sequences", "1", "--render-device", "cuda",
                *TINY)
    assert r.returncode == 2, r.stderr
    assert "--render-device" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "o").exists()
