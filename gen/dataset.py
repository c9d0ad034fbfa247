"""Dataset generation: seeded offset sequences written atomically, resumable.

Layout (DESIGN.md)::

    DATASET/manifest.json           config, seed, versions, counts, split, checksums
    DATASET/scenes/<id>/spec.json   the exact scene; bases.exr (transport renderer)
    DATASET/scenes/<id>/labels.jsonl  that scene's rows, written last (= scene done)
    DATASET/frames/<id>_<step>.png  sRGB frames (and .exr when asked)
    DATASET/labels.jsonl            all rows, in scene order, written at the end

Scene i draws from ``SeedSequence(seed).spawn(n)[i]``, so any scene can be regenerated
alone, and a resumed run writes the same labels as an uninterrupted one.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from . import geometry as geo
from .errors import ProcamError
from .io import (checksums, mismatched, read_image_rgb, read_jsonl, verify_checksums, write_exr, write_json,
                 write_png, write_text)
from .serde import to_dict

MANIFEST = "manifest.json"
FORMAT = "procam-dataset/1"


def config_hash(cfg) -> str:
    """Hash of the whole validated config (the count too: it sets the split).

    Optional randomize ranges left unset (None) are left out, so adding such a field to
    RandomizeConfig keeps the hash of every existing dataset (and its --resume)."""
    d = to_dict(cfg)
    d["randomize"] = {k: v for k, v in d["randomize"].items() if v is not None}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def scene_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of scene ``index`` of a run with ``seed`` (independent of the count)."""
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(index,)))


def scene_id(index: int) -> str:
    return f"{index:06d}"


def _split(index: int, n: int, test_fraction: float) -> str:
    n_train = int(round(n * (1.0 - test_fraction)))
    return "train" if index < n_train else "test"


def check_out_dir(out: Path, cfg, seed: int) -> dict | None:
    """Refuse an --out that holds another dataset; return its manifest when resuming."""
    m = out / MANIFEST
    if not out.exists():
        return None
    if not out.is_dir():
        raise ProcamError("--out", "exists and is not a directory", str(out))
    if not m.exists():
        if any(out.iterdir()):
            raise ProcamError("--out", "is a non-empty folder without a procam manifest", str(out),
                              hint="choose a new folder")
        return None
    man = json.loads(m.read_text())
    if man.get("config_hash") != config_hash(cfg) or man.get("seed") != seed:
        raise ProcamError("--out", "holds a dataset made with a different config or seed", str(out),
                          hint="use a new folder, or --resume with the same config and seed to finish it")
    return man


def prepare(cfg, out, seed: int, sequences: int | None = None, renderer: str | None = None,
            render_device: str | None = None, threads: int | None = None):
    """Validate the run and write its in-progress manifest; returns (cfg, manifest)."""
    from .config import config_from_dict
    from .versions import versions

    d = {}
    if sequences is not None:
        d["sequences"] = sequences
    if renderer is not None:
        d["renderer"] = renderer
    if d:
        cfg = dataclasses.replace(cfg, dataset=dataclasses.replace(cfg.dataset, **d))
    if render_device is not None:
        cfg = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, device=render_device))
    if threads is not None:
        cfg = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, threads=threads))
    cfg = config_from_dict(to_dict(cfg))  # validate overrides like a file
    if seed < 0:
        raise ProcamError("--seed", "must be >= 0", seed)
    out = Path(out)
    check_out_dir(out, cfg, seed)
    from .render import check_render_device

    check_render_device(cfg.render.device)
    manifest = {
        "format": FORMAT, "config_hash": config_hash(cfg), "seed": seed, "config": to_dict(cfg),
        "versions": versions(), "renderer": cfg.dataset.renderer, "complete": False,
    }
    write_json(out / MANIFEST, manifest)
    return cfg, manifest


def scene_done(out, i: int) -> bool:
    return (Path(out) / "scenes" / scene_id(i) / "labels.jsonl").exists()


