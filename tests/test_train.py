"""Training smoke tests on a tiny generated dataset (CPU)."""
import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from gen.core.errors import ProcamError
from train.config import TrainConfig
from train.loop import train
from train.model import load_checkpoint, model_from_checkpoint

from conftest import DEFAULT_CONFIG, ROOT, run_cli


@pytest.fixture(scope="module")
def tiny_ds(tmp_path_factory):
    """6 sequences x 5 frames at 160x160 (4 train scenes, 2 test), transport renderer."""
    out = tmp_path_factory.mktemp("tinyds") / "ds"
    r = run_cli("gen", "--config", DEFAULT_CONFIG, "--out", out, "--sequences", "6", "--seed", "3",
                "--width", "160", "--height", "160", "--samples", "8")
    assert r.returncode == 0, r.stderr
    return out


def small_cfg(data, out, **kw):
    base = dict(data=str(data), out=str(out), backbone="resnet18", weights="none", input="roi", roi_size=64,
                source="disk", augment=False, epochs=1, batch_size=8, lr=2e-3, workers=0, threads=2, seed=0)
    base.update(kw)
    return TrainConfig(**base)


def test_training_loss_falls(tiny_ds, tmp_path):
    """ResNet-18 from scratch, ROI 64 px, 150 steps (30 epochs x 5 batches of 4) on the 20
    training frames, disk source, no augmentation. The L2 error on those frames, in eval
    mode, falls by at least 3x (seed 0: measured 12.1 mm -> 2.6 mm)."""
    from torch.utils.data import DataLoader

    from train.data import FrameDataset
    from train.data import InputTransform
    from train.loop import evaluate, make_meta
    from train.model import OffsetRegressor

    cfg = small_cfg(tiny_ds, tmp_path / "run", epochs=30, batch_size=4, lr=1e-3, val_fraction=0.0)
    ds = FrameDataset(tiny_ds, "train", InputTransform.from_meta(make_meta(cfg), train=False, corners="label"), cfg.label_scale)
    dl = DataLoader(ds, batch_size=20)
    torch.manual_seed(cfg.seed)
    before = evaluate(OffsetRegressor("resnet18", 2), dl, "cpu", cfg.label_scale, ["x", "y"])["val_l2_mean_mm"]
    train(cfg, progress=False)
    after_model = model_from_checkpoint(load_checkpoint(tmp_path / "run" / "last.pt"))
    after = evaluate(after_model, dl, "cpu", cfg.label_scale, ["x", "y"])["val_l2_mean_mm"]
    assert after < before / 3.0, (before, after)
    assert len((tmp_path / "run" / "metrics.csv").read_text().splitlines()) == 31


