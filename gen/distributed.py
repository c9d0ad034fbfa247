"""Ray executor for ``procam gen --executor ray``.

Each scene is one Ray task; a task is a process with its own bpy. ``max_calls`` recycles a
worker process after ``recycle_every`` scenes (Blender's memory cannot grow without
bound), and ``max_retries`` reruns a scene whose worker died. Scenes are written by
``gen.dataset.generate_scene`` from the run seed and the scene index alone, atomically, so
the dataset is the local executor's, byte for byte in its labels, and a killed run resumes.
With no ``--address`` a local Ray is started on loopback.
"""
from __future__ import annotations

from gen.core.errors import ProcamError


def _scene_task(cfg_dict: dict, out: str, seed: int, i: int) -> tuple[str, int, float]:
    """Scene ``i``; returns (scene id, worker pid, worker peak RSS in MB)."""
    import os
    import resource

    from gen.config import config_from_dict
    from gen.sequence import generate_scene

    sid = generate_scene(config_from_dict(cfg_dict), out, seed, i)
    return sid, os.getpid(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_ray(cfg, out, seed: int, todo: list[int], address: str | None, workers: int, recycle_every: int,
            progress: bool = True) -> dict:
    """Render scenes ``todo`` as Ray tasks; returns {pid: peak RSS MB} of the workers used.

    Each task reserves ``max(1, render.threads)`` CPUs, and Cycles in it uses that many
    threads (``render.threads = 0`` gives one CPU and Blender's automatic thread count)."""
    try:
        import ray
    except ImportError:
        raise ProcamError("--executor", "ray is not installed", "ray", hint="pip install 'ray==2.61.0'") from None
    from tqdm import tqdm

    from gen.core.serde import to_dict

    if workers < 1:
        raise ProcamError("--workers", "must be >= 1", workers)
    if recycle_every < 1:
        raise ProcamError("--recycle-every", "must be >= 1", recycle_every)
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, num_gpus=_local_gpus(cfg), include_dashboard=False, log_to_driver=False,
                     _node_ip_address="127.0.0.1")
        started = True
    try:
        gpu = cfg.render.device != "cpu"
        task = ray.remote(num_cpus=max(1, cfg.render.threads), num_gpus=1 if gpu else 0, max_calls=recycle_every,
                          max_retries=3, retry_exceptions=False)(_scene_task)
        cfg_dict = to_dict(cfg)
        pending = [task.remote(cfg_dict, str(out), seed, i) for i in todo]
        n = cfg.dataset.sequences
        rss = {}
        with tqdm(total=n, initial=n - len(todo), desc="scenes", unit="scene", disable=not progress) as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for _, pid, mb in ray.get(done):
                    rss[pid] = max(mb, rss.get(pid, 0.0))
                bar.update(len(done))
        return rss
    finally:
        if started:
            ray.shutdown()


def _local_gpus(cfg) -> int | None:
    """GPUs a local Ray offers: 0 for a CPU render, else None (Ray detects them itself)."""
    return 0 if cfg.render.device == "cpu" else None
