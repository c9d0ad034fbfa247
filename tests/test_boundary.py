"""The import boundary: only blender_scenes imports bpy."""
import json
import subprocess
import sys

from conftest import ROOT

PURE = ["gen", "gen.core.geometry", "gen.core.spec", "gen.config", "gen.core.pattern", "gen.core.camera_pipeline",
        "gen.core.io", "gen.core.detect", "gen.core.tagimage", "gen.core.dataset_format", "gen.core.transport",
        "gen.render", "gen.commands", "gen.sim2real.commands", "train", "train.commands", "eval", "eval.commands",
        "procam.cli"]


def test_pure_core_and_train_do_not_import_bpy():
    code = "import importlib, sys, json\n" + "".join(f"importlib.import_module({m!r})\n" for m in PURE) + \
           "print(json.dumps('bpy' in sys.modules))"
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) is False


def test_only_blender_scenes_mentions_bpy():
    offenders = []
    for pkg in ("procam", "gen", "train", "eval"):
        for p in (ROOT / pkg).rglob("*.py"):
            for line in p.read_text().splitlines():
                s = line.strip()
                if s.startswith(("import bpy", "from bpy")):
                    offenders.append(str(p))
    assert offenders == []
