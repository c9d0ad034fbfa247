"""What checking a dataset against its manifest's sha256 costs at the paper preset's size.

A paper-preset dataset (configs/paper.toml: 100 sequences x 5 frames at 700x700) holds
500 PNG frames and 100 bases.exr files. This builds a folder of that shape from one real
scene (``--like DATASET``, its first scene's frames and bases copied 100 times under new
names: hashing cost depends only on the bytes), writes its manifest, and times
``gen.core.io.verify_checksums`` (what ``load_manifest`` runs before train or eval read it):
- cold: every file evicted from the page cache first (posix_fadvise DONTNEED; a freshly
  copied or downloaded dataset on a real disk is nearer this), then warm (in the cache);
- repeated: the same folder again in the same process (the stat-keyed memo).
Baseline in the same run: one pass of reading what training reads from it (decode every
PNG with OpenCV, every bases.exr with OpenEXR).
Usage: .venv/bin/python benchmarks/verify.py --like DATASET [--scenes 100] [--work DIR]
(make DATASET with: procam gen --config configs/paper.toml --out DS --sequences 1 --samples 16)
"""
from __future__ import annotations

import os

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path


def _evict(root: Path) -> None:
    for p in root.rglob("*"):
        if p.is_file():
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--like", required=True, help="a dataset whose first scene gives realistic files")
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--work", help="folder for the synthetic dataset (default: a temp folder, removed)")
    args = ap.parse_args()

    from gen.core.dataset_format import load_manifest, read_labels
    from gen.core.io import _VERIFIED, checksums, read_exr, read_image_rgb, verify_checksums, write_json

    src = Path(args.like)
    man = load_manifest(src)
    rows = read_labels(src)
    sid = rows[0]["scene_id"]
    frames = [r["frame"] for r in rows if r["scene_id"] == sid]
    work = Path(args.work or tempfile.mkdtemp(prefix="procam_verify_"))
    root = work / "ds"
    try:
        out_rows = []
        for i in range(args.scenes):
            new = f"{i:06d}"
            (root / "scenes" / new).mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / "scenes" / sid / "bases.exr", root / "scenes" / new / "bases.exr")
            shutil.copyfile(src / "scenes" / sid / "spec.json", root / "scenes" / new / "spec.json")
            for f in frames:
                nf = f.replace(f"{sid}_", f"{new}_")
                (root / nf).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src / f, root / nf)
                out_rows.append(dict(next(r for r in rows if r["frame"] == f), scene_id=new, frame=nf))
        (root / "labels.jsonl").write_text("".join(json.dumps(r) + "\n" for r in out_rows))
        write_json(root / "manifest.json", dict(man, checksums=checksums(root)))
        files = [p for p in root.rglob("*") if p.is_file()]
        n_png = sum(p.suffix == ".png" for p in files)
        n_exr = sum(p.suffix == ".exr" for p in files)
        mb = sum(p.stat().st_size for p in files) / 1e6
        sums = json.loads((root / "manifest.json").read_text())["checksums"]

        def timed(fn):
            t0 = time.perf_counter()
            fn()
            return time.perf_counter() - t0

        _evict(root)
        cold = timed(lambda: verify_checksums(root, sums, "--data", ("labels.jsonl",)))
        _VERIFIED.clear()
        warm = timed(lambda: verify_checksums(root, sums, "--data", ("labels.jsonl",)))
        again = timed(lambda: verify_checksums(root, sums, "--data", ("labels.jsonl",)))
        _evict(root)
        read = timed(lambda: ([read_image_rgb(p) for p in files if p.suffix == ".png"],
                              [read_exr(p) for p in files if p.suffix == ".exr"]))
        print(json.dumps({"files": len(files), "png": n_png, "exr": n_exr, "total_mb": round(mb, 1),
                          "png_kb_each": round((src / frames[0]).stat().st_size / 1e3),
                          "bases_mb_each": round((src / "scenes" / sid / "bases.exr").stat().st_size / 1e6, 2),
                          "verify_cold_s": round(cold, 2), "verify_warm_s": round(warm, 2),
                          "verify_cold_mb_per_s": round(mb / cold), "verify_again_ms": round(1e3 * again, 1),
                          "baseline_read_all_cold_s": round(read, 2), "ratio_verify_cold_to_read": round(cold / read, 2)},
                         indent=1))
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
