"""The dataset format: one pure module that gen writes and train and eval read.

Layout (docs/design.md, "Dataset layout")::

    DATASET/manifest.json             format, config (+ hash), seed, versions, counts, split, checksums
    DATASET/scenes/<id>/spec.json     the exact scene; bases.exr (transport renderer)
    DATASET/scenes/<id>/labels.jsonl  that scene's rows, written last (= scene done)
    DATASET/frames/<id>_<kk>.png      sRGB frames (and .exr when asked)
    DATASET/labels.jsonl              all rows, in scene order, written at the end

A label row is :func:`frame_labels` plus ``scene_id``, ``step`` (the frame's index in its
sequence), ``split``, ``frame`` (path relative to DATASET), ``camera_pipeline`` and
``factors``. Reading verifies every checksum (docs/design.md, "Loading shared files safely").
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from gen.core import geometry as geo
from gen.core import pattern as pat
from gen.core.errors import ProcamError
from gen.core.io import mismatched, read_jsonl, verify_checksums
from gen.core.serde import to_dict
from gen.core.spec import SceneSpec

MANIFEST = "manifest.json"
"""The manifest's file name inside DATASET."""
FORMAT = "procam-dataset/3"
"""The format tag a reader requires in ``manifest["format"]``. 3: each scene's exposure is
metered from its transport bases (gen.render.meter_scene), whose 4-sample render is denoised
by OpenImageDenoise directly (gen.denoise), so a scene's ``meter_gain`` label and its frames
differ from format 2's. 2: the Python 3.13 stack (bpy 5.3.1, numpy 2.5); its labels differ
from format 1's in the last bits (numpy 2's float kernels)."""

RETIRED = {"procam-dataset/1": "made by procam on Python 3.11 (bpy 5.0.1, numpy 1.26): its labels differ "
                               "in the last bits and its frames come from Blender 5.0",
           "procam-dataset/2": "metered by a separate small render and with 16-sample bases: its meter_gain "
                               "labels and frames differ"}
"""Older formats a reader refuses, and why."""


def check_format(man: dict, field: str, root) -> None:
    """ProcamError naming ``field`` unless manifest ``man`` is of :data:`FORMAT`."""
    fmt = man.get("format")
    if fmt in RETIRED:
        raise ProcamError(field, f"dataset of format {fmt}, {RETIRED[fmt]}; this procam reads {FORMAT}",
                          str(root), hint="regenerate it with procam gen (same config and seed)")
    if fmt != FORMAT:
        raise ProcamError(field, f"not a procam dataset of format {FORMAT} (format: {fmt})", str(root))


def config_hash(cfg) -> str:
    """Hash of the whole validated config (the count too: it sets the split).

    Optional randomize ranges left unset (None) are left out, so adding such a field to
    RandomizeConfig keeps the hash of every existing dataset (and its --resume)."""
    d = to_dict(cfg)
    d["randomize"] = {k: v for k, v in d["randomize"].items() if v is not None}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def scene_id(index: int) -> str:
    """The id (and folder name) of scene ``index``."""
    return f"{index:06d}"


def split_of(index: int, n: int, test_fraction: float) -> str:
    """``train`` or ``test`` for scene ``index`` of ``n``: the last ``test_fraction`` are test."""
    n_train = int(round(n * (1.0 - test_fraction)))
    return "train" if index < n_train else "test"


def frame_labels(spec: SceneSpec, T_proj_from_cam_believed: np.ndarray,
                 T_cam_from_tag: np.ndarray | None = None, dof: str = "xy") -> dict:
    """Ground truth of one frame, JSON-ready (units in the key names; docs/design.md, "Dataset layout").

    ``offset`` = error of the believed extrinsic (believed = true ⊕ offset), ``label`` =
    the correction (believed ⊕ label = true), both over ``dof``'s axes, m and rad.
    """
    err = geo.extrinsic_error(T_proj_from_cam_believed, spec.projector.T)
    n = len(geo.DOF_AXES[dof])
    return {
        "dof": dof,
        "axes": list(geo.DOF_AXES[dof]),
        "offset": [float(v) for v in err[:n]],
        "label": [float(-v) for v in err[:n]],
        "offset_units": "m (x, y, z), rad (rx, ry, rz); camera frame",
        "K_cam": spec.camera.K.tolist(),
        "K_proj": spec.projector.K.tolist(),
        "proj_size": [spec.projector.width, spec.projector.height],
        "T_proj_from_cam_true": spec.projector.T.tolist(),
        "T_proj_from_cam_believed": np.asarray(T_proj_from_cam_believed).tolist(),
        "image_size": [spec.camera.width, spec.camera.height],
        "tag_family": spec.tag.family,
        "tag_id": spec.tag.tag_id,
        "tag_size_m": spec.tag.size_m,
        "highlight_size_m": spec.highlight.size_m,
        "highlight_color": list(spec.highlight.color),
        "tag_corners_px": pat.tag_corners_px(spec).tolist(),
        "highlight_corners_px": pat.highlight_corners_px(spec, T_proj_from_cam_believed, T_cam_from_tag).tolist(),
    }


def load_manifest(root) -> dict:
    """The manifest of a complete dataset; ProcamError if missing, corrupt or incomplete."""
    m = Path(root) / MANIFEST
    if not m.is_file():
        raise ProcamError("--data", "no procam dataset here (manifest.json missing)", str(root))
    try:
        man = json.loads(m.read_text())
    except json.JSONDecodeError as e:
        raise ProcamError("--data", f"corrupt manifest.json: {e}", str(root)) from None
    check_format(man, "--data", root)
    if not man.get("complete"):
        raise ProcamError("--data", "dataset is incomplete; rerun procam gen to finish it", str(root))
    verify_checksums(root, man.get("checksums"), "--data", required=("labels.jsonl",))  # docs/design.md#loading-shared-files-safely
    return man


def read_labels(root, split: str | None = None) -> list[dict]:
    """Label rows of ``split`` (None/all: every row); frame and scene_id must stay inside ``root``."""
    rows = read_jsonl(Path(root) / "labels.jsonl", root, ("frame", "scene_id"))
    return [r for r in rows if split in (None, "all") or r["split"] == split]


def verify(root) -> list[str]:
    """Files whose checksum does not match the manifest (empty when all verify)."""
    man = json.loads((Path(root) / MANIFEST).read_text())
    return mismatched(root, man["checksums"])
