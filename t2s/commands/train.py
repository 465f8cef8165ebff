"""``python -m t2s train --config configs/<preset>.yaml [key=value ...] --out RUN_DIR [--resume]``.

Under ``torchrun --nproc_per_node N`` the same command trains with DDP (gloo on CPU, nccl on
CUDA); ``train.batch_size`` is per process.
"""
from __future__ import annotations


def add_arguments(p):
    p.add_argument("--config", required=True,
                   help="preset name (paper | lite | tiny) or a YAML file, e.g. configs/lite.yaml")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="dotted config overrides, e.g. train.lr=3e-4 model.sensors=L+R5 "
                        "(written together, after --config or at the end)")
    p.add_argument("--set", dest="more_overrides", action="append", default=[],
                   metavar="key=value", help="one more override (repeatable; anywhere)")
    p.add_argument("--out", required=True, help="run folder (config, log.jsonl, checkpoint)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out exactly from its checkpoint (give the same config and overrides, or --config RUN_DIR/config.yaml)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def run(args) -> int:
    import sys

    from ..config import ConfigError, load_config
    from ..engine.checkpoint import CheckpointError
    from ..engine.train import train
    from ..errors import DataError

    try:
        cfg = load_config(args.config, list(args.overrides) + list(args.more_overrides))
        summary = train(cfg, args.out, resume=args.resume, progress=not args.no_progress)
    except (ConfigError, CheckpointError, DataError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if summary.get("rank", 0) == 0:
        print(f"trained {summary['step']} steps ({summary['train_time_s']:.1f} s) -> {args.out}")
    return 0