def test_validation_is_carved_from_training_scenes(tiny_ds, tmp_path):
    """best.pt is chosen on held-out *training* scenes: with 4 training scenes and
    val_fraction 0.25 the last one validates, the other three train, and no test-split scene
    is in either list. Validation detects the tag as at test time: every one of the val
    scene's 5 frames is either scored or counted as a miss, never cropped with the label."""
    from gen.core.dataset_format import read_labels

    train(small_cfg(tiny_ds, tmp_path / "run", max_steps=2, val_fraction=0.25), progress=False)
    meta = load_checkpoint(tmp_path / "run" / "best.pt")["meta"]
    train_ids = sorted({r["scene_id"] for r in read_labels(tiny_ds, "train")})
    test_ids = {r["scene_id"] for r in read_labels(tiny_ds, "test")}
    assert meta["train_scenes"] == train_ids[:3] and meta["val_scenes"] == train_ids[3:]
    assert not (set(meta["train_scenes"]) | set(meta["val_scenes"])) & test_ids
    import csv

    from gen.core.serde import raise_on_check

    (m,) = list(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    assert int(float(m["val_frames"])) + int(float(m["val_tag_misses"])) == 5, m
    with pytest.raises(ProcamError) as e:
        raise_on_check(TrainConfig(val_fraction=1.0))
    assert e.value.field == "val_fraction"


def _kill_and_resume(args, tmp_path):
    """Run ``procam train ARGS`` whole (a) and SIGKILLed after its first epoch then resumed (b);
    asserts b ends with a's weights and optimizer state; returns a's last checkpoint."""
    import signal
    import time

    r = run_cli("train", *args, "--out", tmp_path / "a")
    assert r.returncode == 0, r.stderr
    p = subprocess.Popen([sys.executable, "-m", "procam", "train", *map(str, args), "--out", str(tmp_path / "b")],
                         cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = tmp_path / "b" / "metrics.csv"
    deadline = time.time() + 300
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 2 and (tmp_path / "b" / "last.pt").exists()):
        assert p.poll() is None and time.time() < deadline, "training ended before it could be killed"
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    ck_b = load_checkpoint(tmp_path / "b" / "last.pt")
    assert ck_b["epoch"] < 2  # stopped before the end
    r = run_cli("train", *args, "--out", tmp_path / "b", "--resume")
    assert r.returncode == 0, r.stderr
    ck_a, ck_c = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    assert ck_c["epoch"] == ck_a["epoch"] == 2 and ck_c["step"] == ck_a["step"] == 24
    for k, v in ck_a["model"].items():
        assert torch.allclose(v.float(), ck_c["model"][k].float(), atol=1e-5), k
    sa, sc = ck_a["optimizer"]["state"], ck_c["optimizer"]["state"]
    assert sa.keys() == sc.keys()
    assert all(torch.allclose(sa[i]["exp_avg"], sc[i]["exp_avg"], atol=1e-6) for i in sa)
    return ck_a


def test_tagplane_kill_and_resume_with_persistent_workers(tiny_ds, tmp_path):
    """The tag-plane path (the default input) with a persistent DataLoader worker: epoch e's
    items are global indices e * n + i, so a SIGKILLed run resumed gives the uninterrupted
    run's weights (the workers' scene caches change nothing drawn). With the centroid head
    and the added-light channel, whose footprint masks ride in every batch."""
    args = ["--data", tiny_ds, "--backbone", "resnet18", "--weights", "none", "--tp-size", "48",
            "--tp-head", "centroid", "--tp-added-light",
            "--frames-per-epoch", "64", "--epochs", "3", "--batch-size", "8", "--workers", "1", "--threads", "2",
            "--val-frames", "4"]
    ck = _kill_and_resume(args, tmp_path)
    assert ck["meta"]["input"] == "tagplane" and ck["meta"]["tp_span"] == 2.0 and ck["meta"]["backbone"] == "resnet18"
    assert ck["meta"]["tp_head"] == "centroid" and ck["meta"]["in_channels"] == 7
    assert ck["meta"]["tp_specular_clamp"] == 1.5  # recorded: the added light at inference reads it
    # resuming with another crop would change the targets' units under the model: refused
    r = run_cli("train", *args, "--tp-span", "3.0", "--epochs", "4", "--out", tmp_path / "b", "--resume")
    assert r.returncode == 2 and "tp_span" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert ck["meta"]["tp_prior"] is True  # the default; the network would change under it
    r = run_cli("train", *args, "--no-tp-prior", "--epochs", "4", "--out", tmp_path / "b", "--resume")
    assert r.returncode == 2 and "tp_prior" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def _tiny_tagplane(tiny_ds, out) -> dict:
    """TrainConfig fields of a tiny tag-plane run on CPU: 16 items an epoch in batches of 8 (2 steps)."""
    return dict(data=str(tiny_ds), out=str(out), backbone="resnet18", weights="none", tp_size=48,
                frames_per_epoch=16, batch_size=8, workers=0, threads=1, val_frames=4, device="cpu")


def test_a_run_from_before_the_prior_resumes(tiny_ds, tmp_path):
    """A tag-plane run whose meta has no tp_prior (every run before it existed) is a run
    without the prior: it resumes with --no-tp-prior and is refused with the prior."""
    from gen.core.errors import ProcamError
    from train.config import TrainConfig
    from train.loop import train
    from train.model import load_checkpoint

    base = _tiny_tagplane(tiny_ds, tmp_path / "run")
    train(TrainConfig(**base, epochs=1, tp_prior=False), progress=False)
    ck = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    del ck["meta"]["tp_prior"]
    torch.save(ck, tmp_path / "run" / "last.pt")
    with pytest.raises(ProcamError, match="tp_prior = False"):
        train(TrainConfig(**base, epochs=2), resume=True, progress=False)
    train(TrainConfig(**base, epochs=2, tp_prior=False), resume=True, progress=False)
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 4


def test_checkpoint_round_trip_and_exact_resume(tiny_ds, tmp_path):
    """A run SIGKILLed after its first epochs and resumed ends with the same weights and
    optimizer state as an uninterrupted run (on-the-fly data: epoch e, item i is drawn
    from (seed, e, i), so nothing depends on when the process started)."""
    args = ["--data", tiny_ds, "--backbone", "resnet18", "--weights", "none", "--input", "roi", "--roi-size", "64",
            "--source", "onthefly", "--frames-per-epoch", "64", "--epochs", "3", "--batch-size", "8", "--workers", "0",
            "--threads", "2"]
    ck_a = _kill_and_resume(args, tmp_path)
    # the metrics file has one row per epoch, resumed rows included
    assert len((tmp_path / "b" / "metrics.csv").read_text().splitlines()) == 4
    # saving and loading gives identical predictions
    m1, m2 = model_from_checkpoint(ck_a), model_from_checkpoint(load_checkpoint(tmp_path / "a" / "last.pt"))
    x = torch.rand(2, 3, 64, 64)
    assert torch.equal(m1(x), m2(x))
    assert ck_a["meta"]["dof"] == "xy" and ck_a["meta"]["label_scale"] == 1000.0 and ck_a["meta"]["input"] == "roi"


def test_predict_cli_prints_the_correction(tiny_ds, tmp_path):
    train(small_cfg(tiny_ds, tmp_path / "run", max_steps=2), progress=False)
    from gen.core.dataset_format import read_labels
    from gen.core.io import read_image_rgb

    # a frame where the detector finds the tag at this tiny size (tag ~20 px)
    from gen.core.detect import find_tag

    rows = [r for r in read_labels(tiny_ds)
            if find_tag(read_image_rgb(tiny_ds / r["frame"]), r["tag_family"], r["tag_id"], ecc=False) is not None]
    assert rows
    row = rows[0]
    r = run_cli("predict", "--model", tmp_path / "run" / "best.pt", "--image", tiny_ds / row["frame"],
                "--tag-size", row["tag_size_m"], "--device", "cpu")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["correction"]) == {"x", "y"} and "m" in out["units"]
    # the printed correction is the network's output over the label scale (mm -> m), axis by
    # axis: recomputed here from the checkpoint's weights on the crop the detector's corners give
    from train.data import to_tensor
    from train.data import InputTransform
    from train.model import load_checkpoint, model_from_checkpoint

    ck = load_checkpoint(tmp_path / "run" / "best.pt")
    net = model_from_checkpoint(ck).eval()
    img = read_image_rgb(tiny_ds / row["frame"])
    corners = find_tag(img, row["tag_family"], row["tag_id"], ecc=False)
    x = InputTransform.from_meta(ck["meta"], train=False, corners="label")(
        img, {"tag_size_m": row["tag_size_m"], "tag_corners_px": corners.tolist()})
    with torch.no_grad():
        want = net(to_tensor(x)[None])[0].numpy() / ck["meta"]["label_scale"]
    got = np.array([out["correction"]["x"], out["correction"]["y"]])
    assert np.allclose(got, want, rtol=1e-4, atol=1e-9), (got, want)
    assert np.all(np.abs(got) < 0.5)  # metres: a 2-step model predicts about zero, never mm-scale numbers


