"""Closed-loop cost, transport against cycles side by side, and the final-error table.

Part 1 (always): one trial at full size, geometric policy, run with --renderer transport
and --renderer cycles: seconds per iteration and per trial, the ratio, and the estimated
time of a 30-trial evaluation for each.
Part 2 (--model RUN/best.pt): a --trials evaluation of model, geometric and oracle with
the transport renderer, printed as the report's table.
Usage: .venv/bin/python benchmarks/closed_loop.py [--model RUN/best.pt --trials 30]
"""
from __future__ import annotations

import os
import sys

# benchmarks/gen.py is named like the `gen` package: keep this folder off the import path
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

import argparse
import dataclasses
import time

from eval.closed_loop import EvalConfig, evaluate, format_summary, make_policies, run_trial
from gen.config import load_config


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/default.toml")
    ap.add_argument("--model")
    ap.add_argument("--trials", type=int, default=30)
    args = ap.parse_args()
    cfg = load_config(args.config)
    per = {}
    for renderer in ("transport", "cycles"):
        ecfg = EvalConfig(trials=1, renderer=renderer, policies=("geometric",), max_iters=10)
        pol = make_policies(ecfg.policies, cfg.sequence.dof)
        t = time.perf_counter()
        r = run_trial(cfg, ecfg, 0, pol)[0]
        dt = time.perf_counter() - t
        per[renderer] = (dt, r.images, r.final_error_m)
    print(f"{cfg.camera.width}x{cfg.camera.height}, {cfg.render.samples} samples, CPU, one trial, geometric policy")
    for k, (dt, n, e) in per.items():
        print(f"{k:>9}: {dt:7.1f} s/trial, {n} frames, {dt / n:6.2f} s/iteration (setup included), final error {e * 1e3:.3f} mm,"
              f" 30 trials ~{30 * dt / 60:.1f} min")
    print(f"ratio cycles/transport per trial: {per['cycles'][0] / per['transport'][0]:.1f}x")
    if args.model:
        ecfg = EvalConfig(trials=args.trials)
        t = time.perf_counter()
        _, summary = evaluate(cfg, ecfg, args.model)
        print(f"{args.trials} trials in {(time.perf_counter() - t) / 60:.1f} min")
        print(format_summary(summary))


if __name__ == "__main__":
    main()
