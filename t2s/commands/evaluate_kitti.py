"""``t2s evaluate-kitti GT_DIR PRED_DIR [--json FILE] [--missing count|skip] [--frames FILE]``.

The VoD protocol (:mod:`t2s.eval.vod_protocol`) on two KITTI-format folders; prints the table
(EAA and DCA rows: Car, Pedestrian, Cyclist 3D AP, mAP, mAOS, BEV AP) and optionally writes
the JSON ``{"EAA": {"Car": {"3d_R11", "3d_R40", "bev_R11", "bev_R40", "2d_R11", "aos_R11",
"aos_R40"}, "Pedestrian": {..}, "Cyclist": {..}, "mAP_3d_R11", "mAP_3d_R40", "mAOS_R11",
"mAOS_R40"}, "DCA": {..}}`` (percentages).
"""
from __future__ import annotations

import warnings

from ..errors import DataError

CLASSES = ("Car", "Pedestrian", "Cyclist")


def add_arguments(parser) -> None:
    parser.add_argument("gt_dir", help="ground-truth label folder (KITTI .txt files, e.g. label_2)")
    parser.add_argument("pred_dir", help="prediction folder (KITTI .txt files with a score)")
    parser.add_argument("--json", metavar="FILE", default=None, help="write the results as JSON")
    parser.add_argument("--missing", choices=("count", "skip"), default="count",
                        help="a frame with ground truth but no prediction file: count its ground "
                             "truth as missed (default) or skip the frame (the official behaviour)")
    parser.add_argument("--frames", metavar="FILE", default=None,
                        help="evaluate only the frame ids listed in FILE (e.g. ImageSets/val.txt); "
                             "default: every ground-truth file")
    parser.add_argument("--min-height", type=float, default=40.0,
                        help="2D height rule in pixels of the label images (VoD: 40; a root "
                             "shrunk by s, such as our synthetic benchmark at --image-scale s, "
                             "keeps the same objects with 40*s)")
    parser.add_argument("--devkit-offset", type=float, default=0.0,
                        help="add this to the predictions' yaw and 2D box before the IoU, to "
                             "reproduce the vod-tudelft 1.0.3 package (its debug offset is 0.01)")


def format_table(res: dict, classes=CLASSES) -> str:
    """The results table: one row per region (R11, as the paper reports) plus R40 rows."""
    head = (["Region"] + [f"{c} 3D" for c in classes] + ["mAP", "mAOS"]
            + [f"{c} BEV" for c in classes])
    rows = []
    for suffix in ("R11", "R40"):
        for region in ("EAA", "DCA"):
            r = res[region]
            rows.append([f"{region} {suffix}"] + [f"{r[c][f'3d_{suffix}']:.3f}" for c in classes]
                        + [f"{r[f'mAP_3d_{suffix}']:.3f}", f"{r[f'mAOS_{suffix}']:.3f}"]
                        + [f"{r[c][f'bev_{suffix}']:.3f}" for c in classes])
    widths = [max(len(x[i]) for x in [head] + rows) for i in range(len(head))]
    fmt = lambda row: "  ".join(v.rjust(w) if i else v.ljust(w) for i, (v, w) in enumerate(zip(row, widths)))
    return "\n".join([fmt(head), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows])


def run(args) -> int:
    from ..eval.kitti_io import load_folders
    from ..eval.vod_protocol import evaluate_vod
    from ..io import atomic_write_json
    frames = None
    try:
        if args.frames:
            from pathlib import Path
            p = Path(args.frames)
            if not p.is_file():
                raise DataError(f"{p}: frame list is missing")
            frames = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ids, gts, preds, missing = load_folders(args.gt_dir, args.pred_dir, frames=frames,
                                                    missing=args.missing)
        for w in caught:
            print(f"warning: {w.message}")
    except DataError as e:
        print(f"error: {e}")
        return 2
    res = evaluate_vod(gts, preds, devkit_offset=args.devkit_offset, min_height=args.min_height)
    print(f"{len(ids)} frames, {sum(map(len, gts))} ground-truth and {sum(map(len, preds))} "
          f"predicted boxes" + (f" ({len(missing)} frames without predictions)" if missing else ""))
    print(format_table(res))
    if args.json:
        atomic_write_json(args.json, res)
        print(f"wrote {args.json}")
    return 0