def test_train_bad_input(tiny_ds, tmp_path):
    def fails(*args):
        r = run_cli("train", *args, "--backbone", "resnet18", "--weights", "none", "--input", "roi", "--max-steps", "1",
                    "--workers", "0")
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        return r.stderr

    assert "--data" in fails("--data", tmp_path / "nothing", "--out", tmp_path / "r1")
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "manifest.json").write_text("{not json")
    assert "--data" in fails("--data", corrupt, "--out", tmp_path / "r2")
    err = fails("--data", tiny_ds, "--out", tmp_path / "r6", "--tp-specular-clamp", "0.5")
    assert "tp_specular_clamp" in err and "0.5" in err and not (tmp_path / "r6").exists()
    err = fails("--data", tiny_ds, "--out", tmp_path / "r7", "--tp-echo", "0")
    assert "tp_echo" in err and "0" in err and not (tmp_path / "r7").exists()
    if not torch.cuda.is_available():
        assert "--device" in fails("--data", tiny_ds, "--out", tmp_path / "r3", "--device", "cuda")
    # corrupt checkpoint
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    r = run_cli("predict", "--model", tmp_path / "bad.pt", "--image", tiny_ds / "frames" / "000000_00.png")
    assert r.returncode == 2 and "--model" in r.stderr and "corrupt" in r.stderr
    r = run_cli("train", "--data", tiny_ds, "--out", tmp_path / "r4", "--resume", "--workers", "0")
    assert r.returncode == 2 and "--resume" in r.stderr
    # ImageNet weights without a network: a one-line hint
    # an empty torch cache and no reachable network (a proxy on a closed port) on any machine
    env = dict(os.environ, TORCH_HOME=str(tmp_path / "torch_home"), HTTPS_PROXY="http://127.0.0.1:9",
               HTTP_PROXY="http://127.0.0.1:9", https_proxy="http://127.0.0.1:9", http_proxy="http://127.0.0.1:9")
    r = subprocess.run([sys.executable, "-m", "procam", "train", "--data", str(tiny_ds), "--out", str(tmp_path / "r5"),
                        "--backbone", "resnet18", "--weights", "imagenet", "--max-steps", "1", "--workers", "0"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 2, r.stderr
    assert "--weights none" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_model_dof_must_match_the_data(tiny_ds, tmp_path):
    train(small_cfg(tiny_ds, tmp_path / "run", max_steps=1), progress=False)
    # a dataset with another dof, same run folder -> refused on resume
    other = tmp_path / "xyz.toml"
    other.write_text(DEFAULT_CONFIG.read_text().replace('dof = "xy"', 'dof = "xyz"'))
    ds2 = tmp_path / "ds_xyz"
    r = run_cli("gen", "--config", other, "--out", ds2, "--sequences", "2", "--width", "96", "--height", "96", "--samples", "2")
    assert r.returncode == 0, r.stderr
    with pytest.raises(ProcamError) as e:
        train(small_cfg(ds2, tmp_path / "run", max_steps=2), resume=True, progress=False)
    assert e.value.field == "--data" and "dof" in str(e.value)


def test_torchrun_two_cpu_processes_with_gloo(tiny_ds, tmp_path):
    """torchrun --nproc-per-node 2 -m train: DDP over gloo for a few steps; the loss is
    finite and falling is not asked of 4 steps, but rank 0 alone writes: one metrics row
    per epoch, one last.pt, no temp files."""
    import shutil as sh

    torchrun = sh.which("torchrun", path=str(ROOT / ".venv" / "bin")) or sh.which("torchrun")
    assert torchrun
    run = tmp_path / "ddp"
    r = subprocess.run([torchrun, "--standalone", "--nproc-per-node", "2", "-m", "train", "--data", str(tiny_ds),
                        "--out", str(run), "--backbone", "resnet18", "--weights", "none", "--input", "roi",
                        "--roi-size", "64", "--source", "onthefly", "--frames-per-epoch", "32", "--epochs", "2",
                        "--batch-size", "4", "--workers", "0", "--threads", "1", "--device", "cpu"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["world_size"] == 2 and out["step"] == 8  # 32 frames / (4 x 2 processes) x 2 epochs
    assert np.isfinite(out["train_loss"])
    assert len((run / "metrics.csv").read_text().splitlines()) == 3
    assert sorted(p.name for p in run.iterdir() if p.suffix == ".pt") == ["best.pt", "last.pt"]
    assert [p for p in run.rglob(".*") if p.is_file()] == []
    assert load_checkpoint(run / "last.pt")["epoch"] == 1


def test_time_budget_plan_has_known_answers():
    """plan_steps and RunClock on a fake clock, numbers worked by hand. 600 nominal steps, 100
    a epoch, 60 s of start-up, 128 validation items at batch 32, validations of 30 s.
    - 8 s a step: at step 25 (t = 260 s) a validation is estimated at 128 x 8 / 32 + 2 = 34 s;
      with 6 reserved 392 more steps fit (417), which needs 5, and with 5 reserved 396 fit:
      421. At epoch 1's end (t = 60 + 1600 + 30 = 1690 s) with 4 measured validations of
      30 s left, 223 more fit: 423, and the run ends at 60 + 423 x 8 + 4 x 30 = 3564 s.
    - 16 s a step for epoch 0, then 8 s (steal that goes away): 213 at step 25 (validations
      estimated at 66 s), unchanged at step 100; at step 200 (t = 2490 s) 127 more fit: 327.
    - 8 s, then 16 s from step 26: the epoch-end plans keep the budget; 40 s a step within the
      last epoch: the hard stop keeps it."""
    from train.budget import RunClock, plan_steps

    assert plan_steps(600, 25, 300.0, 8.0, 3600.0, 180.0) == 25 + 390
    assert plan_steps(600, 25, 300.0, 5.0, 3600.0, 180.0) == 600  # it fits: the nominal length
    assert plan_steps(600, 25, 3700.0, 8.0, 3600.0, 0.0) == 25  # spent: no step left
    t = [60.0]
    shape = dict(steps_per_epoch=100, val_items=128, batch_size=32)

    def run(clock, upto, step_s, start=0, totals=None):
        for s in range(start + 1, upto + 1):
            t[0] += step_s
            if clock.after_step(s, (s - 1) // 100):
                return s
            if s % 100 == 0:  # the epoch's end: plan again, then a validation with its checkpoints
                before = clock.phase(s)
                clock.epoch_end(s, (s - 1) // 100)
                assert clock.phase(s) == before  # a new length never makes the learning rate jump
                t[0] += 30.0
                clock.validated(30.0)
            if totals is not None and s in (25, 100, 200):
                totals.append(clock.total)
        return upto

    totals = []
    clock = RunClock(3600.0, 600, 0, **shape, now=lambda: t[0], started=0.0)
    assert run(clock, 600, 8.0, totals=totals) == 423 and totals == [421, 421, 423] and not clock.stopped
    assert t[0] == 3564.0 and clock.phase(423) == 1.0

    t[0], totals = 60.0, []
    clock = RunClock(3600.0, 600, 0, **shape, now=lambda: t[0], started=0.0)
    run(clock, 100, 16.0, totals=totals)
    assert run(clock, 600, 8.0, start=100, totals=totals) == 327 and totals == [213, 213, 327]
    assert t[0] + 30.0 <= 3600.0

    t[0] = 60.0
    clock = RunClock(3600.0, 600, 0, **shape, now=lambda: t[0], started=0.0)
    run(clock, 25, 8.0)
    end = run(clock, 600, 16.0, start=25)  # planned again at steps 100 and 200: 239, then 228
    assert clock.total == end == 228 and not clock.stopped
    assert t[0] + 30.0 <= 3600.0 < t[0] + 30.0 + 16.0  # its last validation fits, one more step would not
    # slower within the last epoch (40 s a step from step 411): the hard stop, within a step
    t[0] = 60.0
    clock = RunClock(3600.0, 600, 0, **shape, now=lambda: t[0], started=0.0)
    run(clock, 410, 8.0)
    end = run(clock, 600, 40.0, start=410)
    assert clock.stopped and clock.total == end < 423
    assert t[0] + 30.0 <= 3600.0 < t[0] + 30.0 + 40.0

    # a resumed run keeps the plan and counts the time already spent
    saved = clock.state()
    again = RunClock(3600.0, 600, end, saved=saved, **shape, now=lambda: 0.0)
    assert again.total == end and again.elapsed() == saved["spent_s"] and again.phase(end) == 1.0
    mid = RunClock(3600.0, 600, 0, saved={**saved, "total_steps": 500, "stopped": False}, **shape, now=lambda: 0.0)
    assert mid.phase(300) == clock.phi0 + (1 - clock.phi0) * (300 - clock.s0) / (500 - clock.s0)


def test_time_budget_binds_in_the_loop_and_changes_nothing_when_it_does_not(tiny_ds, tmp_path):
    """The real loop: a budget that does not bind gives the weights of no budget; one that
    binds (15 s for 400 nominal steps) ends the run early, at its recorded plan, within the
    budget. Tolerance: the budget holds to the last validation's time as estimated from the
    one before it (both about 0.1 s here), so 1 s of slack covers a noisy machine."""
    cfg = dict(epochs=6, batch_size=4, val_fraction=0.0)  # 6 epochs of 5 steps: planned at step 25
    train(small_cfg(tiny_ds, tmp_path / "a", time_budget_min=0.0, **cfg), progress=False)
    train(small_cfg(tiny_ds, tmp_path / "b", time_budget_min=60.0, **cfg), progress=False)
    a, b = (load_checkpoint(tmp_path / r / "last.pt") for r in "ab")
    assert a["step"] == b["step"] == 30 and a["plan"]["budget_s"] is None and b["plan"]["total_steps"] == 30
    assert all(torch.equal(v, b["model"][k]) for k, v in a["model"].items())

    binding = dict(epochs=200, val_fraction=0.0, time_budget_min=0.25)  # 400 steps of about 0.2 s
    train(small_cfg(tiny_ds, tmp_path / "c", **binding), progress=False)
    ck = load_checkpoint(tmp_path / "c" / "last.pt")
    plan = ck["plan"]
    assert ck["step"] == plan["total_steps"] < 400 and plan["budget_s"] == 15.0
    assert plan["spent_s"] <= 15.0 + 1.0, plan
    if not plan["stopped"]:  # planned and run to its end: the cosine reached 0 there
        assert ck["scheduler"]["_last_lr"][0] == 0.0
    # a finished run resumed takes no further step
    train(small_cfg(tiny_ds, tmp_path / "c", **binding), resume=True, progress=False)
    assert load_checkpoint(tmp_path / "c" / "last.pt")["step"] == ck["step"]


def test_brighter_rooms_relight_items_up_to_the_level_asked(tiny_ds):
    """``tp_light_level_max`` widens only the level an item is relit with: the dataset's own
    range (default.toml: 0.6-1.6) becomes (0.6, max), the other light ranges stay, 0 keeps the
    dataset's range, and validation items (built without it) keep it too. Known answer on the
    pixels: the same item (seed, index) relit brighter has, after the camera's metering, less
    projector light against the room, so its added light (train.tagplane.added_light, P/A) on
    the highlight falls. P/A scales as 1/level, and the mean of 1/level over a uniform level
    falls from ln(1.6/0.6)/1.0 = 0.98 to ln(4/0.6)/3.4 = 0.56, a ratio of 0.57; the bound, 0.8,
    leaves room for the scatter of a median over 40 items and for the plateau's clipping."""
    from train.data import train_val_scenes
    from train.tagplane import TagPlaneDataset, TagPlaneInput, added_light

    fit, _ = train_val_scenes(tiny_ds, 0.15)
    inp = TagPlaneInput(96, 2.0, 6.0, True)
    plain = TagPlaneDataset(tiny_ds, fit, 40, 1, inp, 0.0, do_augment=False)
    bright = TagPlaneDataset(tiny_ds, fit, 40, 1, inp, 0.0, do_augment=False, light_level_max=4.0)
    assert plain.relight.light_level == (0.6, 1.6) and bright.relight.light_level == (0.6, 4.0)
    assert dataclasses.replace(bright.relight, light_level=(0.6, 1.6)) == plain.relight
    assert TagPlaneDataset(tiny_ds, fit, 4, 1, inp, 0.0, light_level_max=0.0).relight == plain.relight
    levels = {}
    for name, ds in (("plain", plain), ("bright", bright)):
        lit = []
        for i in range(40):
            img, amb, origin, row, coarse, rng = ds.draw(i)
            x = inp.crop_pair(img, amb, np.asarray(row["tag_corners_px"], float), origin=tuple(int(v) for v in origin))
            L = added_light(x).astype(float) / 255.0
            lit.append(np.percentile(L, 97))  # the highlight's plateau where it is in the crop
        levels[name] = np.median(lit)
    g = {k: v / (1 - v) for k, v in levels.items()}  # back to P/A
    assert g["bright"] < 0.8 * g["plain"], g


def test_the_demos_checkpoint_holds_the_runs_last_step(tiny_ds, tmp_path):
    """`procam demo` evaluates procam.demo.DEMO_CHECKPOINT, which must be the weights after the
    run's last step (the end of its cosine), whichever epoch best.pt kept: 2 epochs of 16
    items in batches of 8 are 4 steps, the second epoch's last at a learning rate of 0."""
    from procam.demo import DEMO_CHECKPOINT
    from train.config import TrainConfig
    from train.loop import train
    from train.model import load_checkpoint

    train(TrainConfig(**_tiny_tagplane(tiny_ds, tmp_path / "run"), epochs=2), progress=False)
    ck = load_checkpoint(tmp_path / "run" / DEMO_CHECKPOINT)
    assert ck["step"] == 4 and ck["epoch"] == 1
    assert ck["scheduler"]["_last_lr"][0] == pytest.approx(0.0, abs=1e-12)


def test_echo_epochs_train_on_the_drawn_items_and_resume_inside_a_cycle(tiny_ds, tmp_path, monkeypatch):
    """TrainConfig.tp_echo = 2: epoch 1 trains on epoch 0's 16 items (the same targets, in a
    new order), epoch 2 draws its own; a run stopped after epoch 0 and resumed (so epoch 1
    has no cache and draws epoch 0's items again) ends with the uninterrupted run's weights
    and trained on the same batches in the same order."""
    import shutil

    import train.loop as loop
    import train.tagplane as tagplane

    seen = []  # (run, targets of each step)
    real_loss, real_save = tagplane.tagplane_loss, loop.save_checkpoint

    def spy(out, target, *a, **kw):
        seen[-1][1].append(target.clone())
        return real_loss(out, target, *a, **kw)

    def keep(path, *a, **kw):  # the run as it stood after epoch 0, as a kill would leave it
        real_save(path, *a, **kw)
        if path.name == "last.pt" and a[3] == 0 and seen[-1][0] == "a":
            shutil.copy(path, tmp_path / "epoch0.pt")

    monkeypatch.setattr(tagplane, "tagplane_loss", spy)
    monkeypatch.setattr(loop, "save_checkpoint", keep)
    seen.append(("a", []))
    train(TrainConfig(**_tiny_tagplane(tiny_ds, tmp_path / "a"), epochs=3, tp_echo=2), progress=False)
    steps = seen[-1][1]
    assert len(steps) == 6  # 3 epochs of 2 steps

    def rows(batches):
        return sorted(map(tuple, torch.cat(batches).tolist()))

    assert rows(steps[2:4]) == rows(steps[0:2])  # epoch 1: epoch 0's items
    assert not torch.equal(torch.cat(steps[2:4]), torch.cat(steps[0:2]))  # dealt out anew
    assert rows(steps[4:6]) != rows(steps[0:2])  # epoch 2 draws its own

    (tmp_path / "b").mkdir()
    shutil.copy(tmp_path / "epoch0.pt", tmp_path / "b" / "last.pt")
    seen.append(("b", []))
    train(TrainConfig(**_tiny_tagplane(tiny_ds, tmp_path / "b"), epochs=3, tp_echo=2), resume=True, progress=False)
    assert len(seen[-1][1]) == 4 and all(torch.equal(x, y) for x, y in zip(seen[-1][1], steps[2:]))
    a, b = (load_checkpoint(tmp_path / r / "last.pt") for r in "ab")
    assert a["step"] == b["step"] == 6
    for k, v in a["model"].items():
        assert torch.allclose(v.float(), b["model"][k].float(), atol=1e-5), k


def test_echo_epochs_are_planned_over_their_cycle():
    """RunClock(cycle = 2) on a fake clock: a drawn epoch of 10 steps at 8 s, then an echo
    epoch at 4 s, no validation items (2 s of checkpoints kept per epoch). After the drawn
    epoch the plan takes 8 s a step; after the echo epoch the mean of both epochs' steps, the
    first of each left out: (9 x 8 + 9 x 4) / 18 = 6 s. The plan at the echo epoch's end
    (t = 80 + 2 + 40 = 122 s, budget 300 s) reserves 2 s for each epoch still to end: 9 of
    the nominal 100 steps' (18 s), so floor(160 / 6) = 26 more steps fit (46), whose 4 epochs
    to end leave floor(170 / 6) = 28: 48. With cycle 1, the echo epoch's 4 s alone: 40 (60),
    then 5 epochs to end, floor(168 / 4) = 42: 62."""
    from train.budget import RunClock

    for cycle, want_s, want_total in ((2, 6.0, 48), (1, 4.0, 62)):
        t = [0.0]
        clock = RunClock(300.0, 100, 0, steps_per_epoch=10, val_items=0, batch_size=8, cycle=cycle,
                         now=lambda: t[0], started=0.0)
        for epoch, step_s in ((0, 8.0), (1, 4.0)):
            for s in range(epoch * 10 + 1, epoch * 10 + 11):
                t[0] += step_s
                clock.after_step(s, epoch)
            clock.epoch_end(epoch * 10 + 10, epoch)
            if epoch == 0:
                assert clock.step_s == 8.0
            t[0] += 2.0
            clock.validated(2.0)
        assert clock.step_s == want_s
        assert clock.total == want_total, (cycle, clock.total)


def test_cpu_autocast_resolves_by_the_cpu_and_the_device():
    """``off`` is float32 and ``bf16`` bfloat16 on the CPU; ``auto`` is bfloat16 exactly where
    the CPU has native bfloat16 arithmetic; CUDA never takes the CPU's autocast."""
    from train.config import cpu_bf16_native, resolve_cpu_autocast

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    for mode, want in (("off", False), ("bf16", True), ("auto", cpu_bf16_native())):
        cfg = TrainConfig(data="d", out="o", cpu_autocast=mode)
        assert resolve_cpu_autocast(cfg, cpu) is want, mode
        assert resolve_cpu_autocast(cfg, cuda) is False, mode
    with pytest.raises(ProcamError, match="cpu_autocast"):
        from gen.core.serde import from_dict

        from_dict(TrainConfig, {"data": "d", "out": "o", "cpu_autocast": "fp8"})


def test_bf16_autocast_trains_float32_weights_and_says_so(tiny_ds, tmp_path):
    """The same tiny tag-plane run (centroid head, 2 steps) in float32 and under bfloat16
    autocast: the checkpoint's meta names the precision; the weights stay float32 and finite;
    and they differ from the float32 run's (same seed, same items: only the arithmetic
    differs, so equal weights would mean the autocast never ran)."""
    base = _tiny_tagplane(tiny_ds, tmp_path / "a")
    train(TrainConfig(**base, epochs=1, cpu_autocast="off"), progress=False)
    train(TrainConfig(**{**base, "out": str(tmp_path / "b")}, epochs=1, cpu_autocast="bf16"), progress=False)
    a, b = (load_checkpoint(tmp_path / r / "last.pt") for r in "ab")
    assert a["meta"]["train_precision"] == "float32" and b["meta"]["train_precision"] == "bfloat16 autocast"
    assert a["step"] == b["step"] == 2
    for k, v in b["model"].items():
        assert v.dtype == a["model"][k].dtype, k
        if v.is_floating_point():
            assert v.dtype == torch.float32 and torch.isfinite(v).all(), k
    assert any(not torch.equal(v, b["model"][k]) for k, v in a["model"].items() if v.is_floating_point())