def generate_scene(cfg, out, seed: int, i: int) -> str:
    """Render and write scene ``i`` of a run (idempotent: a finished scene is skipped).

    Everything is drawn from :func:`scene_rng` (seed, i), so the result does not depend on
    which process or machine makes it.
    """
    from .camera_pipeline import apply
    from .labels import frame_labels
    from .randomize import sample_config
    from .render import FrameRenderer, lock_exposure

    out = Path(out)
    sid = scene_id(i)
    sdir = out / "scenes" / sid
    if scene_done(out, i):
        return sid
    n, seq = cfg.dataset.sequences, cfg.sequence
    rng = scene_rng(seed, i)
    spec, pipe, factors = sample_config(cfg, rng)
    o0 = _draw_initial(rng, seq)
    frame_rng = np.random.default_rng(rng.integers(0, 2**63 - 1))
    pipe = lock_exposure(cfg, spec, pipe)  # exposure locked per scene (no draws)
    write_text(sdir / "spec.json", spec.to_json() + "\n")
    fr = FrameRenderer(spec, cfg.render, cfg.dataset.renderer)
    if cfg.dataset.renderer == "transport":
        fr.compositor.bases.save(sdir / "bases.exr")
    rows = []
    for k, off in enumerate(seq.offsets(o0)):
        T_b = geo.apply_offset(spec.projector.T, off)
        linear = fr.frame(T_b)
        name = f"frames/{sid}_{k:02d}.png"
        write_png(out / name, apply(linear, pipe, frame_rng))
        if cfg.dataset.write_exr:
            write_exr(out / name.replace(".png", ".exr"), {"": linear})
        row = {"scene_id": sid, "step": k, "split": _split(i, n, cfg.dataset.test_fraction), "frame": name}
        row.update(frame_labels(spec, T_b, dof=seq.dof))
        row["camera_pipeline"] = to_dict(pipe)
        row["factors"] = factors
        rows.append(row)
    write_text(sdir / "labels.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
    return sid


def generate(cfg, out, seed: int, sequences: int | None = None, renderer: str | None = None,
             resume: bool = False, progress: bool = True, executor: str = "local", address: str | None = None,
             workers: int = 2, recycle_every: int = 20, render_device: str | None = None,
             threads: int | None = None) -> dict:
    """Generate (or finish) a dataset; returns its manifest.

    A folder holding the same config and seed always carries on (``resume`` is accepted
    for the CLI's --resume and changes nothing). ``executor="local"`` renders in this process; ``"ray"`` shards scenes over Ray tasks
    (gen.distributed). Both write the same files for the same seed.
    """
    from tqdm import tqdm

    cfg, manifest = prepare(cfg, out, seed, sequences, renderer, render_device, threads)
    n = cfg.dataset.sequences
    todo = [i for i in range(n) if not scene_done(out, i)]
    rss = None
    if executor == "ray":
        from .distributed import run_ray

        rss = run_ray(cfg, out, seed, todo, address=address, workers=workers, recycle_every=recycle_every,
                      progress=progress)
    elif executor == "local":
        for i in tqdm(todo, desc="scenes", unit="scene", disable=not progress, initial=n - len(todo), total=n):
            generate_scene(cfg, out, seed, i)
    else:
        raise ProcamError("--executor", "must be local or ray", executor)
    man = _finish(Path(out), manifest, n, cfg)
    return man if rss is None else dict(man, ray_worker_peak_rss_mb=rss)  # returned, not written


def _draw_initial(rng, seq) -> np.ndarray:
    from .transport import draw_offset

    return draw_offset(rng, seq.dof, seq.offset_range_m, seq.rot_range_rad)


def _finish(out: Path, manifest: dict, n: int, cfg) -> dict:
    lines = []
    for i in range(n):
        lines.append((out / "scenes" / scene_id(i) / "labels.jsonl").read_text())
    write_text(out / "labels.jsonl", "".join(lines))
    rows = [json.loads(l) for l in "".join(lines).splitlines()]
    manifest = dict(manifest)
    manifest.update(
        complete=True,
        counts={"sequences": n, "frames": len(rows),
                "train_frames": sum(r["split"] == "train" for r in rows),
                "test_frames": sum(r["split"] == "test" for r in rows)},
        split={"train": sorted({r["scene_id"] for r in rows if r["split"] == "train"}),
               "test": sorted({r["scene_id"] for r in rows if r["split"] == "test"})},
        checksums=checksums(out, MANIFEST),
    )
    write_json(out / MANIFEST, manifest)
    return manifest


def load_manifest(root) -> dict:
    """The manifest of a complete dataset; ProcamError if missing, corrupt or incomplete."""
    m = Path(root) / MANIFEST
    if not m.is_file():
        raise ProcamError("--data", "no procam dataset here (manifest.json missing)", str(root))
    try:
        man = json.loads(m.read_text())
    except json.JSONDecodeError as e:
        raise ProcamError("--data", f"corrupt manifest.json: {e}", str(root)) from None
    if man.get("format") != FORMAT or not man.get("complete"):
        raise ProcamError("--data", "dataset is incomplete or of another format; rerun procam gen", str(root))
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


def contact_sheet(root, out, n: int = 16, cols: int = 4, tile: int = 256) -> Path:
    """A PNG grid of up to ``n`` frames with their offsets (mm) written on them."""
    import cv2

    rows = read_labels(root)
    if not rows:
        raise ProcamError("DATASET", "has no frames", str(root))
    idx = np.linspace(0, len(rows) - 1, min(n, len(rows))).round().astype(int)
    tiles = []
    for i in idx:
        r = rows[i]
        img = cv2.resize(read_image_rgb(Path(root) / r["frame"]), (tile, tile), interpolation=cv2.INTER_AREA)
        txt = " ".join(f"{1e3 * v:+.1f}" for v in r["offset"][:3]) + " mm"
        for color, th in (((0, 0, 0), 3), ((255, 255, 255), 1)):
            cv2.putText(img, f"{r['scene_id']}/{r['step']} {r['split']}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, th, cv2.LINE_AA)
            cv2.putText(img, txt, (6, tile - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, th, cv2.LINE_AA)
        tiles.append(img)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    sheet = np.vstack([np.hstack(tiles[k:k + cols]) for k in range(0, len(tiles), cols)])
    write_png(out, sheet)
    return Path(out)
