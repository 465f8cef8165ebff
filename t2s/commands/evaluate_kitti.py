"""``t2s evaluate-kitti GT_DIR PRED_DIR [--json FILE] [--missing count|skip] [--frames FILE]``.

The VoD protocol (:mod:`t2s.eval.vod_protocol`) on two KITTI-format folders; prints the table
(EAA and DCA rows: Car, Pedestrian, Cyclist 3D AP, mAP, mAOS, BEV AP) and optionally writes
the JSON ``{"EAA": {"Car": {"3d_R11", "3d_R40", "bev_R11", "bev_R40", "2d_R11", "aos_R11",
"aos_R40", "num_gt", "max_3d_R11", "max_3d_R40"}, "Pedestrian": {..}, "Cyclist": {..},
"mAP_3d_R11", "mAP_3d_R40", "mAOS_R11", "mAOS_R40", "max_mAP_3d_R11", "max_mAP_3d_R40"},
"DCA": {..}, "height_rule": {"min_height", "pixel_scale", "source"}, "warnings": [...]}``
(percentages).  ``num_gt`` is a class's valid ground truth after the protocol's filters and
``max_*`` what a perfect detector scores: a class with fewer than 41 valid boxes is capped
below 100 (:func:`t2s.eval.vod_protocol.perfect_ap`), and a ``warning:`` line containing
"capped" is printed (and kept in ``warnings``) for each.  The 40 px height rule is applied in the label images' pixels: ``40 * S`` for
a root whose ``synth.json`` records ``image_scale`` S (found above GT_DIR), or as set by
``--pixel-scale`` / ``--min-height``; the output says which rule was applied.  The printed
table is in percent (its first line says so), as the JSON.  Errors are one ``error:`` line on
stderr (exit 2); a ``--json`` file that cannot be written is refused before the evaluation.
"""
from __future__ import annotations

import sys
import warnings

from ..data.vod import read_pixel_scale, root_of
from ..errors import DataError
from ..eval.kitti_io import load_folders
from ..eval.notes import capped_notes
from ..eval.vod_protocol import MIN_HEIGHT, evaluate_vod
from ..io import atomic_write_json
from .outdir import check_writable
from .usage import raise_os_error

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
    parser.add_argument("--min-height", type=float, default=None, metavar="PX",
                        help="2D height rule in pixels of the label images (default: VoD's 40 "
                             "times the pixel scale, see --pixel-scale)")
    parser.add_argument("--pixel-scale", type=float, default=None, metavar="S",
                        help="size of the label images relative to VoD's 1936x1216 camera; the "
                             "height rule becomes 40*S px (default: the image_scale in the "
                             "synth.json of the root holding GT_DIR, e.g. our synthetic "
                             "benchmark at --image-scale S; 1 elsewhere)")
    parser.add_argument("--devkit-offset", type=float, default=0.0,
                        help="add this to the predictions' yaw and 2D box before the IoU, to "
                             "reproduce the vod-tudelft 1.0.3 package (its debug offset is 0.01)")


UNITS = ("3D AP, mAP, mAOS and BEV AP in % (0-100); R11 / R40: 11 / 40 recall positions "
         "(the paper reports R11)")


def format_table(res: dict, classes=CLASSES) -> str:
    """The results table: one row per region (R11, as the paper reports) plus R40 rows, under
    a line giving the units (%)."""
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
    return "\n".join([UNITS, fmt(head), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows])


def height_rule(gt_dir, min_height=None, pixel_scale=None) -> dict:
    """The 2D height rule to apply: ``{"min_height" (px), "pixel_scale", "source"}``.

    ``min_height`` (px) wins; else ``40 * pixel_scale``; else the pixel scale of the root that
    holds ``gt_dir`` (``synth.json``, :func:`t2s.data.vod.read_pixel_scale`), 1.0 without one.
    """
    if min_height is not None and pixel_scale is not None:
        raise DataError("give --min-height or --pixel-scale, not both")
    if min_height is not None:
        if not min_height >= 0:
            raise DataError(f"--min-height must be >= 0 pixels, got {min_height}")
        return {"min_height": float(min_height), "pixel_scale": None, "source": "--min-height"}
    if pixel_scale is not None:
        if not pixel_scale > 0:
            raise DataError(f"--pixel-scale must be > 0, got {pixel_scale}")
        return {"min_height": MIN_HEIGHT * pixel_scale, "pixel_scale": float(pixel_scale),
                "source": "--pixel-scale"}
    root = root_of(gt_dir)
    if root is not None and (root / "synth.json").is_file():
        scale = read_pixel_scale(root)
        return {"min_height": MIN_HEIGHT * scale, "pixel_scale": scale,
                "source": str(root / "synth.json")}
    return {"min_height": MIN_HEIGHT, "pixel_scale": 1.0, "source": "default"}


def describe_height_rule(rule: dict) -> str:
    """One line for the output, e.g. ``height rule: 2D boxes under 10 px are ignored (VoD's
    40 px x pixel scale 0.25 from ROOT/synth.json)``."""
    src, scale = rule["source"], rule["pixel_scale"]
    if src == "--min-height":
        why = "--min-height"
    elif src == "--pixel-scale":
        why = f"VoD's 40 px x --pixel-scale {scale:g}"
    elif src == "default":
        why = ("VoD's 40 px: no synth.json above GT_DIR, so full-resolution images; "
               "--pixel-scale S for images shrunk by S")
    else:
        why = f"VoD's 40 px x pixel scale {scale:g} from {src}; --pixel-scale to override"
    return f"height rule: 2D boxes under {rule['min_height']:g} px tall are ignored ({why})"


def run(args) -> int:
    frames = None
    if args.json:
        check_writable(args.json, "--json", folder=False)
    try:
        if args.frames:
            from pathlib import Path
            p = Path(args.frames)
            if not p.is_file():
                raise DataError(f"{p}: frame list is missing")
            frames = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
        rule = height_rule(args.gt_dir, args.min_height, args.pixel_scale)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ids, gts, preds, missing = load_folders(args.gt_dir, args.pred_dir, frames=frames,
                                                    missing=args.missing)
        for w in caught:
            print(f"warning: {w.message}")
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    res = evaluate_vod(gts, preds, devkit_offset=args.devkit_offset, min_height=rule["min_height"])
    print(f"{len(ids)} frames, {sum(map(len, gts))} ground-truth and {sum(map(len, preds))} "
          f"predicted boxes" + (f" ({len(missing)} frames without predictions)" if missing else ""))
    print(describe_height_rule(rule))
    print(format_table(res))
    capped = capped_notes(res)
    for line in capped:
        print(f"warning: {line}")
    res["height_rule"] = rule
    res["warnings"] = capped
    if args.json:
        try:
            atomic_write_json(args.json, res)
        except OSError as e:
            raise_os_error(e, f"--json {args.json}: cannot write")
        print(f"wrote {args.json}")
    return 0
