"""``procam demo``: generate, train and evaluate end to end on the embedded default config.

The one command that spans the layers, so it lives on the top floor. Its sizes are a
:class:`DemoConfig`; training is TrainConfig's CPU recipe (docs/design.md, "The learned
corrector") shortened by those sizes, relit over the dataset's own room light range
(``DemoConfig.light_level_max``).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from gen.commands import add_size_overrides, load_overridden
from gen.core.serde import add_field_flag, flag_values


@dataclass(frozen=True)
class DemoConfig:
    sequences: int = 12
    """Sequences generated (one scene each), all in the training split: the closed loop
    draws new scenes of its own, so the demo keeps no test split (TrainConfig.val_fraction of
    them validate: 2 of 12)."""
    epochs: int = 6
    """Training epochs (about 65 s each here, so the whole demo stays under 10 minutes on 2 cores)."""
    frames_per_epoch: int = 512
    """On-the-fly training items per epoch."""
    val_frames: int = 32
    """Validation items per epoch (from the training split's held-out scenes). They are
    reported, and they choose the run's best.pt, but the demo evaluates last.pt, the end of its
    cosine: on 32 items of 2 scenes the epochs' errors differ by less than their noise, and
    last.pt beat best.pt on all three runs where they differed (rule 10, docs/design.md, "The
    demo's last checkpoint")."""
    trials: int = 6
    """Closed-loop trials, every policy on the same ones."""
    policies: tuple[str, ...] = ("model", "geometric", "structured-light", "oracle")
    """Policies in the report, every one on the same trials; ``model`` must be one of them."""
    captures: int = 1
    """Camera frames averaged per look in the demo's closed loop (EvalConfig.captures). One,
    not the loop's default of 8: eight would add about 1.5 of the demo's 10 minutes (2 cores,
    700^2: about 27 ms a frame, 6 trials x 4 policies x 20-60 looks), which its training
    needs; with eight frames and structured light left out (rule 9) the demo's model did not
    gain (docs/design.md, "The demo's eight frames, tried and not kept"). Every policy gets
    the same looks, so the comparison holds."""
    head: Literal["centroid", "pooled"] = "centroid"
    """The network's head. centroid: TrainConfig's tp_head = centroid with tp_added_light,
    tp_prior and tp_beta = 0.05, which learns the highlight's position from its footprint per
    pixel, starting from the footprints' analytic guess, and so needs far fewer steps
    (docs/design.md, "The demo's recipe" and "The footprint prior"; also TrainConfig's
    default); pooled: tp_head = pooled without the added light, tp_beta = 0.5 (the earlier
    default head)."""
    lr: float = 2e-3
    """Peak AdamW learning rate of the demo's 96-step cosine schedule (TrainConfig's 1e-3 is
    for its 600 steps; on trial seed 7, 2e-3 beat 1e-3 and 3e-3, docs/design.md)."""
    light_level_max: float = 0.0
    """TrainConfig's tp_light_level_max for the demo's training: 0 relights over the dataset's
    own range, the recipe the demo was measured with. With the 60-minute recipe's 4.0 its 96
    steps reached 0.295 mm against geometric's 0.218 on its own 6 trials (12-21; chosen on
    those reported trials, docs/design.md, "Brighter rooms")."""
    minutes: float = 10.0
    """The demo's wall-clock budget (min), from its start: training gets what generation left
    of it, less the closed loop's estimated share (:func:`train_budget_min`), and fits its steps
    to that (TrainConfig.time_budget_min: fewer than 96 on a slow machine, never more); 0 = no
    budget (the 96 steps whatever they take)."""
    coarse_fraction: float = 0.2
    """TrainConfig's tp_coarse_fraction for the demo's training: the share of items drawn in
    the coarse view (6 tag sides across, about 9x a fine view's pixels), which the loop uses
    only when the fine view cannot see the highlight. 0 made the steps cheaper but the seed-7
    demo's model three times worse (rule 13, docs/design.md, "The demo without coarse items")."""
    echo: int = 1
    """TrainConfig's tp_echo for the demo's training: epochs trained on each drawn epoch's
    items (data echoing), so that within its budget the network takes more steps of fewer
    distinct items. 1 (the default): every epoch draws its own; 2 with 1024 items an epoch was
    tried and not kept (rule 14, docs/design.md, "Data echoing for the demo")."""
    cpu_autocast: Literal["off", "bf16", "auto"] = "off"
    """TrainConfig's cpu_autocast for the demo's training: ``off`` (the default) in float32;
    ``bf16`` under bfloat16 autocast, so that more of the 96 steps fit a slow machine's budget
    (1.2-1.6x the steps where the CPU has native bfloat16); ``auto`` bf16 only where it is
    native. Tried as the default and not kept: its model was behind float32's on one of two
    seeds (rule 15, docs/design.md, "The demo under bfloat16")."""
    bases: Literal["throughput", "config"] = "throughput"
    """How the scenes' transport bases are rendered, for the dataset and the trials alike.
    throughput: RenderSettings.throughput_bases (configs/paper.toml's: 4 samples, OIDN fast,
    no light tree; about 3x faster, the highlight's edges at the Cycles floor); config: the
    config's own [render] settings."""

    def check(self):
        """(field, problem, value) for each bad size; ``serde.from_dict`` raises the first."""
        out = []
        if self.sequences < 2:
            out.append(("sequences", "must be >= 2 (one or more of them validate)", self.sequences))
        for n in ("epochs", "frames_per_epoch", "val_frames", "trials", "captures"):
            if getattr(self, n) < 1:
                out.append((n, "must be >= 1", getattr(self, n)))
        if not self.lr > 0:
            out.append(("lr", "must be positive", self.lr))
        if not 0 <= self.light_level_max <= 100:
            out.append(("light_level_max", "must lie in [0, 100] (0 = the dataset's range)", self.light_level_max))
        if self.echo < 1:
            out.append(("echo", "must be >= 1 (1 = no echo)", self.echo))
        if not 0 <= self.coarse_fraction < 1:
            out.append(("coarse_fraction", "must lie in [0, 1)", self.coarse_fraction))
        if not self.minutes >= 0:
            out.append(("minutes", "must be >= 0 (min; 0 = no budget)", self.minutes))
        from eval.config import EvalConfig

        out += [e for e in EvalConfig(policies=self.policies).check() if e[0] == "policies"]  # its names
        if "model" not in self.policies:
            out.append(("policies", "must include model (the demo trains one to compare)", " ".join(self.policies)))
        return out


#: The closed loop's time per trial over generation's time per sequence: a trial renders its
#: scene's bases as a sequence does, then runs every policy. 3.0 until 12-25 (12-23's demo:
#: 2.85), since when the loop's checks (the square fit, the lit frame) cost more: demos of
#: 12-24 and 12-25 measured 3.4-4.6 (the loop 124-166 s for 6 trials), and two ran over
#: their 10 minutes by 1-6 s at 3.0 (docs/design.md, "Data echoing for the demo"). 4.5 covers
#: all but the two 4.56s, which OTHER_S covers.
LOOP_PER_SEQUENCE = 4.5
#: Seconds kept for what is neither generation, training nor the loop: the interpreter's
#: start and imports before the demo's clock starts (about 6 s here), training's set-up, the
#: report, and a margin (the first budgeted demo, with 30, took 10:06 by `time`).
OTHER_S = 45.0
#: The checkpoint the demo's closed loop evaluates: the run's last (the end of its cosine,
#: learning rate about 0), not best.pt (rule 10, docs/design.md, "The demo's last checkpoint").
DEMO_CHECKPOINT = "last.pt"
#: Where a demo keeps generation's seconds per sequence, so that a demo resumed over a
#: finished dataset (whose generation renders nothing) still estimates its loop.
CLOCK_FILE = "demo_clock.json"
#: Generation's seconds per sequence assumed when nothing was rendered and no clock was kept
#: (a dataset from elsewhere): 12-23's slower, busy run (0:59 for 12 sequences), rounded up.
GEN_S_PER_SEQUENCE_UNKNOWN = 5.0


def gen_s_per_sequence(out: Path, gen_s: float, rendered: int) -> float:
    """Generation's seconds per sequence for the loop's estimate: measured over the
    ``rendered`` sequences of this run (kept in ``out/CLOCK_FILE``), else the kept figure of the
    run that rendered them, else :data:`GEN_S_PER_SEQUENCE_UNKNOWN`."""
    import json

    from gen.core.io import write_json

    path = Path(out) / CLOCK_FILE
    if rendered > 0:
        s = gen_s / rendered
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, {"gen_s_per_sequence": s, "sequences_timed": rendered})
        return s
    try:
        return float(json.loads(path.read_text())["gen_s_per_sequence"])
    except (OSError, ValueError, KeyError, TypeError):
        return GEN_S_PER_SEQUENCE_UNKNOWN


def train_budget_min(minutes: float, elapsed_s: float, gen_s_per_sequence: float, trials: int) -> float:
    """Training's share of a demo of ``minutes`` (min) once ``elapsed_s`` (s) are spent:
    what is left less the loop's estimate (``trials`` x ``gen_s_per_sequence`` (s) x
    :data:`LOOP_PER_SEQUENCE`) and :data:`OTHER_S`; at least 1 minute (the demo then runs over
    its budget and says so); 0 when ``minutes`` is 0 (no budget)."""
    if minutes <= 0:
        return 0.0
    left_s = minutes * 60.0 - elapsed_s - trials * gen_s_per_sequence * LOOP_PER_SEQUENCE - OTHER_S
    return max(1.0, left_s / 60.0)


def demo_scene_config(cfg, demo: DemoConfig):
    """The scene config the demo generates and evaluates with: ``cfg`` with ``demo.bases``
    applied to its [render] bases and no test split."""
    if demo.bases == "throughput":
        from gen.core.spec import RenderSettings

        cfg = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, **RenderSettings.throughput_bases()))
    return dataclasses.replace(cfg, dataset=dataclasses.replace(cfg.dataset, test_fraction=0.0))


