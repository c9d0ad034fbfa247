"""Seconds per full-size Cycles frame at 16/32/64 samples, with and without denoising, on
this stack (bpy 5.3.1) and, side by side in the same run, on the stack before it (bpy 5.0.1
on Python 3.11, in a throwaway venv).

Baseline of each table: 16 samples without denoising on the same stack; the last column is
the ratio new / old for the same row. Both stacks render the same spec with the same code
(this checkout, on the old stack's interpreter through PYTHONPATH), one after the other.

Usage:
    .venv/bin/python benchmarks/render_frame.py [--config configs/default.toml] [--repeat 1]
        [--old-venv DIR] [--no-old]
``--old-venv DIR`` keeps the old stack's venv in DIR for later runs (default: a temporary
folder, removed at the end). The old stack needs a Python 3.11 (``$PYTHON311``, else
``python3.11``, else pyenv's).
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OLD_STACK = ["bpy==5.0.1", "numpy>=1.26,<2.0", "opencv-contrib-python-headless==4.11.0.86", "OpenEXR>=3.5,<3.6",
             "tqdm", "tomli-w"]
"""What the render path needs, as pinned before the move to Python 3.13."""
ROWS = [(False, 16), (False, 32), (False, 64), (True, 16), (True, 32), (True, 64)]


def measure(config: str, repeat: int) -> dict:
    """{"stack": ..., "size": [w, h], "rows": [[samples, denoise, s/frame], ...]} on this interpreter."""
    import dataclasses
    import time

    import bpy
    import numpy as np

    from gen.config import load_config, scene_from_config
    from gen.core import geometry as geo
    from gen.render import render_cycles_frame

    cfg = load_config(config)
    spec = scene_from_config(cfg)
    T_b = geo.apply_offset(spec.projector.T, [0.01, 0.0])
    render_cycles_frame(spec, dataclasses.replace(cfg.render, samples=1), T_b)  # warm-up (kernels, bpy)
    rows = []
    for denoise, samples in ROWS:
        st = dataclasses.replace(cfg.render, samples=samples, denoise=denoise)
        ts = []
        for _ in range(repeat):
            t = time.perf_counter()
            render_cycles_frame(spec, st, T_b)
            ts.append(time.perf_counter() - t)
        rows.append([samples, denoise, float(np.median(ts))])
    stack = f"bpy {bpy.app.version_string}, Python {sys.version.split()[0]}, numpy {np.__version__}"
    return {"stack": stack, "size": [spec.camera.width, spec.camera.height], "rows": rows}


def _python311() -> str | None:
    pyenv = os.environ.get("PYENV_ROOT", os.path.expanduser("~/.pyenv"))
    for c in [os.environ.get("PYTHON311"), shutil.which("python3.11"),
              *sorted(glob.glob(f"{pyenv}/versions/3.11*/bin/python3.11"))]:
        if c and subprocess.run([c, "-c", "import sys; sys.exit(sys.version_info[:2] != (3, 11))"],
                                capture_output=True).returncode == 0:
            return c
    return None


def old_stack_python(venv: Path) -> Path:
    """The old stack's interpreter in ``venv`` (made, and the pins installed, when missing)."""
    py = venv / "bin" / "python"
    if not py.exists():
        base = _python311()
        if base is None:
            sys.exit("render_frame: the old stack needs Python 3.11 (set PYTHON311, or pass --no-old)")
        print(f"making the old stack's venv in {venv} ({' '.join(OLD_STACK)})", flush=True)
        subprocess.run([base, "-m", "venv", str(venv)], check=True)
        r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", *OLD_STACK],
                           capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"render_frame: installing the old stack failed:\n{r.stderr[-2000:]}")
    return py


def _worker(py, config: str, repeat: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([str(py), __file__, "--worker", "--config", config, "--repeat", str(repeat)], cwd=ROOT,
                       env=env, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"render_frame: the worker on {py} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _table(res: dict, old: dict | None) -> None:
    base = res["rows"][0][2]
    print(f"{res['stack']}: {res['size'][0]}x{res['size'][1]}, baseline = 16 samples without denoising")
    head = f"{'samples':>8} {'denoise':>8} {'s/frame':>9} {'ratio':>7}"
    print(head + (f" {'old s/frame':>12} {'new/old':>8}" if old else ""))
    for k, (s, d, t) in enumerate(res["rows"]):
        line = f"{s:>8} {str(d):>8} {t:>9.2f} {t / base:>7.2f}"
        if old:
            line += f" {old['rows'][k][2]:>12.2f} {t / old['rows'][k][2]:>8.2f}"
        print(line)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--old-venv", help="keep the old stack's venv here (default: a temporary folder)")
    ap.add_argument("--no-old", action="store_true", help="this stack only")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(measure(args.config, args.repeat)))
        return
    old = None
    if not args.no_old:
        tmp = None if args.old_venv else tempfile.mkdtemp(prefix="procam-old-stack-")
        try:
            py = old_stack_python(Path(args.old_venv or tmp) / "venv")
            old = _worker(py, args.config, args.repeat)
        finally:
            if tmp:
                shutil.rmtree(tmp, ignore_errors=True)
    new = _worker(sys.executable, args.config, args.repeat)
    if old:
        _table(old, None)
        print()
    _table(new, old)


if __name__ == "__main__":
    main()
