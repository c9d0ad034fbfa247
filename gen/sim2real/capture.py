"""Real captures: the folder format a rig records, its validation, and the normalized copy.

A *capture* (what a rig writes, ``SRC``; documented in ``docs/capture_format.md``)::

    capture.json      camera K + distortion, projector K + resolution, calibrated
                      T_proj_from_cam, tag family/id/size, highlight size/colour, dof
    frames.csv        one row per image: image, sequence, step, the injected offset
                      (dx_m, dy_m[, dz_m, rx_rad, ry_rad, rz_rad]) and optionally ambient
                      (projector black), flat (projector white) and dark (projector
                      black again, for the lit frame: flat - dark)
    images/...        the camera images (PNG or JPEG, 8-bit RGB)

The injected offset follows the paper's data collection: the believed extrinsic the rig
used to place the highlight is ``geo.apply_offset(T_proj_from_cam, offset)``; the label a
model learns is ``-offset`` (docs/design.md, "Frames and sign conventions").

``import_real(SRC, REAL)`` validates every field and image and writes the *normalized*
capture (``REAL``): images undistorted to the pinhole K (so they match what the renderer
makes), one JSON row per frame with the same keys as a dataset's labels (``frames.jsonl``,
split ``"real"``), the tag corners detected per sequence, and a manifest with checksums.
Pure core: numpy/OpenCV only.
"""
from __future__ import annotations

import csv
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from gen.core import geometry as geo
from gen.core.errors import ProcamError
from gen.core.io import read_jsonl, safe_join, verify_checksums

SRC_FORMAT = "procam-capture/1"
REAL_FORMAT = "procam-real/1"
OFFSET_COLUMNS = {"x": "dx_m", "y": "dy_m", "z": "dz_m", "rx": "rx_rad", "ry": "ry_rad", "rz": "rz_rad"}
PROXY_NOTE = "PROXY: rendered by procam pseudo-real, not real data"


@dataclass(frozen=True)
class Capture:
    """The rig description in ``capture.json`` (numpy arrays; frames as in gen.core.geometry)."""

    camera_size: tuple[int, int]
    """Camera image (width, height) (px)."""
    K_cam: np.ndarray
    """Camera intrinsics (3, 3) (px)."""
    dist_cam: np.ndarray
    """OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]); zeros after import."""
    proj_size: tuple[int, int]
    """Projector image (width, height) (px)."""
    K_proj: np.ndarray
    """Projector intrinsics (3, 3) (px)."""
    T_proj_from_cam: np.ndarray
    """Calibrated extrinsic (4, 4) (m): camera frame -> projector frame."""
    tag_family: str
    """AprilTag family (tag36h11)."""
    tag_id: int
    """Tag id."""
    tag_size_m: float
    """Side of the tag's outer black square (m)."""
    highlight_size_m: float
    """Side of the projected square in the tag plane (m)."""
    highlight_color: tuple[float, float, float]
    """Highlight pattern value, projector RGB in [0, 1]."""
    dof: str
    """Offset axes: xy | xyz | 6dof."""
    proxy: bool
    """True for pseudo-real captures rendered by procam (never real data)."""
    captures: int = 1
    """Camera frames averaged into each image (the ambient and the step images): capture.json's
    optional ``captures``, 1 when absent. Recorded so that ``procam gap`` compares a capture
    with a synthetic set of the same protocol (DatasetConfig.captures)."""

    def to_json_dict(self, fmt: str, **extra) -> dict:
        return {
            "format": fmt, "proxy": self.proxy,
            "camera": {"width": self.camera_size[0], "height": self.camera_size[1], "K": self.K_cam.tolist(),
                       "dist": self.dist_cam.tolist()},
            "projector": {"width": self.proj_size[0], "height": self.proj_size[1], "K": self.K_proj.tolist()},
            "T_proj_from_cam": self.T_proj_from_cam.tolist(),
            "tag": {"family": self.tag_family, "id": self.tag_id, "size_m": self.tag_size_m},
            "highlight": {"size_m": self.highlight_size_m, "color": list(self.highlight_color)},
            "dof": self.dof, "captures": self.captures, **extra,
        }


