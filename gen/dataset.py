"""Dataset generation: seeded offset sequences written atomically, resumable.

The files and rows are :mod:`gen.core.dataset_format`'s; one scene's work is
:func:`gen.sequence.generate_scene`. Scene i draws from ``SeedSequence(seed).spawn(n)[i]``,
so any scene can be regenerated alone, and a resumed run writes the same labels as an
uninterrupted one.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from gen.core.dataset_format import FORMAT, MANIFEST, check_format, config_hash, read_labels, scene_id
from gen.core.errors import ProcamError
from gen.core.io import checksums, read_image_rgb, write_json, write_png, write_text
from gen.core.serde import to_dict
from gen.sequence import generate_scene, scene_done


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
    check_format(man, "--out", out)
    if man.get("config_hash") != config_hash(cfg) or man.get("seed") != seed:
        raise ProcamError("--out", "holds a dataset made with a different config or seed", str(out),
                          hint="use a new folder, or --resume with the same config and seed to finish it")
    return man


def prepare(cfg, out, seed: int, sequences: int | None = None, renderer: str | None = None,
            render_device: str | None = None, threads: int | None = None):
    """Validate the run and write its in-progress manifest; returns (cfg, manifest)."""
    from gen.config import config_from_dict
    from gen.core.versions import versions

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
    from gen.render import check_render_device

    check_render_device(cfg.render.device)
    manifest = {
        "format": FORMAT, "config_hash": config_hash(cfg), "seed": seed, "config": to_dict(cfg),
        "versions": versions(), "renderer": cfg.dataset.renderer, "complete": False,
    }
    write_json(out / MANIFEST, manifest)
    return cfg, manifest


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
        from gen.distributed import run_ray

        rss = run_ray(cfg, out, seed, todo, address=address, workers=workers, recycle_every=recycle_every,
                      progress=progress)
    elif executor == "local":
        for i in tqdm(todo, desc="scenes", unit="scene", disable=not progress, initial=n - len(todo), total=n):
            generate_scene(cfg, out, seed, i)
    else:
        raise ProcamError("--executor", "must be local or ray", executor)
    man = _finish(Path(out), manifest, n, cfg)
    return man if rss is None else dict(man, ray_worker_peak_rss_mb=rss)  # returned, not written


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
