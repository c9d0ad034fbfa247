"""``python -m train`` / ``torchrun --nproc-per-node N -m train ...``: the same flags as ``procam train``.

Under torchrun (WORLD_SIZE > 1) it joins a process group, gloo on CPUs and nccl on GPUs,
and trains with DistributedDataParallel and a DistributedSampler; only rank 0 writes
checkpoints, metrics and logs. ``--batch-size`` is per process: the effective batch is
N x batch-size, so scale ``--lr`` with N (linear scaling) from the single-process value.
"""
from __future__ import annotations

import os
import sys


def main(argv=None) -> int:
    import argparse

    from gen.core.errors import ProcamError
    from train.commands import add_train_arguments, train_config_from_args

    ap = argparse.ArgumentParser(prog="python -m train", description="procam train, for torchrun")
    add_train_arguments(ap)
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    try:
        cfg = train_config_from_args(args)
        if world > 1:
            import torch
            import torch.distributed as dist

            from train.config import resolve_device

            cuda = resolve_device(cfg.device).type == "cuda"
            if cuda:
                torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
            dist.init_process_group("nccl" if cuda else "gloo")
        from train.loop import train

        try:
            last = train(cfg, resume=args.resume, progress=rank == 0, rank=rank, world=world)
        finally:
            if world > 1:
                import torch.distributed as dist

                dist.destroy_process_group()
        if rank == 0:
            import json

            print(json.dumps({"run": cfg.out, "world_size": world, **last}))
        return 0
    except ProcamError as e:
        print(f"procam train: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
