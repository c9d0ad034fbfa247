"""Spec round trips and input validation (no rendering)."""
import json

import pytest

from gen.config import config_from_dict, load_config, scene_from_config
from gen.core.errors import ProcamError
from gen.core.spec import SceneSpec

from conftest import DEFAULT_CONFIG, run_cli


def test_spec_json_round_trip_is_exact(small_spec):
    text = small_spec.to_json()
    back = SceneSpec.from_json(text)
    assert back == small_spec
    assert back.to_json() == text


def test_default_config_loads():
    spec = scene_from_config(load_config(DEFAULT_CONFIG))
    assert spec.camera.width == 700 and spec.tag.family == "tag36h11"


@pytest.mark.parametrize("data, field", [
    ({"camera": {"fov": 1.0}}, "camera.fov"),
    ({"tag": {"size_m": -0.1}}, "tag.size_m"),
    ({"tag": {"tag_id": 587}}, "tag.tag_id"),
    ({"camera": {"target": [0.0, 0.0, 5.0], "position": [0.0, 0.0, 1.0]}}, "camera"),
    ({"camera": {"position": [0.0, -0.55, 0.85], "target": [3.0, 0.0, 0.0]}}, "camera"),
    ({"projector": {"target": [2.0, 2.0, 0.0]}}, "projector"),
    ({"lights": [{"kind": "laser"}]}, "lights[0].kind"),
])
def test_bad_config_names_the_field(data, field):
    with pytest.raises(ProcamError) as e:
        scene_from_config(config_from_dict(data))
    assert e.value.field == field


@pytest.mark.parametrize("toml, field", [
    ("[camera]\nfov = 1.0\n", "camera.fov"),
    ("[tag]\nsize_m = -0.1\n", "tag.size_m"),
    ("[tag]\ntag_id = 1000\n", "tag.tag_id"),
    ("[camera]\ntarget = [3.0, 0.0, 0.0]\n", "camera"),
    ("[projector]\ntarget = [2.0, 2.0, 0.0]\n", "projector"),
])
def test_cli_bad_input_exits_2_with_one_line(tmp_path, toml, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    out = tmp_path / "out"
    r = run_cli("render-frame", "--config", cfg, "--offset", "0", "0", "--out", out)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], r.stderr
    assert not out.exists()  # nothing half-written


def test_cli_missing_config(tmp_path):
    r = run_cli("render-frame", "--config", tmp_path / "nope.toml", "--out", tmp_path / "o")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "--config" in r.stderr and "nope.toml" in r.stderr


def test_help_is_fast_and_light():
    import subprocess
    import sys
    import time

    code = "import sys, procam.cli; procam.cli.build_parser().format_help(); print(json.dumps(sorted(m for m in ('bpy','torch','cv2') if m in sys.modules)))"
    r = subprocess.run([sys.executable, "-c", "import json;" + code], capture_output=True, text=True)
    assert json.loads(r.stdout) == []
    t = time.perf_counter()
    r = run_cli("--help")
    assert r.returncode == 0 and "render-frame" in r.stdout
    assert time.perf_counter() - t < 2.0  # the bar; it takes about 0.3 s here (configs only: no bpy, torch, cv2)


def test_paper_preset_extends_default():
    from conftest import ROOT

    cfg = load_config(ROOT / "configs" / "paper.toml")
    base = load_config(DEFAULT_CONFIG)
    assert (cfg.dataset.sequences, cfg.dataset.test_fraction) == (100, 0.3)
    assert (cfg.camera.width, cfg.camera.height) == (700, 700)
    assert cfg.sequence.steps == 5 and cfg.sequence.offset_range_m == 0.04
    assert cfg.tag == base.tag and cfg.randomize == base.randomize  # inherited
    # the preset's bases are the library's named throughput bases (the demo uses them too)
    from gen.core.spec import RenderSettings

    assert {k: getattr(cfg.render, k) for k in RenderSettings.BASES_FIELDS} == RenderSettings.throughput_bases()
    assert base.render.with_bases_of(cfg.render).bases_samples == 4 and base.render.bases_samples == 16


