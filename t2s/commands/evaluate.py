"""``python -m t2s evaluate RUN_DIR/checkpoint --split val [--drop camera|lidar|radar] [--drop-each]``.

Writes KITTI predictions (with projected 2D boxes) and ``report.json`` / ``report.md`` under
``RUN_DIR/eval/<split>[_drop-<m>]/`` (or ``--out``) and prints the Markdown report, its
notes and its warnings (``warning: ... capped ...`` for each class whose AP a small split
caps, see :func:`t2s.eval.notes.capped_notes`).
"""
from __future__ import annotations

from ..config import ConfigError
from ..engine.checkpoint import CheckpointError, resolve_checkpoint
from ..engine.infer import evaluate_checkpoint
from ..errors import DataError
from .outdir import staged_output


def add_arguments(p):
    p.add_argument("checkpoint", help="checkpoint file (RUN_DIR/checkpoint) or run folder")
    p.add_argument("--split", default=None, help="split to evaluate (default: eval.split, 'val')")
    p.add_argument("--drop", action="append", default=[],
                   choices=("camera", "lidar", "radar"),
                   help="remove a sensor at inference (modality dropout); repeatable")
    p.add_argument("--drop-each", action="store_true",
                   help="also evaluate with every single sensor of the model removed")
    p.add_argument("--out", default=None, help="output folder (default RUN_DIR/eval/<split>)")
    p.add_argument("--max-frames", type=int, default=0, help="evaluate the first N frames only")
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="key=value",
                   help="config override applied to the checkpoint's config, repeatable, e.g. "
                        "--set data.root=PATH --set eval.score_threshold=0.05 (model keys "
                        "must keep the checkpoint's shapes)")


def run(args) -> int:
    import sys

    try:
        # written into a temporary folder, moved into place once complete (a failed run
        # leaves no new folder and no half-written report); the default folder
        # RUN_DIR/eval/<split>[_drop-<m>] is known once the split is
        eval_dir = resolve_checkpoint(args.checkpoint).parent / "eval"
        with staged_output(args.out or eval_dir / "report") as st:
            report = evaluate_checkpoint(args.checkpoint, split=args.split, drop=tuple(args.drop),
                                         drop_each=args.drop_each, out_dir=st.path,
                                         overrides=args.overrides, max_frames=args.max_frames,
                                         device=args.device)
            if not args.out:
                st.out = eval_dir / (report["split"]
                                     + "".join(f"_drop-{m}" for m in report["drop"]))
        out = st.out
    except (ConfigError, CheckpointError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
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
