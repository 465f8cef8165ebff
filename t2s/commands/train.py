"""``python -m t2s train --config configs/<preset>.yaml [key=value ...] --out RUN_DIR [--resume]``.

Overrides (``key=value``) may stand anywhere on the line.  ``--out`` is a new or empty folder,
or a run folder (``config.yaml`` / ``checkpoint``) to continue with ``--resume``; a folder
holding anything else is refused before any work unless ``--exist-ok`` says the run goes
there on purpose (a folder a script prepared with its own notes), and so is a path that
cannot be written.

Under ``torchrun --nproc_per_node N`` the same command trains with DDP (gloo on CPU, nccl on
CUDA); ``train.batch_size`` is per process.

Ctrl-C (SIGINT) or SIGTERM saves the last finished step and exits with one line naming the
command that resumes the run (exit status 130 / 143).
"""
from __future__ import annotations

import os
import shlex
import sys

from ..config import ConfigError, load_config
from ..engine.checkpoint import CheckpointError
from ..engine.train import TrainingInterrupted, train
from ..errors import DataError
from .outdir import check_writable, removing_on_failure
from .usage import UsageError, raise_os_error

#: the positional list that key=value words anywhere on the line join (t2s.cli)
OVERRIDES = "overrides"
#: what makes a folder a run folder (train writes config.yaml first, then checkpoints)
RUN_FILES = ("config.yaml", "checkpoint")


def add_arguments(p):
    p.add_argument("--config", required=True,
                   help="preset name (paper | lite | tiny) or a YAML file, e.g. configs/lite.yaml")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="dotted config overrides, e.g. train.lr=3e-4 model.sensors=L+R5 "
                        "(anywhere on the line)")
    p.add_argument("--set", dest="more_overrides", action="append", default=[],
                   metavar="key=value", help="one more override (repeatable; anywhere)")
    p.add_argument("--out", required=True,
                   help="run folder (config, log.jsonl, checkpoint): new or empty, or a run "
                        "folder to continue with --resume")
    p.add_argument("--exist-ok", action="store_true",
                   help="write the run into --out even when it is a non-empty folder that is "
                        "not a run folder (its files are left as they are)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint (--config RUN_DIR/config.yaml, or the same config and overrides); budget and bookkeeping options may change and are recorded in RUN_DIR/config_changes.jsonl, model and data options may not")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def command_line(args, resume: bool) -> str:
    """This command as a shell line (``--resume`` added or left out), under torchrun when it
    runs under torchrun."""
    words = ["--config", args.config, *args.overrides]
    for item in args.more_overrides:
        words += ["--set", item]
    words += ["--out", args.out] + (["--resume"] if resume else [])
    words += ["--exist-ok"] if getattr(args, "exist_ok", False) and not resume else []
    words += ["--no-progress"] if args.no_progress else []
    world = int(os.environ.get("WORLD_SIZE", "1"))
    launch = ["torchrun", "--nproc_per_node", str(world), "-m", "t2s"] if world > 1 else \
        ["python", "-m", "t2s"]
    return shlex.join(launch + ["train", *words])


def interrupted_message(e, args) -> str:
    """One line: what was saved and the command that continues the run."""
    if e.saved_step is None:
        return f"{e}; start again with: {command_line(args, resume=False)}"
    return f"{e}; resume with: {command_line(args, resume=True)}"


def check_out(out, exist_ok: bool = False) -> None:
    """Refuse an ``--out`` that cannot be written or, unless ``exist_ok``, that holds something
    other than a run (UsageError, before any work).  Under torchrun only rank 0 looks (the
    others would see the folder rank 0 is filling); a refusal there stops them all."""
    if int(os.environ.get("RANK", "0") or 0) != 0:
        return
    p = check_writable(out, "--out", folder=True)
    if exist_ok or not (p.is_dir() and any(p.iterdir())):
        return
    if not any((p / f).exists() for f in RUN_FILES):
        raise UsageError(f"--out {p}: folder is not empty and is not a run folder (no "
                         f"{' or '.join(RUN_FILES)}); give a new or empty folder, a run folder "
                         f"to continue it with --resume, or --exist-ok to add the run to it")


def run(args) -> int:
    try:
        cfg = load_config(args.config, list(args.overrides) + list(args.more_overrides))
        check_out(args.out, args.exist_ok)
        # a run that fails before its first checkpoint leaves no folder (or nothing it added)
        with removing_on_failure(args.out, keep=lambda p: (p / "checkpoint").exists()):
            summary = train(cfg, args.out, resume=args.resume, progress=not args.no_progress)
    except (ConfigError, CheckpointError, DataError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # e.g. the run folder's disk is full or turned read-only
        raise_os_error(e)
    except TrainingInterrupted as e:
        if e.rank == 0:
            print(interrupted_message(e, args), file=sys.stderr)
        return 128 + e.signum
    if summary.get("rank", 0) == 0:
        print(f"trained {summary['step']} steps ({summary['train_time_s']:.1f} s) -> {args.out}")
    return 0