def _get(d, path: str, fname: str):
    cur = d
    for k in path.split("."):
        if not isinstance(cur, dict) or k not in cur:
            raise ProcamError(f"{fname}: {path}", "missing")
        cur = cur[k]
    return cur


def _matrix(d, path, shape, fname):
    v = _get(d, path, fname)
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError):
        raise ProcamError(f"{fname}: {path}", f"expected a {shape[0]}x{shape[1]} matrix of numbers", v) from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ProcamError(f"{fname}: {path}", f"expected a finite {shape[0]}x{shape[1]} matrix", v)
    return a


def _number(d, path, fname, kind=float, positive=True):
    v = _get(d, path, fname)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (kind is int and not float(v).is_integer()):
        raise ProcamError(f"{fname}: {path}", f"expected {'an integer' if kind is int else 'a number'}", v)
    if positive and not v > 0:
        raise ProcamError(f"{fname}: {path}", "must be positive", v)
    return kind(v)


def _check_K(K, path, fname):
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1 and K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0):
        raise ProcamError(f"{fname}: {path}", "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", K.tolist())


def parse_capture(d: dict, fname: str = "capture.json") -> Capture:
    """Validate a capture.json dict; every error names the file and the dotted field."""
    from gen.core.spec import TAG_FAMILIES

    w, h = _number(d, "camera.width", fname, int), _number(d, "camera.height", fname, int)
    K = _matrix(d, "camera.K", (3, 3), fname)
    _check_K(K, "camera.K", fname)
    dist = d.get("camera", {}).get("dist", [])
    try:
        dist = np.asarray(dist, float).ravel()
    except (TypeError, ValueError):
        raise ProcamError(f"{fname}: camera.dist", "expected a list of numbers", dist) from None
    if len(dist) not in (0, 4, 5, 8) or not np.all(np.isfinite(dist)):
        raise ProcamError(f"{fname}: camera.dist", "expected 4, 5 or 8 OpenCV coefficients (k1 k2 p1 p2 [k3 ...])",
                          dist.tolist())
    pw, ph = _number(d, "projector.width", fname, int), _number(d, "projector.height", fname, int)
    Kp = _matrix(d, "projector.K", (3, 3), fname)
    _check_K(Kp, "projector.K", fname)
    T = _matrix(d, "T_proj_from_cam", (4, 4), fname)
    R = T[:3, :3]
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0 and np.allclose(T[3], [0, 0, 0, 1])):
        raise ProcamError(f"{fname}: T_proj_from_cam", "is not a rigid transform (rotation part not orthonormal)")
    fam = _get(d, "tag.family", fname)
    if fam not in TAG_FAMILIES:
        raise ProcamError(f"{fname}: tag.family", f"unsupported; known: {', '.join(TAG_FAMILIES)}", fam)
    tid = _number(d, "tag.id", fname, int, positive=False)
    if not 0 <= tid < TAG_FAMILIES[fam]:
        raise ProcamError(f"{fname}: tag.id", f"must lie in [0, {TAG_FAMILIES[fam] - 1}]", tid)
    size = _number(d, "tag.size_m", fname)
    hsize = _number(d, "highlight.size_m", fname)
    color = _get(d, "highlight.color", fname)
    if (not isinstance(color, list) or len(color) != 3 or any(isinstance(c, bool) or not isinstance(c, (int, float))
                                                               or not 0 <= c <= 1 for c in color)):
        raise ProcamError(f"{fname}: highlight.color", "expected 3 values in [0, 1] (projector RGB)", color)
    dof = d.get("dof", "xy")
    if dof not in geo.DOF_AXES:
        raise ProcamError(f"{fname}: dof", f"must be one of {', '.join(geo.DOF_AXES)}", dof)
    captures = _number(d, "captures", fname, int) if "captures" in d else 1
    return Capture((w, h), K, dist, (pw, ph), Kp, T, fam, tid, size, hsize, tuple(float(c) for c in color), dof,
                   bool(d.get("proxy", False)), captures)