def test_demo_scene_config_changes_only_the_bases_and_the_split():
    """The demo renders its bases (dataset and trials) with the throughput bases unless told
    otherwise, and keeps no test split; the scene draws themselves are default.toml's."""
    from gen.core.spec import RenderSettings
    from procam.demo import DemoConfig, demo_scene_config

    base = load_config(DEFAULT_CONFIG)
    fast = demo_scene_config(base, DemoConfig())
    assert {k: getattr(fast.render, k) for k in RenderSettings.BASES_FIELDS} == RenderSettings.throughput_bases()
    assert fast.dataset.test_fraction == 0.0 and base.dataset.test_fraction > 0
    assert fast.render.samples == base.render.samples and fast.randomize == base.randomize and fast.camera == base.camera
    own = demo_scene_config(base, DemoConfig(bases="config"))
    assert own.render == base.render


def test_extends_bad_parent(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('extends = "missing.toml"\n')
    with pytest.raises(ProcamError) as e:
        load_config(p)
    assert e.value.field == "extends"


def test_override_bases_samples_renders_the_bases_with_that_many():
    """A base takes at most ``samples`` (RenderSettings.bases), so asking for more bases
    samples than the config's ``samples`` must raise ``samples`` too, or the request would be
    capped silently (default.toml: samples 32, bases 16)."""
    from gen.config import override

    cfg = load_config(DEFAULT_CONFIG)
    assert cfg.render.bases().samples == 16
    assert override(cfg, bases_samples=128).render.bases().samples == 128
    assert override(cfg, bases_samples=8).render.bases().samples == 8
    assert override(cfg, bases_samples=8).render.samples == cfg.render.samples  # a lower count leaves samples
    with pytest.raises(ProcamError, match="--bases-samples"):
        override(cfg, bases_samples=0)


def test_demo_training_budget_known_answers():
    """The demo's training gets what is left of its minutes once generation is done, less the
    loop's estimate (trials x generation's time per sequence x LOOP_PER_SEQUENCE) and OTHER_S:
    10 min, 45 s spent on 12 sequences (3.75 s each), 6 trials: 600 - 45 - 6 x 3.75 x 4.5 - 45
    = 408.75 s, 6.8125 min. Never under 1 min; 0 when the demo has no budget."""
    from procam.demo import LOOP_PER_SEQUENCE, OTHER_S, train_budget_min

    assert (LOOP_PER_SEQUENCE, OTHER_S) == (4.5, 45.0)
    assert train_budget_min(10.0, 45.0, 3.75, 6) == 6.8125
    assert train_budget_min(10.0, 590.0, 5.0, 6) == 1.0
    assert train_budget_min(0.0, 60.0, 5.0, 6) == 0.0


@pytest.mark.parametrize("flag, value, field", [("--minutes", "-1", "minutes"), ("--sequences", "1", "sequences"),
                                               ("--trials", "0", "trials"), ("--lr", "-0.001", "lr"),
                                               ("--policies", "gray-code", "policies"),
                                               ("--policies", "geometric", "policies"),
                                               ("--coarse-fraction", "1", "coarse_fraction"),
                                               ("--echo", "0", "echo")])
def test_demo_bad_sizes_are_one_line_errors(tmp_path, flag, value, field):
    """`procam demo` with a bad size: exit 2, one line naming the field and value, before
    anything is generated or written (sequences: one of at least two must validate)."""
    r = run_cli("demo", flag, value, "--out", tmp_path / "d")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert field in r.stderr and value in r.stderr
    assert not (tmp_path / "d").exists()


def test_demo_loop_estimate_survives_a_resumed_dataset(tmp_path):
    """The loop's estimate uses generation's seconds per *rendered* sequence, kept in the
    demo's folder: 20 s over 4 rendered is 5 s; a resume that renders none (0.3 s) reads the
    kept 5 s, not 0.3 / 12; with nothing kept, GEN_S_PER_SEQUENCE_UNKNOWN."""
    from procam.demo import CLOCK_FILE, GEN_S_PER_SEQUENCE_UNKNOWN, gen_s_per_sequence

    assert gen_s_per_sequence(tmp_path / "a", 0.3, 0) == GEN_S_PER_SEQUENCE_UNKNOWN == 5.0
    (tmp_path / "b").mkdir()
    assert gen_s_per_sequence(tmp_path / "b", 20.0, 4) == 5.0
    assert (tmp_path / "b" / CLOCK_FILE).exists()
    assert gen_s_per_sequence(tmp_path / "b", 0.3, 0) == 5.0
    assert gen_s_per_sequence(tmp_path / "b", 9.0, 2) == 4.5  # a later run that renders measures anew
