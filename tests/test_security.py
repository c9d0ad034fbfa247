"""Loading shared files cannot run code or read outside the shared folder (issue 18).

docs/design.md#loading-shared-files-safely. One tiny real dataset (2 sequences at 64x64,
1 sample, ~1 s); the crafted files carry a payload that runs ``os.system("touch MARKER")``
when unpickled by plain ``torch.load``, and every CLI command that loads a checkpoint or
weights must refuse them with exit 2, one line on stderr, and no marker.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gen.core.errors import ProcamError

from conftest import DEFAULT_CONFIG, ROOT, run_cli


class Payload:
    """Unpickles to ``os.system("touch <marker>")``: runs if a loader builds arbitrary objects."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch '{self.marker}'",)


def _rewrite_checksums(root: Path) -> None:
    """Recompute a manifest's checksums, as someone crafting a consistent folder would."""
    from gen.core.io import checksums, write_json

    man = json.loads((root / "manifest.json").read_text())
    man["checksums"] = checksums(root)
    write_json(root / "manifest.json", man)


def _flip_byte(path: Path) -> None:
    b = bytearray(path.read_bytes())
    b[len(b) // 2] ^= 0x01
    path.write_bytes(bytes(b))


@pytest.fixture(scope="module")
def tiny_ds(tmp_path_factory):
    """A real dataset: 2 sequences x 5 frames at 64x64, 1 sample (1 train scene, 1 test)."""
    out = tmp_path_factory.mktemp("secds") / "ds"
    r = run_cli("gen", "--config", DEFAULT_CONFIG, "--out", out, "--sequences", "2", "--seed", "5",
                "--width", "64", "--height", "64", "--samples", "1")
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def crafted(tmp_path_factory):
    """A crafted checkpoint and a crafted weights file, and the marker their payload would create."""
    d = tmp_path_factory.mktemp("crafted")
    marker = d / "MARKER"
    ck = d / "crafted.pt"
    torch.save({"model": {}, "meta": Payload(marker), "epoch": 0}, ck)
    w = d / "weights.pt"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7), "bn1.weight": Payload(marker)}, w)
    run = d / "run"
    run.mkdir()
    shutil.copy(ck, run / "last.pt")
    return {"dir": d, "marker": marker, "checkpoint": ck, "weights": w, "run": run}


def test_the_payload_runs_under_an_unsafe_load(crafted, tmp_path):
    """Control: the crafted files are live (plain torch.load runs them), so refusing them means something."""
    marker = tmp_path / "control"
    f = tmp_path / "live.pt"
    torch.save({"model": {}, "meta": Payload(marker), "epoch": 0}, f)
    torch.load(f, weights_only=False)
    assert marker.exists()
    assert not crafted["marker"].exists()


