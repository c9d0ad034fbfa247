"""Ray generation on loopback: the same labels as the local executor, surviving a killed worker."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gen.core.dataset_format import verify

from conftest import DEFAULT_CONFIG, ROOT

ray = pytest.importorskip("ray")

ARGS = ["--config", str(DEFAULT_CONFIG), "--sequences", "4", "--seed", "11", "--width", "96", "--height", "96",
        "--samples", "4"]


def _ray_task_pids():
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if b"ray::_scene_task" in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def test_ray_two_workers_match_local_and_survive_a_killed_worker(tmp_path):
    local = tmp_path / "local"
    r = subprocess.run([sys.executable, "-m", "procam", "gen", *ARGS, "--out", str(local)], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    dist = tmp_path / "ray"
    p = subprocess.Popen([sys.executable, "-m", "procam", "gen", *ARGS, "--out", str(dist), "--executor", "ray",
                          "--workers", "2", "--recycle-every", "2"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.time() + 300
    while killed is None and p.poll() is None and time.time() < deadline:
        pids = _ray_task_pids()
        if pids:
            killed = pids[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err[-3000:]
    assert killed is not None, "no Ray worker was seen running a scene"
    assert (dist / "labels.jsonl").read_bytes() == (local / "labels.jsonl").read_bytes()
    assert verify(dist) == []
