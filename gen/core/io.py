"""File I/O: EXR (OpenEXR 3.5 API), PNG, JSON, all written atomically (temp + rename).

Reading shared folders safely (docs/design.md#loading-shared-files-safely): every path a
row names goes through :func:`safe_join`, and a folder is read only after
:func:`verify_checksums` has matched its files against the manifest.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path, PurePosixPath, PureWindowsPath

import cv2
import numpy as np
import OpenEXR

from gen.core.errors import ProcamError

_CH = "RGBA"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temp path beside ``path``; rename it over ``path`` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path, obj, indent: int | None = 1) -> None:
    write_text(path, json.dumps(obj, indent=indent) + "\n")


def write_png(path, img_u8: np.ndarray) -> None:
    """Write an (H, W, 3) RGB uint8 image (or (H, W) grey) as PNG, atomically."""
    img = np.asarray(img_u8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"could not write {path}")


def read_image_rgb(path) -> np.ndarray:
    """Read an 8-bit image as (H, W, 3) RGB uint8; raises ValueError if unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"unreadable image: {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_exr(path, layers: dict[str, np.ndarray], half: tuple[str, ...] | bool = True) -> None:
    """Write named layers to a single-part ZIP-compressed EXR, atomically.

    ``layers`` maps a name to (H, W) or (H, W, C) float arrays; channels are named
    ``name.R``, ``name.G``... (the layer ``""`` gives plain R, G, B). ``half`` is True
    (all half-float), False (all float32), or the names of the layers stored as half.
    """
    chans = {}
    for name, arr in layers.items():
        arr = np.asarray(arr)
        is_half = half is True or (isinstance(half, tuple) and name in half)
        dtype = np.float16 if is_half else np.float32
        if arr.ndim == 2:
            arr = arr[..., None]
        letters = "XYZ" if name.lower() in ("position", "normal") else _CH
        for c in range(arr.shape[2]):
            key = f"{name}.{letters[c]}" if name else letters[c]
            chans[key] = np.ascontiguousarray(arr[..., c].astype(dtype))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path, suffix=".exr") as tmp:
        with OpenEXR.File(header, chans) as f:
            f.write(str(tmp))


def read_exr(path) -> dict[str, np.ndarray]:
    """Read every part of an EXR into ``{layer: (H, W, C) float32}``.

    Blender's ``ViewLayer.`` prefix is dropped; channels named ``layer.X`` are grouped.
    """
    groups: dict[str, dict[str, np.ndarray]] = {}
    with OpenEXR.File(str(path), separate_channels=True) as f:
        for part in f.parts:
            for key, ch in part.channels.items():
                name = key[len("ViewLayer."):] if key.startswith("ViewLayer.") else key
                layer, _, c = name.rpartition(".")
                if c not in "RGBAXYZ" or len(c) != 1:
                    layer, c = name, "R"
                groups.setdefault(layer, {})[c] = ch.pixels
    out = {}
    for layer, chs in groups.items():
        order = [c for c in "RGBAXYZ" if c in chs]
        out[layer] = np.stack([chs[c].astype(np.float32) for c in order], axis=-1)
    return out


def safe_join(root, rel, where: str) -> Path:
    """``root / rel`` for a path read from a file inside ``root`` that stays inside it.

    Refused with a ProcamError naming ``where`` (e.g. ``labels.jsonl: line 3: frame``): a
    value that is not a non-empty string, an absolute path (POSIX or Windows), any ``..``
    component, or a path whose symbolic links lead outside ``root``.
    """
    if not isinstance(rel, str) or not rel or "\0" in rel:
        raise ProcamError(where, "expected a non-empty relative path", rel)
    if rel.startswith(("/", "\\")) or PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).drive:
        raise ProcamError(where, "is an absolute path; paths must be relative to the folder that lists them", rel)
    if ".." in rel.replace("\\", "/").split("/"):
        raise ProcamError(where, "climbs out of its folder ('..'); paths must stay inside it", rel)
    root = Path(root)
    path = root / rel
    real_root, real = root.resolve(), path.resolve()
    if real != real_root and real_root not in real.parents:
        raise ProcamError(where, "leads outside its folder through a symbolic link", rel)
    return path


def read_jsonl(path, root, path_keys: tuple[str, ...] = ()) -> list[dict]:
    """Rows of a JSON-lines file; the values of ``path_keys`` (when set) pass :func:`safe_join`.

    Errors name the file, the line and the key: ``DATASET/labels.jsonl: line 3: frame``.
    """
    path = Path(path)
    if not path.is_file():
        raise ProcamError(str(path), "missing")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise ProcamError(f"{path}: line {n}", f"invalid JSON ({e.msg})") from None
        if not isinstance(row, dict):
            raise ProcamError(f"{path}: line {n}", "expected a JSON object")
        for k in path_keys:
            if row.get(k) is not None:
                safe_join(root, row[k], f"{path}: line {n}: {k}")
        rows.append(row)
    return rows


def mismatched(root, sums: dict[str, str]) -> list[str]:
    """The files of ``sums`` (relative path -> sha256 hex) that are missing or differ under ``root``."""
    paths = {f: safe_join(root, f, f"{Path(root) / 'manifest.json'}: checksums") for f in sums}
    return [f for f, h in sums.items() if not paths[f].is_file() or sha256_file(paths[f]) != h]


_VERIFIED: set = set()  # folders verified in this process, keyed by path, checksums and file stats


def verify_checksums(root, sums, field: str, required: tuple[str, ...] = ()) -> None:
    """Refuse a folder whose files do not match its manifest's sha256 ``checksums``.

    Every listed path must pass :func:`safe_join`, ``required`` files (the ones whose rows
    name the others) must be listed, and every listed file must exist and hash as listed.
    Hashing runs at disk speed (docs/design.md#loading-shared-files-safely gives the
    cost); a folder whose listed files keep their size and mtime is hashed once per process.
    """
    root = Path(root)
    if not isinstance(sums, dict) or not all(isinstance(h, str) for h in sums.values()):
        raise ProcamError(field, "manifest.json has no checksums (sha256 per file); regenerate or re-import it", str(root))
    for f in required:
        if f not in sums:
            raise ProcamError(field, f"manifest.json's checksums do not cover {f}", str(root))
    stats = []
    for f in sorted(sums):
        p = safe_join(root, f, f"{root / 'manifest.json'}: checksums")
        try:
            st = p.stat()
            stats.append((f, sums[f], st.st_size, st.st_mtime_ns, st.st_ino))
        except OSError:
            stats.append((f, sums[f], None))
    key = (str(root.resolve()), tuple(stats))
    if key in _VERIFIED:
        return
    bad = mismatched(root, sums)
    if bad:
        why = "missing" if not (root / bad[0]).is_file() else "sha256 differs"
        raise ProcamError(field, f"{len(bad)} of {len(sums)} files do not match manifest.json's checksums "
                                 f"(first: {bad[0]}, {why})", str(root),
                          hint="the copy is corrupt or was changed; copy it again or regenerate it")
    _VERIFIED.add(key)


def checksums(root, manifest: str = "manifest.json") -> dict[str, str]:
    """sha256 of every file under ``root`` (relative path -> hex), but the manifest and dotfiles."""
    root = Path(root)
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.name != manifest and not p.name.startswith("."))
    return {str(p.relative_to(root)): sha256_file(p) for p in files}


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