def read_capture_json(path: Path) -> Capture:
    if not path.is_file():
        raise ProcamError(str(path), "missing (every capture needs capture.json)")
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ProcamError(str(path), f"invalid JSON: {e}") from None
    if not isinstance(d, dict):
        raise ProcamError(str(path), "expected a JSON object")
    return parse_capture(d, str(path))


def read_frames_csv(path: Path, dof: str) -> list[dict]:
    """Rows of frames.csv: image, sequence, step, the offset over ``dof``'s axes, ambient, flat, dark."""
    if not path.is_file():
        raise ProcamError(str(path), "missing (one row per image: image,sequence,step,dx_m,dy_m,...)")
    cols = [OFFSET_COLUMNS[a] for a in geo.DOF_AXES[dof]]
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        for c in ("image", "sequence", "step", *cols):
            if c not in header:
                raise ProcamError(f"{path}: {c}", f"missing column (header has {', '.join(header) or 'nothing'})")
        rows = []
        for n, r in enumerate(reader, start=2):
            try:
                off = [float(r[c]) for c in cols]
                step = int(r["step"])
            except (TypeError, ValueError):
                raise ProcamError(f"{path}: line {n}", "step must be an integer and offsets numbers",
                                  {k: r.get(k) for k in ("step", *cols)}) from None
            if not np.all(np.isfinite(off)):
                raise ProcamError(f"{path}: line {n}", "offsets must be finite", off)
            if not r["image"] or not r["sequence"]:
                raise ProcamError(f"{path}: line {n}", "image and sequence must not be empty")
            for k in ("image", "ambient", "flat", "dark"):
                if r.get(k):
                    safe_join(path.parent, r[k], f"{path}: line {n}: {k}")
            if r.get("flat") and not r.get("ambient"):
                raise ProcamError(f"{path}: line {n}: flat", "needs the row's ambient too (the tag in the projector's "
                                                             "light is their difference)", r["flat"])
            if r.get("dark") and not r.get("flat"):
                raise ProcamError(f"{path}: line {n}: dark", "is the flat image's black frame: give the row's flat too",
                                  r["dark"])
            rows.append({"image": r["image"], "sequence": r["sequence"], "step": step, "offset": off,
                         "ambient": (r.get("ambient") or None), "flat": (r.get("flat") or None),
                         "dark": (r.get("dark") or None)})
    if not rows:
        raise ProcamError(str(path), "has no frames")
    seen = set()
    for r in rows:
        key = (r["sequence"], r["step"])
        if key in seen:
            raise ProcamError(str(path), "duplicate (sequence, step)", list(key))
        seen.add(key)
    return rows


def _read_checked(path: Path, rel: str, size: tuple[int, int]) -> np.ndarray:
    from gen.core.io import read_image_rgb

    if not path.is_file():
        raise ProcamError(rel, "missing image file")
    try:
        img = read_image_rgb(path)
    except ValueError:
        raise ProcamError(rel, "unreadable image (not a PNG/JPEG OpenCV can decode)") from None
    if (img.shape[1], img.shape[0]) != tuple(size):
        raise ProcamError(rel, f"image size {img.shape[1]}x{img.shape[0]} does not match capture.json camera "
                               f"width x height {size[0]}x{size[1]}")
    return img