#: Runs ``procam.cli.main(argv)`` (what the ``procam`` script calls) for each command in one
#: fresh interpreter, so torch is imported once: the exit code it returns and everything
#: written to stderr (warnings included; a traceback counts as one) per command, as JSON.
_DRIVER = """
import contextlib, io, json, sys, traceback
from procam.cli import main
out = {}
for name, argv in json.loads(sys.argv[1]).items():
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except BaseException:
            traceback.print_exc()
            rc = 'traceback'
    out[name] = [rc, err.getvalue()]
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def cli_runs(tiny_ds, crafted):
    """Every refusal through the CLI: ``procam predict`` as its own process (the issue's
    reproduction), the other commands through the driver above, both at once."""
    d = crafted["dir"]
    escape = d / "ds_escape"  # a label row that climbs out, with checksums made consistent
    shutil.copytree(tiny_ds, escape)
    lines = (escape / "labels.jsonl").read_text().splitlines()
    row = json.loads(lines[0])
    row["frame"] = "../outside.png"
    (escape / "labels.jsonl").write_text("\n".join([json.dumps(row), *lines[1:]]) + "\n")
    _rewrite_checksums(escape)
    flipped = d / "ds_flipped"
    shutil.copytree(tiny_ds, flipped)
    _flip_byte(flipped / "frames" / "000001_02.png")

    ck, w = crafted["checkpoint"], crafted["weights"]
    train = ["--backbone", "resnet18", "--input", "roi", "--roi-size", "32", "--max-steps", "1", "--workers", "0",
             "--batch-size", "2", "--device", "cpu"]
    cmds = {
        "eval": ["eval", "--model", ck, "--config", DEFAULT_CONFIG, "--trials", "1", "--out", d / "eval_out"],
        "gap": ["gap", "--model", ck, "--real", d / "no_real", "--sim", tiny_ds, "--out", d / "gap_out"],
        "train --weights": ["train", "--data", tiny_ds, "--out", d / "run_w", "--weights", w, *train],
        "train --resume": ["train", "--data", tiny_ds, "--out", crafted["run"], "--resume", "--weights", "none", *train],
        "label ../": ["train", "--data", escape, "--out", d / "run_esc", "--weights", "none", *train],
        "flipped byte": ["train", "--data", flipped, "--out", d / "run_flip", "--weights", "none", *train],
    }
    cmds = {k: [str(a) for a in v] for k, v in cmds.items()}
    run = dict(cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    predict = subprocess.Popen([sys.executable, "-m", "procam", "predict", "--model", str(ck), "--image",
                                str(tiny_ds / "frames" / "000000_00.png"), "--device", "cpu"], **run)
    driver = subprocess.Popen([sys.executable, "-c", _DRIVER, json.dumps(cmds)], **run)
    out_d, err_d = driver.communicate(timeout=300)
    assert driver.returncode == 0, err_d
    out = {k: tuple(v) for k, v in json.loads(out_d).items()}
    _, err_p = predict.communicate(timeout=300)
    out["predict"] = (predict.returncode, err_p)
    return out


def _refused(cli_runs, name):
    rc, err = cli_runs[name]
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1, err
    return err


@pytest.mark.parametrize("cmd, field", [("predict", "--model"), ("eval", "--model"), ("gap", "--model"),
                                        ("train --weights", "--weights"), ("train --resume", "--resume")])
def test_crafted_files_are_refused_and_never_run(cli_runs, crafted, cmd, field):
    err = _refused(cli_runs, cmd)
    assert f"error: {field}: refused" in err and "posix.system" in err, err
    assert not crafted["marker"].exists()
    d = crafted["dir"]
    assert not (d / "eval_out").exists() and not (d / "gap_out").exists() and not (d / "run_w").exists()


def test_a_label_row_that_climbs_out_is_refused(cli_runs, crafted):
    err = _refused(cli_runs, "label ../")
    assert "labels.jsonl: line 1: frame: climbs out" in err and "'../outside.png'" in err, err
    assert not (crafted["dir"] / "run_esc").exists()


def test_a_flipped_byte_in_a_frame_is_caught(cli_runs, crafted):
    err = _refused(cli_runs, "flipped byte")
    assert "--data: 1 of" in err and "frames/000001_02.png, sha256 differs" in err, err
    assert not (crafted["dir"] / "run_flip").exists()


def test_a_change_after_a_first_load_is_still_caught(tiny_ds, tmp_path):
    """The per-process memo of verified folders keys on file stats: a later change is re-hashed."""
    from gen.core.dataset_format import load_manifest

    ds = tmp_path / "ds"
    shutil.copytree(tiny_ds, ds)
    load_manifest(ds)
    _flip_byte(ds / "scenes" / "000000" / "bases.exr")
    with pytest.raises(ProcamError, match=r"scenes/000000/bases.exr, sha256 differs"):
        load_manifest(ds)
    (ds / "frames" / "000000_00.png").unlink()
    with pytest.raises(ProcamError, match=r"2 of \d+ files .*missing"):
        load_manifest(ds)


def test_existing_checkpoints_load_through_the_safe_path(tiny_ds, tmp_path):
    """A real training run's checkpoint (the format every procam version wrote) loads with
    weights_only=True, predicts like the model it saved, and serves as --weights."""
    from train.config import TrainConfig
    from train.loop import train
    from train.model import OffsetRegressor, load_backbone_weights, load_checkpoint, model_from_checkpoint

    cfg = TrainConfig(data=str(tiny_ds), out=str(tmp_path / "run"), backbone="resnet18", weights="none", input="roi",
                      roi_size=32, source="disk", max_steps=1, batch_size=2, workers=0, threads=1, device="cpu")
    train(cfg, progress=False)
    raw = torch.load(tmp_path / "run" / "last.pt", weights_only=True)  # torch's own safe loader accepts it as is
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ck["meta"]["manifest_hash"] == raw["meta"]["manifest_hash"] and ck["step"] == 1
    m = model_from_checkpoint(ck)
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(m(x), model_from_checkpoint(raw)(x))
    fresh = OffsetRegressor("resnet18", 2)
    load_backbone_weights(fresh, "resnet18", str(tmp_path / "run" / "last.pt"))
    assert torch.equal(fresh.net.conv1.weight, m.net.conv1.weight)
    assert not torch.equal(fresh.net.fc.weight, m.net.fc.weight)  # the head stays new


def test_gap_imagenet_weights_path_goes_through_the_same_loader(crafted):
    """``procam gap --imagenet-weights PATH`` loads through load_backbone_weights too."""
    from train.model import OffsetRegressor, load_backbone_weights

    with pytest.raises(ProcamError, match=r"^--imagenet-weights: refused: .*posix.system"):
        load_backbone_weights(OffsetRegressor("resnet18", 1), "resnet18", str(crafted["weights"]),
                              field="--imagenet-weights")
    assert not crafted["marker"].exists()


def test_foreign_plain_files_get_one_line_errors(tmp_path):
    from train.model import OffsetRegressor, load_backbone_weights, load_checkpoint, save_checkpoint

    sd = tmp_path / "sd.pt"
    torch.save({"a": torch.zeros(1)}, sd)
    with pytest.raises(ProcamError, match="not a procam checkpoint"):
        load_checkpoint(sd)
    m = OffsetRegressor("resnet18", 2)
    meta = {"backbone": "resnet34", "dof": "xy", "axes": ["x", "y"], "label_scale": 1000.0, "input": "roi",
            "full_size": 700, "roi_size": 64, "roi_side_m": 0.25}
    save_checkpoint(tmp_path / "mis.pt", m, None, None, 0, 0, meta, 1.0)  # meta says resnet34, tensors are resnet18
    with pytest.raises(ProcamError, match="do not fit a resnet34"):
        load_checkpoint(tmp_path / "mis.pt")
    (tmp_path / "text.pt").write_text("not a checkpoint")
    with pytest.raises(ProcamError, match="corrupt or foreign weights file"):
        load_backbone_weights(m, "resnet18", str(tmp_path / "text.pt"))
    torch.save({"conv1.weight": torch.zeros(8, 3, 3, 3)}, tmp_path / "shape.pt")
    with pytest.raises(ProcamError, match="tensor shapes differ"):
        load_backbone_weights(m, "resnet18", str(tmp_path / "shape.pt"))
    torch.save([torch.zeros(1)], tmp_path / "list.pt")
    with pytest.raises(ProcamError, match="not a state dict"):
        load_backbone_weights(m, "resnet18", str(tmp_path / "list.pt"))
    with pytest.raises(TypeError, match="plain values"):
        save_checkpoint(tmp_path / "x.pt", m, None, None, 0, 0, dict(meta, path=Path("p")), 1.0)
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.parametrize("rel, ok", [
    ("frames/000000_00.png", True), ("a/./b.png", True), ("..png", True), ("a..b/c", True),
    ("../outside.png", False), ("frames/../../outside.png", False), ("frames/..", False),
    ("/etc/passwd", False), ("\\\\server\\share\\x.png", False), ("C:\\x.png", False), ("C:x.png", False),
    ("frames\\..\\..\\x.png", False), ("", False), (None, False), (3, False),
])
def test_safe_join_known_answers(tmp_path, rel, ok):
    from gen.core.io import safe_join

    if ok:
        assert safe_join(tmp_path, rel, "row") == tmp_path / rel
    else:
        with pytest.raises(ProcamError, match=r"^row: "):
            safe_join(tmp_path, rel, "row")


def test_safe_join_refuses_a_symlink_out(tmp_path):
    from gen.core.io import safe_join

    root = tmp_path / "root"
    (root / "frames").mkdir(parents=True)
    (tmp_path / "secret.png").write_bytes(b"x")
    (root / "frames" / "a.png").symlink_to(tmp_path / "secret.png")
    (root / "frames" / "b.png").symlink_to(root / "frames" / "a.png")  # inside, but ends outside
    for rel in ("frames/a.png", "frames/b.png"):
        with pytest.raises(ProcamError, match="symbolic link"):
            safe_join(root, rel, "row")


def _normalized_capture(root: Path) -> Path:
    """A small normalized capture written by gen.sim2real.capture's own writers (what import-real writes)."""
    from gen.sim2real.capture import REAL_FORMAT, Capture, frame_row, write_manifest
    from gen.core.io import write_json, write_png, write_text

    K = np.array([[80.0, 0, 32], [0, 80.0, 32], [0, 0, 1]])
    Kp = np.array([[900.0, 0, 512], [0, 900.0, 384], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = -0.2
    cap = Capture((64, 64), K, np.zeros(0), (1024, 768), Kp, T, "tag36h11", 0, 0.1, 0.1, (1.0, 0.0, 0.0), "xy", False)
    corners = [[20, 20], [44, 20], [44, 44], [20, 44]]
    rows = []
    for k in range(2):
        rel = f"images/s000_{k:02d}.png"
        write_png(root / rel, np.full((64, 64, 3), 40 * k, np.uint8))
        rows.append(frame_row(cap, rel, "s0", k, [0.01 * k, 0.0], corners))
    write_json(root / "capture.json", cap.to_json_dict(REAL_FORMAT))
    write_text(root / "frames.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
    write_manifest(root, REAL_FORMAT, {"proxy": False, "counts": {"sequences": 1, "frames": 2}})
    return root


def test_capture_rows_stay_inside_and_match_their_checksums(tmp_path):
    from gen.sim2real.capture import load_real

    real = _normalized_capture(tmp_path / "real")
    cap, rows = load_real(real)
    assert [r["frame"] for r in rows] == ["images/s000_00.png", "images/s000_01.png"]

    flipped = tmp_path / "flipped"
    shutil.copytree(real, flipped)
    _flip_byte(flipped / "images" / "s000_01.png")
    with pytest.raises(ProcamError, match=r"^--real: 1 of 4 files .*images/s000_01.png, sha256 differs"):
        load_real(flipped)

    absolute = tmp_path / "absolute"
    shutil.copytree(real, absolute)
    rows[1]["frame"] = str(real / "images" / "s000_01.png")  # exists, but outside this folder
    (absolute / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    _rewrite_checksums(absolute)
    with pytest.raises(ProcamError, match=r"frames.jsonl: line 2: frame: is an absolute path") as e:
        load_real(absolute)
    assert "\n" not in str(e.value)

    listed = tmp_path / "listed"  # the manifest itself may not name a file outside the folder
    shutil.copytree(real, listed)
    man = json.loads((listed / "manifest.json").read_text())
    man["checksums"]["../real/capture.json"] = man["checksums"]["capture.json"]
    (listed / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ProcamError, match=r"manifest.json: checksums: climbs out"):
        load_real(listed)


def test_frames_csv_paths_stay_inside_the_capture(tmp_path):
    from gen.sim2real.capture import read_frames_csv

    csv = tmp_path / "frames.csv"
    csv.write_text("image,sequence,step,dx_m,dy_m,ambient\n"
                   "images/a.png,s0,0,0.01,0,\n"
                   "images/b.png,s0,1,0.005,0,../../home/ambient.png\n")
    with pytest.raises(ProcamError, match=r"frames.csv: line 3: ambient: climbs out .*'../../home/ambient.png'"):
        read_frames_csv(csv, "xy")
    csv.write_text("image,sequence,step,dx_m,dy_m\n/tmp/a.png,s0,0,0.01,0\n")
    with pytest.raises(ProcamError, match=r"frames.csv: line 2: image: is an absolute path"):
        read_frames_csv(csv, "xy")
