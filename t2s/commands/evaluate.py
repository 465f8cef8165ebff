"""``python -m t2s evaluate RUN_DIR/checkpoint [--split S] [--drop camera|lidar|radar] ...``.

Writes KITTI predictions (with projected 2D boxes) and ``report.json`` / ``report.md`` under
``RUN_DIR/eval/<split>[_drop-<m>]/`` (or ``--out``) and prints the Markdown report, its
notes and its warnings (``warning: ... capped ...`` for each class whose AP a small split
caps, see :func:`t2s.eval.notes.capped_notes`).

Without ``--split`` it evaluates the run's own validation split (its ``data.val_split``, or
``eval.split`` when the run set one) and says which.  Config overrides go after ``--set`` or,
as ``key=value`` words, anywhere on the line.  Arguments that cannot work (``--device cuda``
without CUDA, ``--drop`` of every sensor of the model, ``--max-frames`` below 1, an ``--out``
that cannot be written) are refused with one ``error:`` line before any work.
"""
from __future__ import annotations

from pathlib import Path

from ..config import ConfigError
from ..engine.checkpoint import CheckpointError, resolve_checkpoint
from ..engine.infer import evaluate_checkpoint
from ..errors import DataError
from .outdir import check_writable, staged_output
from .usage import UsageError, raise_os_error

#: the list that key=value words anywhere on the line join (t2s.cli)
OVERRIDES = "overrides"


def add_arguments(p):
    p.add_argument("checkpoint", help="checkpoint file (RUN_DIR/checkpoint) or run folder")
    p.add_argument("--split", default=None,
                   help="split to evaluate (default: the run's validation split, data.val_split, "
                        "or eval.split when the run set it)")
    p.add_argument("--drop", action="append", default=[],
                   choices=("camera", "lidar", "radar"),
                   help="remove a sensor at inference (modality dropout); repeatable, at least "
                        "one of the model's sensors must stay")
    p.add_argument("--drop-each", action="store_true",
                   help="also evaluate with every single sensor of the model removed")
    p.add_argument("--out", default=None, help="output folder (default RUN_DIR/eval/<split>)")
    p.add_argument("--max-frames", type=int, default=None,
                   help="evaluate the first N frames only (N >= 1; default: every frame)")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="key=value",
                   help="config override applied to the checkpoint's config, repeatable, e.g. "
                        "--set data.root=PATH --set eval.score_threshold=0.05 (model keys "
                        "must keep the checkpoint's shapes); key=value alone works too")


def check_device(device: str) -> str:
    """``device`` when this torch can run on it, else UsageError."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise UsageError(f"--device {device!r}: not a device; use cpu, cuda or cuda:N") from None
    if dev.type == "cpu":
        return device
    if dev.type != "cuda":
        raise UsageError(f"--device {device!r}: not supported; use cpu, cuda or cuda:N")
    if torch.version.cuda is None:
        raise UsageError(f"--device {device}: this torch ({torch.__version__}) is built without "
                         f"CUDA; use --device cpu")
    if not torch.cuda.is_available():
        raise UsageError(f"--device {device}: no CUDA device is visible; use --device cpu")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise UsageError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) "
                         f"(cuda:0 .. cuda:{torch.cuda.device_count() - 1})")
    return device


def run_config(ckpt: Path, overrides):
    """The config the checkpoint was trained with, ``overrides`` applied; None when the file
    cannot be read here (then the evaluation's own load names the problem).  Memory-mapped:
    the weights are not read."""
    import torch

    from ..config import config_from_dict  # lazy: the command modules import on first use

    try:
        state = torch.load(ckpt, map_location="cpu", weights_only=True, mmap=True)
        saved = state["config"]
    except Exception:
        return None
    cfg = config_from_dict(saved, source=f"{ckpt} (config)")
    return cfg.override(overrides)


def default_split(cfg, overrides=()) -> tuple:
    """The split to evaluate without ``--split`` and where it comes from: ``eval.split`` when
    an override sets it or the run set it (to something else than its default ``val``), else
    the run's ``data.val_split`` (what its training evaluated)."""
    if any(o.partition("=")[0].strip() == "eval.split" for o in overrides):
        return cfg.eval.split, "eval.split of the overrides"
    if cfg.eval.split != "val":
        return cfg.eval.split, "the run's eval.split"
    return cfg.data.val_split, "the run's data.val_split"


def check_arguments(args):
    """Everything that can be refused before the evaluation runs; returns (checkpoint, cfg)."""
    if args.max_frames is not None and args.max_frames < 1:
        raise UsageError(f"--max-frames must be at least 1, got {args.max_frames} (leave it out "
                         f"to evaluate every frame)")
    check_device(args.device)
    ckpt = resolve_checkpoint(args.checkpoint)
    check_writable(args.out or ckpt.parent / "eval", "--out", folder=True)
    cfg = run_config(ckpt, args.overrides)
    if cfg is not None:
        sensors = cfg.model.modalities
        if sensors and set(sensors) <= set(args.drop):
            raise UsageError(f"{' '.join('--drop ' + m for m in args.drop)}: removes every "
                             f"sensor of the model (model.sensors={cfg.model.sensors}); keep at "
                             f"least one")
    return ckpt, cfg


def run(args) -> int:
    import sys

    try:
        ckpt, cfg = check_arguments(args)
        split = args.split
        if split is None and cfg is not None:
            split, source = default_split(cfg, args.overrides)
            print(f"split: {split} ({source}; --split to choose another)", flush=True)
        # written into a temporary folder, moved into place once complete (a failed run
        # leaves no new folder and no half-written report); the default folder
        # RUN_DIR/eval/<split>[_drop-<m>] is known once the split is
        eval_dir = ckpt.parent / "eval"
        with staged_output(args.out or eval_dir / "report") as st:
            report = evaluate_checkpoint(args.checkpoint, split=split, drop=tuple(args.drop),
                                         drop_each=args.drop_each, out_dir=st.path,
                                         overrides=args.overrides,
                                         max_frames=args.max_frames or 0, device=args.device)
            if not args.out:
                st.out = eval_dir / (report["split"]
                                     + "".join(f"_drop-{m}" for m in report["drop"]))
        out = st.out
    except (ConfigError, CheckpointError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:   # e.g. the output's disk is full or it turned read-only
        raise_os_error(e)
    except KeyboardInterrupt:
        print(f"interrupted: nothing written to {args.out or 'the run folder'}", file=sys.stderr)
        return 130
    report["out_dir"] = str(out)
    print((out / "report.md").read_text())
    for note in report.get("notes") or ():
        print(f"note: {note}")
    for warning in report.get("warnings") or ():
        print(f"warning: {warning}")
    print(f"wrote {out}/report.json, report.md and pred/")
    return 0
