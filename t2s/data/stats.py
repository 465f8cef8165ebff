"""Statistics of a VoD-layout root, as ``t2s info`` prints them.

``table2(root)`` is the paper's Table 2 (mean number of points inside a referred box, per
class, for radar with 1/3/5 accumulated scans and for LiDAR).  Choices: points are counted
with :func:`t2s.geometry.count_points_in_boxes` on the referred boxes in the LiDAR frame;
radar points are first mapped radar -> camera -> LiDAR with the two calibs; every referred
object of every labelled frame counts once (test frames without labels add nothing).
``PAPER_TABLE2`` holds the paper's numbers for comparisons (``format_table2(t, PAPER_TABLE2)``).
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from ..geometry import count_points_in_boxes, radar_to_lidar_transform, transform_points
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
        "table2": table2(vr, counts=counts),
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
    lines.append(f"objects in label_2 (the referred ones in a grounding release), per class; "
                 f"{st['referred_objects']} in all:")
    for k, v in st["objects_per_class"].items():
        lines.append(f"  {k:<16} {v}")
    lines.append(format_table2(st["table2"], PAPER_TABLE2))
    return "\n".join(lines)