def undistort(img: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Image through the lens model removed, resampled onto the pinhole with the same K."""
    if dist.size == 0 or not np.any(dist):
        return img
    return cv2.undistort(img, K, dist, None, K)


def distort(img: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The inverse of :func:`undistort`: a pinhole image (H, W, C) as the lens would form it.

    For each output (distorted) pixel, ``cv2.undistortPoints`` finds where its ray meets
    the pinhole image, which is then sampled bilinearly.
    """
    h, w = img.shape[:2]
    uv = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-8)
    # OpenCV 5 folded 4.x's undistortPointsIter into undistortPoints(..., criteria)
    und = cv2.undistortPoints(uv, K, dist, R=np.eye(3), P=K, criteria=crit).reshape(h, w, 2)
    return cv2.remap(img, und[..., 0].astype(np.float32), und[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def lit_tag_corners(ambient: np.ndarray, flat: np.ndarray, family: str, tag_id: int, rel: str,
                    dark: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """``(corners (4, 2) px, source)`` of a sequence with an ambient (projector black) and a
    flat (projector white) image: the ambient's checked against the tag in the projector's
    light alone, ``flat`` less ``dark`` (a projector-black frame as averaged as the flat; None:
    the ambient) (gen.core.detect.find_tag_checked, as the closed loop and ``procam predict
    --flat`` do: gen.core.geometry.TAG_FRAME and FLAT_CHECK_PX); source ``ambient``, ``flat`` or
    ``fused``."""
    from gen.core.detect import find_tag_checked, flat_field_frame
    from gen.core.geometry import FLAT_CHECK_PX, TAG_FRAME

    c, source = find_tag_checked(ambient, flat_field_frame(flat, ambient if dark is None else dark), family, tag_id,
                                 FLAT_CHECK_PX, TAG_FRAME)
    if c is None:
        raise ProcamError(rel, f"no {family} tag with id {tag_id} found in its ambient or flat image")
    return c, source


def sequence_tag_corners(images: list[np.ndarray], cap: Capture, rel: str) -> np.ndarray:
    """The tag's corners (4, 2) px for a sequence (the tag does not move within one).

    Found with :func:`gen.core.detect.find_tag`, the rig's and the closed loop's detector
    (its metered, rescaled and colour-channel passes, then ECC over the tag's edges), in
    every image given; the median over the images where it is found (the highlight can hide
    the code in some). The detector is the rig's, so import reads the tags the rig reads
    (the plain detector refused seed 900's pseudo-real sequence 5, whose tag is found only in
    a colour channel: docs/design.md, "Tags under a coloured reflection")."""
    from gen.core.detect import find_tag

    found = [c for c in (find_tag(img, cap.tag_family, cap.tag_id) for img in images) if c is not None]
    if not found:
        raise ProcamError(rel, f"no {cap.tag_family} tag with id {cap.tag_id} found in any image of this sequence")
    return np.median(np.stack(found), axis=0)


def frame_row(cap: Capture, frame: str, sequence: str, step: int, offset, tag_corners_px, ambient=None,
              flat=None, tag_source: str = "detector", dark=None) -> dict:
    """One normalized frame row, with the keys of a dataset label row (gen.core.dataset_format)."""
    T_b = geo.apply_offset(cap.T_proj_from_cam, np.asarray(offset, float))
    return {
        "scene_id": sequence, "sequence": sequence, "step": step, "split": "real", "frame": frame, "ambient": ambient,
        "flat": flat, "dark": dark,
        "dof": cap.dof, "axes": list(geo.DOF_AXES[cap.dof]),
        "offset": [float(v) for v in offset], "label": [float(-v) for v in offset],
        "offset_units": "m (x, y, z), rad (rx, ry, rz); camera frame",
        "K_cam": cap.K_cam.tolist(), "K_proj": cap.K_proj.tolist(), "proj_size": list(cap.proj_size),
        "T_proj_from_cam_true": cap.T_proj_from_cam.tolist(), "T_proj_from_cam_believed": T_b.tolist(),
        "image_size": list(cap.camera_size), "tag_family": cap.tag_family, "tag_id": cap.tag_id,
        "tag_size_m": cap.tag_size_m, "highlight_size_m": cap.highlight_size_m,
        "highlight_color": list(cap.highlight_color),
        "tag_corners_px": np.asarray(tag_corners_px).tolist(), "tag_corners_source": tag_source,
    }


def require_new_out(out: Path, field: str = "--out") -> None:
    """ProcamError unless ``out`` is absent or an empty folder."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ProcamError(field, "already exists; choose a new folder (nothing was written)", str(out))


def _fresh_out(out: Path, field: str = "--out") -> Path:
    require_new_out(out, field)
    tmp = out.parent / f".{out.name}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    return tmp


def _publish(tmp: Path, out: Path) -> None:
    if out.exists():
        out.rmdir()  # empty (checked by _fresh_out)
    tmp.rename(out)


def write_manifest(root: Path, fmt: str, extra: dict) -> dict:
    from gen.core.io import checksums, write_json
    from gen.core.versions import versions

    man = {"format": fmt, "complete": True, **extra, "versions": versions(), "checksums": checksums(root)}
    write_json(root / "manifest.json", man)
    return man


PROXY_TRUTH_KEYS = ("highlight_corners_px", "highlight_corners_px_true_pose", "tag_corners_px")
"""What a PROXY capture's ``truth.jsonl`` gives each imported frame (``proxy_truth``), each
(4, 2) in pinhole camera px, the undistorted frame's: the highlight's true corners, where
they would be had the rig placed it with the tag's true pose, and the tag's true corners."""


def proxy_truth(src: Path) -> dict:
    """``{image: {key: corners (4, 2) list}}`` from a PROXY capture's ``truth.jsonl`` (written
    by ``procam pseudo-real``; a real rig has none, and a proxy made before 12-24's thirteenth
    session lacks a key: ``{}``), keys :data:`PROXY_TRUTH_KEYS`."""
    path = Path(src) / "truth.jsonl"
    if not path.is_file():
        return {}
    out = {}
    rows = read_jsonl(path, src)
    if rows and not all(k in rows[0] for k in PROXY_TRUTH_KEYS):
        return {}
    for n, t in enumerate(rows, start=1):
        try:
            out[t["image"]] = {k: np.asarray(t[k], float).reshape(4, 2).tolist() for k in PROXY_TRUTH_KEYS}
        except (KeyError, TypeError, ValueError):
            raise ProcamError(f"{path}: line {n}", f"expected image and 4 x 2 {' and '.join(PROXY_TRUTH_KEYS)}") from None
    return out


def import_real(src, out, progress: bool = True) -> dict:
    """Validate capture ``src`` and write its normalized copy to ``out``; returns the manifest.

    All validation happens before anything is written; the output is built in a hidden
    sibling folder and renamed into place at the end, so a failure leaves no ``out``. A PROXY
    capture's ground truth (:func:`proxy_truth`) goes with each of its frames as
    ``proxy_truth``, so ``procam gap`` can tell the model's error from the capture's labels'.
    """
    from tqdm import tqdm

    from gen.core.io import write_json, write_png, write_text

    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise ProcamError("SRC", "not a folder", str(src))
    cap = read_capture_json(src / "capture.json")
    rows = read_frames_csv(src / "frames.csv", cap.dof)
    # pass 1: every image (and ambient, flat, dark) readable and of the declared size
    for r in tqdm(rows, desc="check", unit="img", disable=not progress):
        for k in ("image", "ambient", "flat", "dark"):
            if r[k]:
                _read_checked(src / r[k], r[k], cap.camera_size)
    truth = proxy_truth(src) if cap.proxy else {}
    tmp = _fresh_out(out)
    try:
        seqs = list(dict.fromkeys(r["sequence"] for r in rows))
        norm_rows = []
        for si, seq in enumerate(tqdm(seqs, desc="import", unit="seq", disable=not progress)):
            rs = sorted((r for r in rows if r["sequence"] == seq), key=lambda r: r["step"])
            imgs = [undistort(_read_checked(src / r["image"], r["image"], cap.camera_size), cap.K_cam, cap.dist_cam)
                    for r in rs]
            amb_name = rs[0]["ambient"]
            amb = (undistort(_read_checked(src / amb_name, amb_name, cap.camera_size), cap.K_cam, cap.dist_cam)
                   if amb_name else None)
            flat, dark = ((undistort(_read_checked(src / rs[0][k], rs[0][k], cap.camera_size), cap.K_cam, cap.dist_cam)
                           if amb is not None and rs[0][k] else None) for k in ("flat", "dark"))
            where = f"sequence {seq!r} ({rs[0]['image']})"
            if flat is not None:  # the tag in the projector's light alone as well
                corners, source = lit_tag_corners(amb, flat, cap.tag_family, cap.tag_id, where, dark)
                source = {"ambient": "detector", "flat": "detector-lit", "fused": "detector-fused"}[source]
            else:
                corners, source = sequence_tag_corners([amb] if amb is not None else imgs, cap, where), "detector"
            amb_rel = flat_rel = dark_rel = None
            if amb is not None:
                amb_rel = f"ambient/s{si:03d}.png"
                write_png(tmp / amb_rel, amb)
            if flat is not None:
                flat_rel = f"flat/s{si:03d}.png"
                write_png(tmp / flat_rel, flat)
            if dark is not None:
                dark_rel = f"dark/s{si:03d}.png"
                write_png(tmp / dark_rel, dark)
            for r, img in zip(rs, imgs):
                rel = f"images/s{si:03d}_{r['step']:02d}.png"
                write_png(tmp / rel, img)
                row = frame_row(cap, rel, seq, r["step"], r["offset"], corners, amb_rel, flat_rel, source, dark_rel)
                row["source_image"] = r["image"]
                if r["image"] in truth:
                    row["proxy_truth"] = truth[r["image"]]
                norm_rows.append(row)
        norm = Capture(cap.camera_size, cap.K_cam, np.zeros(0), cap.proj_size, cap.K_proj, cap.T_proj_from_cam,
                       cap.tag_family, cap.tag_id, cap.tag_size_m, cap.highlight_size_m, cap.highlight_color, cap.dof,
                       cap.proxy, cap.captures)
        write_json(tmp / "capture.json", norm.to_json_dict(REAL_FORMAT, undistorted_from=cap.dist_cam.tolist(),
                                                           **({"note": PROXY_NOTE} if cap.proxy else {})))
        write_text(tmp / "frames.jsonl", "".join(json.dumps(r) + "\n" for r in norm_rows))
        man = write_manifest(tmp, REAL_FORMAT, {"source": str(src.resolve()), "proxy": cap.proxy,
                                                "counts": {"sequences": len(seqs), "frames": len(norm_rows)}})
        _publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return man


def load_real(root, field: str = "--real") -> tuple[Capture, list[dict]]:
    """A normalized capture (``procam import-real`` or ``twin`` output): (Capture, frame rows).

    Refused unless its files match the manifest's checksums and every row's frame,
    ambient, flat and dark stay inside ``root`` (docs/design.md#loading-shared-files-safely)."""
    root = Path(root)
    m = root / "manifest.json"
    if not m.is_file():
        raise ProcamError(field, "no imported capture here (manifest.json missing; run procam import-real)", str(root))
    try:
        man = json.loads(m.read_text())
    except json.JSONDecodeError as e:
        raise ProcamError(field, f"corrupt manifest.json: {e}", str(root)) from None
    if man.get("format") != REAL_FORMAT or not man.get("complete"):
        raise ProcamError(field, f"not a {REAL_FORMAT} folder (run procam import-real first)", str(root))
    verify_checksums(root, man.get("checksums"), field, required=("capture.json", "frames.jsonl"))
    cap = read_capture_json(root / "capture.json")
    return cap, read_jsonl(root / "frames.jsonl", root, ("frame", "ambient", "flat", "dark"))
