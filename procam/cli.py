"""``procam``: one console script with subcommands, assembled from each package's commands.

Building the parser imports only configs (no bpy, no torch), so ``procam --help`` is fast;
a command imports what it needs when it runs. Bad input exits 2 with one line naming the
flag (:class:`gen.core.errors.ProcamError`).
"""
from __future__ import annotations

import argparse
import math
import sys

from gen.core.errors import ProcamError


def build_parser() -> argparse.ArgumentParser:
    import eval.commands
    import gen.commands
    import gen.sim2real.commands
    import train.commands
    from procam import demo

    ap = argparse.ArgumentParser(prog="procam", description="Physically based camera-projector calibration "
                                 "data, training and closed-loop evaluation.")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    gen.commands.register(sub)
    train.commands.register(sub)
    eval.commands.register(sub)
    demo.register(sub)
    gen.sim2real.commands.register(sub)
    for p in sub.choices.values():  # error messages name the flag as typed, not the field
        p.set_defaults(flag_names={a.dest: "/".join(a.option_strings) for a in p._actions if a.option_strings})
    return ap


def _check_finite(args) -> None:
    """ProcamError naming the flag when any number on the command line is NaN or infinite."""
    flags = getattr(args, "flag_names", {})
    for name, v in vars(args).items():
        vals = v if isinstance(v, (list, tuple)) else [v]
        if any(isinstance(x, float) and not math.isfinite(x) for x in vals):
            raise ProcamError(flags.get(name, "--" + name.replace("_", "-")), "must be finite numbers", v)


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    try:
        _check_finite(args)
        return int(args.func(args) or 0)
    except ProcamError as e:
        print(f"procam {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
