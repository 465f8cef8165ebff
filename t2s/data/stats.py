"""Statistics of a VoD-layout root, as ``t2s info`` prints them.

``table2(root)`` is the paper's Table 2 (mean number of points inside a referred box, per
class, for radar with 1/3/5 accumulated scans and for LiDAR).  Choices: points are counted
with :func:`t2s.geometry.count_points_in_boxes` on the referred boxes in the LiDAR frame;
radar points are first mapped radar -> camera -> LiDAR with the two calibs; every referred
object of every labelled frame counts once (test frames without labels add nothing).
``PAPER_TABLE2`` holds the paper's numbers for comparisons (``format_table2(t, PAPER_TABLE2)``).

``valid_boxes(root)`` is the split check: per split, the referred boxes that the VoD protocol
scores (Car, Pedestrian, Cyclist after its 40 px height rule, in the root's own pixels, and
for the DCA its corridor), counted by :func:`t2s.eval.vod_protocol.evaluate_vod` itself, and
which (region, class) pairs hold fewer than 41 of them: there even a perfect detector's AP
is capped below 100 (:func:`t2s.eval.vod_protocol.perfect_ap`).  On a root with the
``label_all`` sidecar (every labelled object of a frame, as our synthetic benchmark writes
it) it also gives the split's *prompt-blind ceiling*: the mAP of a detector that ignores the
prompt and finds every object perfectly (every ``label_all`` box as a prediction of score 1,
against the referred ``label_2`` boxes).  A grounding result near that number is detection,
not grounding.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from ..geometry import (count_points_in_boxes, points_in_boxes, radar_to_lidar_transform,
                        transform_points)
from ..errors import DataError
from ..eval.vod_protocol import CLASSES, MIN_HEIGHT, UNCAPPED_GT, evaluate_vod, perfect_ap
from .kitti import Labels
from .vod import RADAR_FOLDERS, VoDRoot

SENSOR_COLUMNS = ("R1", "R3", "R5", "LiDAR")
# paper row name -> VoD class name
TABLE2_CLASSES = {"Pedestrian": "Pedestrian", "Cyclist": "Cyclist", "Car": "Car",
                  "Truck": "truck", "Bicycle": "bicycle", "Rider": "rider"}
PAPER_TABLE2 = {
    "Pedestrian": {"R1": 1.3, "R3": 4.2, "R5": 5.9, "LiDAR": 107.8},
    "Cyclist": {"R1": 9.3, "R3": 11.3, "R5": 14.8, "LiDAR": 220.9},
    "Car": {"R1": 7.4, "R3": 11.4, "R5": 18.3, "LiDAR": 368.3},
    "Truck": {"R1": 10.2, "R3": 56.7, "R5": 90.9, "LiDAR": 2330.0},
    "Bicycle": {"R1": 0.7, "R3": 3.6, "R5": 6.0, "LiDAR": 106.7},
    "Rider": {"R1": 3.7, "R3": 4.9, "R5": 6.1, "LiDAR": 106.2},
}
PAPER_PROMPT_WORDS = {"mean": 20.2, "median": 18.0}


def _as_root(root) -> VoDRoot:
    return root if isinstance(root, VoDRoot) else VoDRoot(root, radar=None)


def _frame_ids(vr: VoDRoot, split, limit):
    ids = [(i, s) for s, lst in vr.splits.items() if split in (None, s) for i in lst]
    seen, out = set(), []
    for fid, s in ids:
        if fid not in seen:
            seen.add(fid)
            out.append((fid, s))
    return out[:limit] if limit else out


def point_counts(root, radars=None, split=None, limit=None) -> dict:
    """Per referred object: class and point counts per sensor.

    Returns ``{"class": [K] str, "LiDAR": (K,) int, "R1"/"R3"/"R5": (K,) int}`` (radar keys for
    the accumulations present, or those in ``radars``).
    """
    vr = _as_root(root)
    radars = [r for r in (radars or SENSOR_COLUMNS[:3]) if vr.radar_found.get(r)]
    out = {"class": [], "LiDAR": []} | {r: [] for r in radars}
    for fid, split_name in _frame_ids(vr, split, limit):
        labels, _ = vr.read_referred_labels(fid, split_name)
        if len(labels) == 0:
            continue
        frame = vr.frame(fid, split_name)
        boxes = frame.boxes  # (K, 7) LiDAR
        out["class"].extend(str(c) for c in frame.classes)
        out["LiDAR"].append(count_points_in_boxes(frame.lidar, boxes))
        for r in radars:
            pts, calib = vr.read_radar(fid, r, split_name)
            T = radar_to_lidar_transform(calib.sensor_to_cam, frame.calib_lidar.sensor_to_cam)
            out[r].append(count_points_in_boxes(transform_points(pts[:, :3], T), boxes))
    for k in out:
        if k != "class":
            out[k] = np.concatenate(out[k]) if out[k] else np.zeros(0, np.int64)
    return out


def table2(root, radars=None, split=None, limit=None, counts=None) -> dict:
    """Paper Table 2 layout: ``{row: {"n": objects, "R1": mean|None, ..., "LiDAR": mean}}``.

    Rows are the paper's six classes first, then any other class found.  A column is None
    when that sensor folder is absent or the class has no object.
    """
    counts = counts if counts is not None else point_counts(root, radars, split, limit)
    classes = np.asarray(counts["class"], dtype=object)
    rows = dict(TABLE2_CLASSES)
    for c in sorted(set(classes.tolist()) - set(rows.values())):
        rows[c] = c
    table = {}
    for row, vod_name in rows.items():
        m = classes == vod_name
        entry = {"n": int(m.sum())}
        for col in SENSOR_COLUMNS:
            vals = counts.get(col)
            entry[col] = float(np.mean(vals[m])) if vals is not None and m.any() else None
        table[row] = entry
    return table


def format_table2(table: dict, reference: dict | None = None, title="mean points per referred "
                  "object") -> str:
    """Readable Table 2; with ``reference`` each cell reads ``ours (paper)``."""
    def cell(v, ref):
        s = "-" if v is None else f"{v:.1f}"
        if ref is not None:
            s += f" ({ref:.1f})"
        return s
    head = ["class", "objects", *SENSOR_COLUMNS]
    lines = []
    for row, e in table.items():
        ref = reference.get(row, {}) if reference else {}
        if e["n"] == 0 and not ref:
            continue
        lines.append([row, str(e["n"]), *[cell(e.get(c), ref.get(c)) for c in SENSOR_COLUMNS]])
    widths = [max(len(x) for x in col) for col in zip(head, *lines)]
    fmt = lambda r: "  ".join(x.ljust(w) if i == 0 else x.rjust(w)  # noqa: E731
                              for i, (x, w) in enumerate(zip(r, widths)))
    out = [title + (" — ours (paper Table 2)" if reference else ""), fmt(head),
           fmt(["-" * w for w in widths])]
    return "\n".join(out + [fmt(r) for r in lines])


def prompt_lengths(root, split=None, limit=None) -> dict:
    """Prompt length in words: ``{"count", "mean", "median"}`` (None without prompts)."""
    vr = _as_root(root)
    words = []
    for fid, s in _frame_ids(vr, split, limit):
        p = vr.read_prompt(fid, s)
        if p is not None:
            words.append(len(p.split()))
    if not words:
        return {"count": 0, "mean": None, "median": None}
    return {"count": len(words), "mean": float(np.mean(words)), "median": float(np.median(words))}


def cue_mix(root, split=None, limit=None) -> dict:
    """Share of prompts per required-cue set, from the ``prompt_meta`` sidecars of a synthetic
    root: ``{"count": prompts with a sidecar, "mix": {"camera+lidar": share, ...}}`` (``none``
    for a prompt without required cues)."""
    vr = _as_root(root)
    sets = []
    for fid, s in _frame_ids(vr, split, limit):
        p = vr._find_meta(s, "prompt_meta", fid, ".json")
        if p is None:
            continue
        cues = _read_meta(p).get("cues") or []
        sets.append("+".join(sorted(cues)) or "none")
    c = Counter(sets)
    return {"count": len(sets),
            "mix": {k: v / len(sets) for k, v in sorted(c.items(), key=lambda kv: (-kv[1], kv[0]))}}


def _read_meta(path) -> dict:
    import json
    try:
        data = json.loads(Path(path).read_text())
    except ValueError as e:
        raise DataError(f"{path}: invalid JSON ({e})") from None
    return data if isinstance(data, dict) else {}


def valid_boxes(root, limit=None, regions=("EAA", "DCA")) -> dict:
    """The split check: ``{split: {"frames", "labelled", "EAA": {class: n}, "DCA": {...},
    "capped": ["EAA Pedestrian", ...], "max_mAP_3d_R11": {region: cap}}}``.

    ``n`` is the class's valid ground truth under the protocol's filters (the ``num_gt`` of
    an evaluation of that split); ``capped`` names every (region, class) with fewer than 41,
    where a perfect detector's 3D AP stays below 100.  A split without label files (a real
    test split) has ``labelled`` 0 and nothing else.  ``limit``: as :func:`collect_stats`.
    """
    vr = _as_root(root)
    min_height = MIN_HEIGHT * vr.pixel_scale
    per_split: dict = {s: [] for s in vr.splits}
    blind: dict = {s: [] for s in vr.splits}         # label_all of the labelled frames
    for fid, split in _frame_ids(vr, None, limit):
        labels, has = vr.read_referred_labels(fid, split)
        per_split[split].append(labels if has else None)
        if has:
            blind[split].append(vr.read_all_labels(fid, split))
    out = {}
    for split, frames in per_split.items():
        gt = [lab for lab in frames if lab is not None]
        entry = {"frames": len(frames), "labelled": len(gt)}
        if gt:
            res = evaluate_vod(gt, [Labels()] * len(gt), regions=regions, min_height=min_height)
            for reg in regions:
                entry[reg] = {c: int(res[reg][c]["num_gt"]) for c in CLASSES}
            entry["capped"] = [f"{reg} {c}" for reg in regions for c in CLASSES
                               if entry[reg][c] < UNCAPPED_GT]
            entry["max_mAP_3d_R11"] = {reg: sum(perfect_ap(entry[reg][c])[0] for c in CLASSES)
                                       / len(CLASSES) for reg in regions}
            if blind[split] and all(b is not None for b in blind[split]):
                entry["prompt_blind_mAP_3d_R11"] = prompt_blind_ceiling(
                    gt, blind[split], regions, min_height)
        out[split] = entry
    return out


def prompt_blind_ceiling(referred, every, regions=("EAA", "DCA"), min_height=MIN_HEIGHT) -> dict:
    """``{region: mAP (R11, %)}`` of a prompt-blind perfect detector: each frame's ``every``
    labels (all its objects; their score column, 1 in ``label_all``) as predictions against
    its ``referred`` labels.  The referred objects are found exactly and every other object
    of their classes is a false positive of the same score, so the ceiling falls as a frame
    holds more unreferred objects of the referred classes."""
    res = evaluate_vod(list(referred), list(every), regions=regions, min_height=min_height)
    return {reg: float(res[reg]["mAP_3d_R11"]) for reg in regions}


def format_valid_boxes(check: dict, min_height: float | None = None) -> str:
    """The lines ``t2s info`` prints for :func:`valid_boxes`."""
    rule = f" ({min_height:g} px height rule)" if min_height is not None else ""
    lines = [f"valid ground truth of the VoD protocol{rule}, EAA / DCA, per split "
             f"(fewer than {UNCAPPED_GT} caps that class's AP below 100):"]
    for split, e in check.items():
        head = f"  {split:<6} {e['frames']} frames"
        if not e["labelled"]:
            lines.append(head + ": no label files")
            continue
        counts = ", ".join(f"{c} {e['EAA'][c]} / {e['DCA'][c]}" for c in CLASSES)
        capped = {reg: [x.split(" ", 1)[1] for x in e["capped"] if x.startswith(reg + " ")]
                  for reg in ("EAA", "DCA")}
        verdict = (f"EAA capped: {', '.join(capped['EAA'])} (EAA mAP at most "
                   f"{e['max_mAP_3d_R11']['EAA']:.1f} R11)" if capped["EAA"] else "EAA not capped")
        if capped["DCA"]:
            verdict += f"; DCA capped: {', '.join(capped['DCA'])}"
        blind = e.get("prompt_blind_mAP_3d_R11")
        if blind:
            verdict += ("; prompt-blind ceiling (every object found, the prompt ignored): "
                        + " / ".join(f"{reg} {v:.1f}" for reg, v in blind.items()) + " mAP")
        lines.append(f"{head}: {counts}; {verdict}")
    return "\n".join(lines)


def collect_stats(root, radars=None, limit=None) -> dict:
    """Everything ``t2s info`` prints, as a JSON-able dict."""
    vr = _as_root(root)
    root = Path(vr.root)
    sensors = {"lidar": True,
               "camera": any((vr.lidar_dir / s / "image_2").is_dir() for s in ("training", "testing")),
               "radar": {k: {"folder": RADAR_FOLDERS[k], "found": bool(v)}
                         for k, v in vr.radar_found.items()}}
    counts = point_counts(vr, radars, None, limit)
    per_class = Counter(counts["class"])
    labelled = sum(1 for fid, s in _frame_ids(vr, None, limit)
                   if vr.read_referred_labels(fid, s)[1])
    return {
        "root": str(root),
        "frames_per_split": {k: len(v) for k, v in vr.splits.items()},
        "frames_counted": len(_frame_ids(vr, None, limit)),
        "frames_with_labels": labelled,
        "sensors": sensors,
        "prompts": {"root_has_prompts": vr.has_prompts, **prompt_lengths(vr, None, limit)},
        "objects_per_class": dict(sorted(per_class.items(), key=lambda kv: (-kv[1], kv[0]))),
        "referred_objects": int(sum(per_class.values())),
        "cues": cue_mix(vr, None, limit),
        "table2": table2(vr, counts=counts),
        "min_height_px": MIN_HEIGHT * vr.pixel_scale,
        "valid_boxes": valid_boxes(vr, limit),
    }


def format_stats(st: dict) -> str:
    """The readable report of :func:`collect_stats`."""
    lines = [f"root: {st['root']}"]
    lines.append("frames per split: " + ", ".join(f"{k} {v}" for k, v in st["frames_per_split"].items())
                 + f"  (counted {st['frames_counted']}, with labels {st['frames_with_labels']})")
    rad = st["sensors"]["radar"]
    lines.append("sensors: lidar" + (", camera" if st["sensors"]["camera"] else "")
                 + "; radar: " + (", ".join(f"{k} ({v['folder']})" for k, v in rad.items()
                                            if v["found"]) or "none"))
    p = st["prompts"]
    if p["count"]:
        lines.append(f"prompts: {p['count']}, words mean {p['mean']:.1f} / median {p['median']:.0f}"
                     f"  (paper: {PAPER_PROMPT_WORDS['mean']} / {PAPER_PROMPT_WORDS['median']:.0f})")
    else:
        lines.append("prompts: none found")
    if st.get("cues", {}).get("count"):
        mix = st["cues"]["mix"]
        lines.append(f"required cues (prompt_meta, {st['cues']['count']} prompts): "
                     + ", ".join(f"{k} {100 * v:.1f} %" for k, v in mix.items()))
    if st["frames_with_labels"]:
        lines.append(f"referred objects per labelled frame: "
                     f"{st['referred_objects'] / st['frames_with_labels']:.2f}")
    lines.append(f"objects in label_2 (the referred ones in a grounding release), per class; "
                 f"{st['referred_objects']} in all:")
    for k, v in st["objects_per_class"].items():
        lines.append(f"  {k:<16} {v}")
    lines.append(format_table2(st["table2"], PAPER_TABLE2))
    if st.get("valid_boxes"):
        lines.append(format_valid_boxes(st["valid_boxes"], st.get("min_height_px")))
    return "\n".join(lines)


# ----- radar against the real frames -----------------------------------------------------------
RADAR_MARGIN = 0.3          # m added to each box side for the in-box radar returns (as REFERENCE §10)
MOVING_CLUTTER = 0.5        # m/s of |v_r_compensated|: a return outside every box that moves
RADAR_CLASSES = ("Car", "Pedestrian", "Cyclist")


def radar_frame_stats(radar, radar_xyz_lidar, boxes, classes, margin: float = RADAR_MARGIN) -> dict:
    """Radar returns of one scan against the frame's labelled boxes.

    ``radar`` (M, 7) ``[x y z RCS v_r v_r_comp time]``, ``radar_xyz_lidar`` (M, 3) the same
    returns in the LiDAR frame, ``boxes`` (K, 7) every labelled object (LiDAR frame),
    ``classes`` (K,).  Returns per class the in-box RCS values and returns per object, and the
    frame's RCS, the returns outside every box and their compensated velocity.
    """
    classes = np.asarray(classes, dtype=object)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7).copy()
    b[:, 3:6] += 2 * margin
    inside = points_in_boxes(radar_xyz_lidar, b) if len(b) else np.zeros((len(radar), 0), bool)
    out = {"rcs": radar[:, 3].astype(np.float64), "n": len(radar),
           "range": np.hypot(radar_xyz_lidar[:, 0], radar_xyz_lidar[:, 1]),
           "outside": ~inside.any(1), "v_comp": radar[:, 5].astype(np.float64), "classes": {}}
    for c in RADAR_CLASSES + ("Pedestrian+Cyclist",):
        cols = np.isin(classes.astype(str), c.split("+"))
        if not cols.any():
            continue
        m = inside[:, cols].any(1)
        out["classes"][c] = {"rcs": out["rcs"][m], "per_object": inside[:, cols].sum(0)}
    return out


def radar_stats(root, limit=None, frames=None) -> dict:
    """RCS inside the boxes against the frame, returns per object, moving clutter, returns per
    scan: what issue 12 compares between View-of-Delft and our radar (single scan, ``radar/``).

    Boxes are every labelled object (``label_all`` when the root has it, else ``label_2``;
    View-of-Delft's own ``label_2`` holds every object).  Per class: ``rcs_vs_frame`` is the
    mean over frames of (mean in-box RCS - the frame's mean RCS) in dB, ``rcs_positive`` the
    share of in-box returns with RCS > 0 dBsm, ``per_object`` the mean returns per box.
    ``frames``: an iterable of :func:`radar_frame_stats` results instead of a root.
    """
    if frames is None:
        vr = root if isinstance(root, VoDRoot) else VoDRoot(root, radar="R1")
        if vr.radar != "R1":
            vr = VoDRoot(vr.root, radar="R1")
        recs = []
        for fid, s in _frame_ids(vr, None, limit):
            f = vr.frame(fid, s)
            boxes = f.all_boxes if f.all_boxes is not None else f.boxes
            names = f.all_labels.name if f.all_labels is not None else f.classes
            recs.append(radar_frame_stats(f.radar, f.radar_lidar[:, :3], boxes, names))
    else:
        recs = list(frames)
    if not recs:
        raise ValueError("radar_stats: no frames")
    rcs_all = np.concatenate([r["rcs"] for r in recs])
    out_mask = np.concatenate([r["outside"] for r in recs])
    v_out = np.concatenate([r["v_comp"][r["outside"]] for r in recs])
    res = {"frames": len(recs), "returns_per_scan": float(np.mean([r["n"] for r in recs])),
           "frame_rcs_mean": float(np.mean([r["rcs"].mean() for r in recs if r["n"]])),
           "outside_rcs_positive": float(np.mean(rcs_all[out_mask] > 0)) if out_mask.any() else None,
           "moving_clutter": float(np.mean(np.abs(v_out) > MOVING_CLUTTER)) if len(v_out) else None,
           "range_median": float(np.median(np.concatenate([r["range"] for r in recs]))),
           "classes": {}}
    for c in RADAR_CLASSES + ("Pedestrian+Cyclist",):
        rows = [(r["classes"][c], r["rcs"].mean()) for r in recs if c in r["classes"]]
        if not rows:
            continue
        rel = [e["rcs"].mean() - fm for e, fm in rows if len(e["rcs"])]
        rcs = np.concatenate([e["rcs"] for e, _ in rows])
        res["classes"][c] = {
            "objects": int(sum(len(e["per_object"]) for e, _ in rows)),
            "per_object": float(np.mean(np.concatenate([e["per_object"] for e, _ in rows]))),
            "returns": int(len(rcs)),
            "rcs_vs_frame": float(np.mean(rel)) if rel else None,
            "rcs_positive": float(np.mean(rcs > 0)) if len(rcs) else None}
    return res


def format_radar_table(columns: dict) -> str:
    """A markdown table of :func:`radar_stats` results, one column per name in ``columns``."""
    names = list(columns)

    def num(v, fmt):
        return "-" if v is None else format(v, fmt)

    rows = [("returns per scan", lambda s: num(s["returns_per_scan"], ".0f")),
            ("frame mean RCS (dBsm)", lambda s: num(s["frame_rcs_mean"], ".1f")),
            ("median range of returns (m)", lambda s: num(s["range_median"], ".1f")),
            ("returns outside boxes with RCS > 0", lambda s: num(s["outside_rcs_positive"], ".0%")),
            (f"moving clutter (outside boxes, abs(v_r_comp) > {MOVING_CLUTTER} m/s)",
             lambda s: num(s["moving_clutter"], ".0%"))]
    for c in RADAR_CLASSES + ("Pedestrian+Cyclist",):
        rows.append((f"{c}: in-box RCS - frame mean (dB)",
                     lambda s, c=c: num(s["classes"].get(c, {}).get("rcs_vs_frame"), "+.1f")))
        rows.append((f"{c}: in-box returns with RCS > 0",
                     lambda s, c=c: num(s["classes"].get(c, {}).get("rcs_positive"), ".0%")))
        rows.append((f"{c}: returns per object (objects)",
                     lambda s, c=c: "-" if c not in s["classes"] else
                     f"{s['classes'][c]['per_object']:.1f} ({s['classes'][c]['objects']})"))
    lines = ["| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, fn in rows:
        lines.append(f"| {label} | " + " | ".join(fn(columns[n]) for n in names) + " |")
    return "\n".join(lines)