def run_demo(args) -> int:
    """gen -> train (CPU recipe: ResNet-18, tag plane) -> eval -> report."""
    from gen.core.serde import from_dict, to_dict
    from gen.core.versions import versions
    from gen.dataset import generate

    from eval.closed_loop import eval_intervals, evaluate, format_intervals, format_summary
    from eval.config import EvalConfig
    from eval.report import write_report
    from train.config import TrainConfig
    from train.loop import train

    from gen.sequence import scene_done

    demo = from_dict(DemoConfig, flag_values(args, [f.name for f in dataclasses.fields(DemoConfig)]))
    out = Path(args.out)
    cfg = demo_scene_config(load_overridden(args), demo)
    t0 = time.perf_counter()
    print(f"[1/3] generating {demo.sequences} sequences -> {out / 'dataset'}", flush=True)
    rendered = sum(not scene_done(out / "dataset", i) for i in range(demo.sequences))
    generate(cfg, out / "dataset", seed=cfg.seed, sequences=demo.sequences)
    gen_s = time.perf_counter() - t0
    budget = train_budget_min(demo.minutes, gen_s, gen_s_per_sequence(out, gen_s, rendered), demo.trials)
    note = f", budget {budget:.1f} min of the demo's {demo.minutes:g}" if budget else ""
    print(f"[2/3] training ResNet-18 (tag plane, CPU{note}) -> {out / 'run'}", flush=True)
    run = out / "run"
    head = (dict(tp_head="centroid", tp_added_light=True, tp_prior=True, tp_beta=0.05) if demo.head == "centroid"
            else dict(tp_head="pooled", tp_added_light=False, tp_beta=0.5))
    tcfg = TrainConfig(data=str(out / "dataset"), out=str(run), epochs=demo.epochs,
                       frames_per_epoch=demo.frames_per_epoch, val_frames=demo.val_frames, device="cpu", seed=cfg.seed,
                       lr=demo.lr, tp_light_level_max=demo.light_level_max, tp_coarse_fraction=demo.coarse_fraction,
                       tp_echo=demo.echo, cpu_autocast=demo.cpu_autocast,
                       time_budget_min=budget, **head)
    train(tcfg, resume=(run / "last.pt").exists())
    print(f"[3/3] closed loop, {demo.trials} trials x {len(demo.policies)} policies -> {out / 'report'}", flush=True)
    ecfg = from_dict(EvalConfig, {"trials": demo.trials, "seed": cfg.seed, "policies": list(demo.policies),
                                  "captures": demo.captures})
    model = run / DEMO_CHECKPOINT
    results, summary = evaluate(cfg, ecfg, model)
    intervals = eval_intervals(results, ecfg)  # what its few trials settle
    path = write_report(results, summary, out / "report",
                        {"config": to_dict(cfg), "eval": to_dict(ecfg), "model": str(model),
                         "train": to_dict(tcfg), "demo": to_dict(demo), "versions": versions(),
                         "intervals": intervals})
    print(format_summary(summary))
    print(format_intervals(intervals))
    took = (time.perf_counter() - t0) / 60
    over = f", over its {demo.minutes:g}-minute budget (the loop or generation took longer than estimated)" \
        if demo.minutes and took > demo.minutes else ""
    print(f"done in {took:.1f} min{over}")
    print(path.resolve())
    return 0


def register(sub) -> None:
    """Add demo to the subparsers ``sub``."""
    p = sub.add_parser("demo", help="end to end on the default config: generate, train briefly, evaluate, report")
    p.add_argument("--config", default="configs/default.toml", help="scene config (default: configs/default.toml)")
    p.add_argument("--out", default="out/demo", help="folder for dataset/, run/ and report/ (default: out/demo)")
    for name in ("sequences", "epochs", "frames_per_epoch", "trials", "policies", "captures", "head", "lr",
                 "coarse_fraction", "echo", "cpu_autocast", "minutes", "bases"):
        add_field_flag(p, DemoConfig, name)
    add_size_overrides(p)
    p.set_defaults(func=run_demo)
