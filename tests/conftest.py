"""Shared fixtures: a small version of the default scene, rendered once per session."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gen.config import load_config, override, scene_from_config

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "configs" / "default.toml"

#: Test renders: 320x320 with the default field of view narrowed (f = 640 px) so the
#: 0.10 m tag spans about 65 px, 64 samples (about 2 s a frame here).
W, F, SAMPLES = 320, 640.0, 64


def small_config(**camera):
    cfg = override(load_config(DEFAULT_CONFIG), width=W, height=W, samples=SAMPLES)
    cam = dict(fx=F, fy=F)
    cam.update(camera)
    return dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, **cam))


@pytest.fixture(scope="session")
def small_cfg():
    return small_config()


@pytest.fixture(scope="session")
def small_spec(small_cfg):
    return scene_from_config(small_cfg)


def run_cli(*args, cwd=ROOT):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "procam", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=600)
