"""One scene of a dataset: draw, render and write its offset sequence (idempotent).

Called by both executors (the local loop in :mod:`gen.dataset`, the Ray tasks of
:mod:`gen.distributed`), so a scene is the same bytes whichever makes it.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gen.core import geometry as geo
from gen.core.dataset_format import frame_labels, scene_id, split_of
from gen.core.io import write_exr, write_png, write_text
from gen.core.serde import to_dict


def scene_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of scene ``index`` of a run with ``seed`` (independent of the count)."""
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(index,)))


def scene_done(out, i: int) -> bool:
    """Whether scene ``i`` under ``out`` is finished (its labels.jsonl, written last, exists)."""
    return (Path(out) / "scenes" / scene_id(i) / "labels.jsonl").exists()


def generate_scene(cfg, out, seed: int, i: int) -> str:
    """Render and write scene ``i`` of a run (idempotent: a finished scene is skipped).

    Everything is drawn from :func:`scene_rng` (seed, i), so the result does not depend on
    which process or machine makes it.
    """
    from gen.core.camera_pipeline import capture
    from gen.randomize import sample_config
    from gen.render import FrameRenderer, lock_exposure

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
    fr = FrameRenderer(spec, cfg.render, cfg.dataset.renderer)
    pipe = lock_exposure(cfg, fr, pipe)  # exposure locked per scene, metered from the bases (no draws)
    write_text(sdir / "spec.json", spec.to_json() + "\n")
    if cfg.dataset.renderer == "transport":
        fr.compositor.bases.save(sdir / "bases.exr")
    rows = []
    for k, off in enumerate(seq.offsets(o0)):
        T_b = geo.apply_offset(spec.projector.T, off)
        linear = fr.frame(T_b)
        name = f"frames/{sid}_{k:02d}.png"
        write_png(out / name, capture(linear, pipe, frame_rng, cfg.dataset.captures))
        if cfg.dataset.write_exr:
            write_exr(out / name.replace(".png", ".exr"), {"": linear})
        row = {"scene_id": sid, "step": k, "split": split_of(i, n, cfg.dataset.test_fraction), "frame": name}
        row.update(frame_labels(spec, T_b, dof=seq.dof))
        row["camera_pipeline"] = to_dict(pipe)
        row["captures"] = cfg.dataset.captures
        row["factors"] = factors
        rows.append(row)
    write_text(sdir / "labels.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
    return sid


def _draw_initial(rng, seq) -> np.ndarray:
    from gen.core.draws import draw_offset

    return draw_offset(rng, seq.dof, seq.offset_range_m, seq.rot_range_rad)
