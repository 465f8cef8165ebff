"""Breakdowns of AP and grounding accuracy by required cue set, by class and by distance.

All from the same predictions that the headline numbers use:

* **cue set** (C, L, R, C+L, C+R, L+R, C+L+R): the frames whose prompt needs exactly that
  set of sensors (``prompt_meta`` sidecar ``cues``); AP is the VoD protocol on those frames
  only, Acc on their prompts.
* **sensor** (``needs C`` / ``no C``, and the same for L and R): the cue sets pooled by
  whether the prompt needs that sensor (colour and appearance need the camera, motion the
  radar), so a sensor's effect is read on larger groups than single cue sets; frames without
  cue metadata are in neither.
* **class**: AP is the protocol's per-class AP; Acc is over the prompts whose targets are
  all of that class (a prompt with targets of several classes counts under ``"mixed"``).
* **distance bin** (ground distance ``hypot(x, z)`` of the camera-frame location, metres):
  AP treats ground truth and detections outside the bin as ignored, exactly as the DCA
  region does (the official devkit's range-wise evaluation works the same way); Acc bins
  each prompt by its nearest target.

Each group reports ``frames`` / ``prompts``, EAA mAP (3D, R11 and R40) or the class's 3D AP,
and Acc@0.25 / Acc@0.5 / mean IoU (%).  Groups without prompts are left out.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..data.kitti import Labels
from .grounding import accuracy_table, top1_ious
from .vod_protocol import CLASSES, MIN_HEIGHT, FrameSet, evaluate_vod

__all__ = ["CUE_SETS", "cue_key", "distance_bins", "breakdown"]

CUE_SETS = ("C", "L", "R", "C+L", "C+R", "L+R", "C+L+R")
_LETTER = {"camera": "C", "lidar": "L", "radar": "R", "c": "C", "l": "L", "r": "R"}
DISTANCE_EDGES = (0.0, 10.0, 20.0, 30.0, np.inf)


def cue_key(cues) -> str | None:
    """("lidar", "camera") -> "C+L"; None or empty -> None."""
    if not cues:
        return None
    try:
        letters = {_LETTER[str(c).lower()] for c in cues}
    except KeyError as e:
        raise ValueError(f"unknown cue {e.args[0]!r}: use camera, lidar, radar") from None
    return "+".join(x for x in "CLR" if x in letters)


def _bin_name(lo, hi) -> str:
    return f">{lo:g}m" if not np.isfinite(hi) else f"{lo:g}-{hi:g}m"


def distance_bins(edges=DISTANCE_EDGES) -> dict:
    """Region functions ``name -> inside(loc_cam (N, 3))`` for the distance bins."""
    out = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        def inside(loc, lo=lo, hi=hi):
            d = np.hypot(loc[:, 0], loc[:, 2])
            return (d >= lo) & (d < hi)
        out[_bin_name(lo, hi)] = inside
    return out


def _group(gt, dt, sel, ious, min_height=MIN_HEIGHT) -> dict:
    sel = np.asarray(sel, dtype=bool)
    res = evaluate_vod([gt[i] for i in np.nonzero(sel)[0]], [dt[i] for i in np.nonzero(sel)[0]],
                       regions=("EAA",), min_height=min_height)["EAA"]
    out = {"frames": int(sel.sum()), "EAA_mAP_3d_R11": res["mAP_3d_R11"],
           "EAA_mAP_3d_R40": res["mAP_3d_R40"]}
    out.update({k: v for k, v in accuracy_table(ious[sel]).items() if k != "n"})
    out["prompts"] = int(sel.sum())
    return out


def breakdown(gt: Sequence[Labels], dt: Sequence[Labels], top1, targets, cues=None,
              classes=None, edges=DISTANCE_EDGES, mode: str = "oriented",
              frame: str = "lidar", min_height: float = MIN_HEIGHT) -> dict:
    """AP and Acc by cue set, class and distance bin (one prompt per frame).

    gt / dt: per-frame referred labels and predictions (camera frame, as for
    :func:`evaluate_vod`); top1 / targets: per-prompt top-1 box and target boxes (``frame``
    layout, as for :func:`t2s.eval.grounding.top1_ious`); cues: per-frame cue tuples (or
    None); classes: per-prompt target class lists (default: the classes in ``gt``).
    """
    n = len(gt)
    if len(dt) != n:
        raise ValueError(f"{n} ground-truth frames but {len(dt)} prediction frames")
    ious = top1_ious(top1, targets, mode=mode, frame=frame)
    if len(ious) != n:
        raise ValueError(f"{len(ious)} prompts for {n} frames: one prompt per frame expected")
    out = {"cues": {}, "sensor": {}, "class": {}, "distance": {}}
    # ---- by cue set, and pooled by whether the prompt needs a given sensor
    if cues is not None:
        keys = np.array([cue_key(c) or "" for c in cues], dtype=object)
        for k in CUE_SETS:
            sel = keys == k
            if sel.any():
                out["cues"][k] = _group(gt, dt, sel, ious, min_height)
        known = keys != ""
        for letter in "CLR":
            needs = np.array([letter in k.split("+") for k in keys])
            for name, sel in ((f"needs {letter}", needs & known), (f"no {letter}", ~needs & known)):
                if sel.any():
                    out["sensor"][name] = _group(gt, dt, sel, ious, min_height)
    # ---- by class
    classes = [list(g.name) for g in gt] if classes is None else [list(c) for c in classes]
    full = evaluate_vod(FrameSet.from_labels(gt, dt), regions=("EAA", "DCA"), min_height=min_height)
    kinds = np.array([c[0] if c and all(x == c[0] for x in c) else ("mixed" if c else "")
                      for c in classes], dtype=object)
    for c in list(CLASSES) + sorted(set(kinds) - set(CLASSES) - {""}):
        sel = kinds == c
        entry = {}
        if c in CLASSES:
            entry = {"EAA_3d_R11": full["EAA"][c]["3d_R11"], "EAA_3d_R40": full["EAA"][c]["3d_R40"],
                     "DCA_3d_R11": full["DCA"][c]["3d_R11"]}
        if sel.any() or entry:
            entry.update({k: v for k, v in accuracy_table(ious[sel]).items() if k != "n"})
            entry["prompts"] = int(sel.sum())
            out["class"][c] = entry
    # ---- by distance bin
    regions = distance_bins(edges)
    by_region = evaluate_vod(FrameSet.from_labels(gt, dt), regions=regions, min_height=min_height)
    near = np.array([np.hypot(g.loc[:, 0], g.loc[:, 2]).min() if len(g) else np.nan for g in gt])
    for name, inside in regions.items():
        lo_hi = inside(np.stack([np.nan_to_num(near, nan=-1.0), np.zeros(n), np.zeros(n)], 1))
        sel = lo_hi & np.isfinite(near)
        entry = {"EAA_mAP_3d_R11": by_region[name]["mAP_3d_R11"],
                 "EAA_mAP_3d_R40": by_region[name]["mAP_3d_R40"]}
        entry.update({k: v for k, v in accuracy_table(ious[sel]).items() if k != "n"})
        entry["prompts"] = int(sel.sum())
        out["distance"][name] = entry
    return out
