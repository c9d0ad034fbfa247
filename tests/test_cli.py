"""The face: every command keeps its flags, and help comes from the configs' docstrings."""
from __future__ import annotations

import argparse
from dataclasses import dataclass

import pytest

#: Every command's flags (and positionals) as they stood before the house was restructured
#: (issue 16); ``--alpha`` is the one addition (``--step`` stays its alias).
FLAGS = {
    'render-frame': ['--config', '--height', '--offset', '--out', '--samples', '--seed', '--width'],
    'gen': ['--address', '--config', '--executor', '--height', '--out', '--recycle-every', '--render-device', '--renderer', '--resume', '--samples', '--seed', '--sequences', '--threads', '--width', '--workers'],
    'train': ['--backbone', '--batch-size', '--channels-last', '--config', '--cpu-autocast', '--data', '--device', '--epochs', '--frames-per-epoch', '--input', '--lr', '--max-steps', '--no-channels-last', '--no-tp-added-light', '--no-tp-prior', '--out', '--resume', '--roi-size', '--scene-cache-mb', '--seed', '--source', '--threads', '--time-budget-min', '--tp-added-light', '--tp-beta', '--tp-camera-blur-px', '--tp-camera-fraction', '--tp-camera-joint', '--tp-camera-jpeg-min', '--tp-camera-noise', '--tp-coarse-span', '--tp-echo', '--tp-glare', '--tp-glare-fraction', '--tp-head', '--tp-light-level-max', '--tp-prior', '--tp-size', '--tp-span', '--tp-specular-clamp', '--tp-veil', '--tp-veil-fraction', '--val-fraction', '--val-frames', '--weights', '--workers'],
    'predict': ['--ambient', '--device', '--flat', '--flat-check', '--frames', '--image', '--model', '--rig', '--sensor-noise', '--square-check', '--square-reader', '--tag-frame', '--tag-id', '--tag-size'],
    'eval': ['--alpha', '--captures', '--config', '--confirm', '--contradict-sigmas', '--device', '--eps', '--flat-check', '--height', '--max-iters', '--model', '--out', '--plane-sigma', '--policy', '--render-device', '--renderer', '--samples', '--seed', '--square-check', '--square-reader', '--step', '--step-rule', '--stop-sigma', '--success', '--tag-frame', '--tag-noise', '--tag-pose', '--tag-refine', '--trials', '--width'],
    'demo': ['--bases', '--captures', '--coarse-fraction', '--config', '--cpu-autocast', '--echo', '--epochs', '--frames-per-epoch', '--head', '--height', '--lr', '--minutes', '--out', '--policies', '--samples', '--sequences', '--trials', '--width'],
    'preview': ['--n', '--out', 'dataset'],
    'pseudo-real': ['--captures', '--config', '--dist', '--flat', '--height', '--no-flat', '--out', '--samples', '--seed', '--sequences', '--width'],
    'import-real': ['--out', 'src'],
    'twin': ['--config', '--out', '--real', '--render-device', '--samples'],
    'gap': ['--device', '--imagenet-weights', '--max-sim', '--model', '--out', '--ratio-level', '--ratio-resamples', '--real', '--seed', '--sim', '--square-check', '--square-reader', '--twin', '--worst'],
}


def _subparsers():
    from procam.cli import build_parser

    ap = build_parser()
    return next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction)).choices


def test_every_command_keeps_its_flags():
    got = {}
    for name, p in _subparsers().items():
        opts = sorted(o for a in p._actions for o in a.option_strings if o not in ("-h", "--help"))
        got[name] = opts + [a.dest for a in p._actions if not a.option_strings and a.dest != "help"]
    assert got == FLAGS


@dataclass(frozen=True)
class _Base:
    width: int = 7
    """Width (px)."""
    depth: float = 0.5
    """Depth over
    two lines (m)."""


@dataclass(frozen=True)
class _Child(_Base):
    width: int = 9  # a new default, the docstring inherited
    mode: str = "a"
    """Mode: a or b; 50 % of the time."""


def test_field_docs_reads_each_fields_docstring_and_inherits():
    from gen.core.serde import field_docs, field_help

    assert field_docs(_Child) == {"width": "Width (px).", "depth": "Depth over two lines (m).",
                                  "mode": "Mode: a or b; 50 % of the time."}
    assert field_help(_Child, "width") == "Width (px). (default: 9)"
    assert field_help(_Child, "mode") == "Mode: a or b; 50 %% of the time. (default: a)"  # argparse's escape


def _cases():
    from eval.commands import EVAL_FLAGS, GAP_FLAGS
    from eval.config import EvalConfig, GapConfig
    from train.commands import TRAIN_FLAGS
    from train.config import TrainConfig

    yield from (("train", TrainConfig, n, "--" + n.replace("_", "-")) for n in TRAIN_FLAGS)
    yield from (("eval", EvalConfig, n, flags[0]) for n, flags in EVAL_FLAGS.items())
    yield from (("gap", GapConfig, n, flags[0]) for n, flags in GAP_FLAGS.items())


@pytest.mark.parametrize("command,cls,field,flag", list(_cases()), ids=lambda v: getattr(v, "__name__", str(v)))
def test_help_is_the_fields_docstring(command, cls, field, flag):
    from gen.core.serde import field_docs

    doc = field_docs(cls)[field]
    assert doc, f"{cls.__name__}.{field} has no docstring"
    action = next(a for a in _subparsers()[command]._actions if flag in a.option_strings)
    assert action.dest == field and action.help.replace("%%", "%").startswith(doc)
