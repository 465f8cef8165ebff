"""Grounding accuracy: Acc@0.25 / Acc@0.5 / mean IoU of the top-1 box of each prompt.

For every prompt the model's top-1 box is compared with the referred box(es) by oriented 3D
IoU (:mod:`t2s.eval.iou`, exact).  A prompt counts as correct at threshold ``t`` when that IoU
is *above* ``t`` (strictly, as the Mono3DVG tester does).  A prompt with several referred
boxes (Talk2Sensors) scores the IoU of its top-1 box with the target it overlaps most; a
prompt without a predicted box scores 0.

Splits (Mono3DRefer's protocol, REFERENCE.md §6): ``Unique`` = the prompt has one target and
its class occurs exactly once among all objects of the scene; ``Multiple`` = the others;
``Overall`` = all.  The scene's classes must be given (``scene_classes``, e.g. from the
``label_all`` sidecar or the KITTI label file), or the Unique flags directly (``unique``, e.g.
from Mono3DRefer's instance-id list); a prompt whose scene is unknown counts in ``Overall``
only.  All numbers are percentages.

``mode="mono3dvg_compat"`` reproduces the released Mono3DVG tester instead (camera-frame
boxes only): it takes the box centre as the bottom centre lifted by h/2, then an *axis-aligned*
IoU that ignores the yaw and lays the sizes (h, w, l) along the camera axes (x, y, z) --
height along x, width along y (vertical), length along z -- in float32.  That IoU is wrong for
any box not facing sideways; the mode exists only to compare with numbers published from it.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .iou import iou_3d_camera_pairs, iou_3d_pairs

__all__ = ["MODES", "compat_iou_mono3dvg", "top1_ious", "unique_flags", "accuracy_table",
           "grounding_accuracy"]

MODES = ("oriented", "mono3dvg_compat")
THRESHOLDS = (0.25, 0.5)


def compat_iou_mono3dvg(pred_cam, gt_cam) -> np.ndarray:
    """The released Mono3DVG tester's IoU of aligned pairs of camera boxes (P, 7) -> (P,).

    Camera boxes are ``[x, y, z, l, h, w, ry]`` (bottom centre).  Yaw is ignored; the box is
    ``[x, y - h/2, z]`` +- ``(h, w, l) / 2`` along ``(x, y, z)`` (the tester's axis mix-up).
    """
    def six(b):
        b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
        h, w, l = b[:, 4], b[:, 5], b[:, 3]
        return np.stack([b[:, 0], b[:, 1] - h / 2.0, b[:, 2], h, w, l], 1).astype(np.float32)
    a, b = six(pred_cam), six(gt_cam)
    hi = np.minimum(a[:, :3] + a[:, 3:] / 2, b[:, :3] + b[:, 3:] / 2)  # (P, 3)
    lo = np.maximum(a[:, :3] - a[:, 3:] / 2, b[:, :3] - b[:, 3:] / 2)
    ok = (hi > lo).all(1)
    inter = np.where(ok, np.prod(hi - lo, 1), 0.0)
    union = np.prod(a[:, 3:], 1) + np.prod(b[:, 3:], 1) - inter
    return np.where(ok, inter / np.where(union > 0, union, 1.0), 0.0).astype(np.float64)


def _as_list(boxes, name):
    if isinstance(boxes, np.ndarray) and boxes.ndim == 2:
        return [boxes[i:i + 1] for i in range(len(boxes))]
    out = []
    for i, b in enumerate(boxes):
        b = np.zeros((0, 7)) if b is None else np.asarray(b, dtype=np.float64)
        if b.size and b.shape[-1] != 7:
            raise ValueError(f"{name}[{i}]: expected boxes of 7 values, got shape {b.shape}")
        out.append(b.reshape(-1, 7))
    return out


def top1_ious(pred_top1, targets, mode: str = "oriented", frame: str = "lidar") -> np.ndarray:
    """IoU of each prompt's top-1 box with its best target -> (N,) (0 with no prediction).

    pred_top1: N arrays (1, 7) (or (0, 7) for no box), or one (N, 7) array; targets: N arrays
    (K, 7).  ``frame`` says how the boxes are laid out: ``"lidar"`` (t2s.geometry boxes) or
    ``"camera"`` (``[x, y, z, l, h, w, ry]``, KITTI bottom centre).
    """
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; use one of {MODES}")
    if frame not in ("lidar", "camera"):
        raise ValueError(f"frame must be 'lidar' or 'camera', got {frame!r}")
    if mode == "mono3dvg_compat" and frame != "camera":
        raise ValueError("mode 'mono3dvg_compat' needs camera-frame boxes (frame='camera')")
    preds, tgts = _as_list(pred_top1, "pred_top1"), _as_list(targets, "targets")
    if len(preds) != len(tgts):
        raise ValueError(f"{len(preds)} predictions but {len(tgts)} target sets")
    n = len(preds)
    has = np.array([len(p) > 0 for p in preds], dtype=bool)
    k = np.array([len(t) for t in tgts])
    # one pair per (prompt, target), the prompt's first (top-1) box against each target
    idx = np.repeat(np.arange(n), k)
    P = np.stack([p[0] if len(p) else np.zeros(7) for p in preds]) if n else np.zeros((0, 7))
    T = np.concatenate(tgts) if tgts else np.zeros((0, 7))
    if mode == "mono3dvg_compat":
        iou = compat_iou_mono3dvg(P[idx], T)
    else:
        iou = (iou_3d_pairs if frame == "lidar" else iou_3d_camera_pairs)(P[idx], T)
    best = np.zeros(n)
    if len(idx):
        np.maximum.at(best, idx, iou)
    return np.where(has, best, 0.0)


def unique_flags(target_classes, scene_classes) -> np.ndarray:
    """Per prompt: 1 unique, 0 multiple, -1 unknown (no scene classes) -> (N,) int8.

    target_classes: N lists of the referred objects' classes; scene_classes: N lists of the
    classes of all objects in the scene (or None where unknown).
    """
    out = np.full(len(target_classes), -1, dtype=np.int8)
    for i, (t, s) in enumerate(zip(target_classes, scene_classes)):
        if s is None:
            continue
        t, s = list(t), list(s)
        out[i] = 1 if (len(t) == 1 and s.count(t[0]) == 1) else 0
    return out


def accuracy_table(ious, thresholds=THRESHOLDS) -> dict:
    """{"Acc@t": %, "mean_iou": %, "n": N} of per-prompt IoUs (strictly above t)."""
    ious = np.asarray(ious, dtype=np.float64)
    out = {}
    for t in thresholds:
        out[f"Acc@{t:g}"] = float((ious > t).mean() * 100) if len(ious) else 0.0
    out["mean_iou"] = float(ious.mean() * 100) if len(ious) else 0.0
    out["n"] = int(len(ious))
    return out


def grounding_accuracy(pred_top1, targets, scene_classes: Sequence | None = None,
                       target_classes: Sequence | None = None, unique=None,
                       mode: str = "oriented", frame: str = "lidar",
                       thresholds=THRESHOLDS) -> dict:
    """Acc@0.25 / Acc@0.5 / mean IoU (%), overall and in the Unique / Multiple splits.

    Returns ``{"Acc@0.25", "Acc@0.5", "mean_iou", "n"}`` (Overall) plus ``"Overall"``,
    ``"Unique"``, ``"Multiple"`` tables of the same keys, and ``"mode"``.  The splits come from
    ``unique`` ((N,) bool / 0-1, or -1 for unknown) or from ``target_classes`` with
    ``scene_classes`` (:func:`unique_flags`); without either, Unique and Multiple are empty.
    """
    ious = top1_ious(pred_top1, targets, mode=mode, frame=frame)
    if unique is not None:
        flags = np.asarray(unique).astype(np.int8).reshape(-1)
        if len(flags) != len(ious):
            raise ValueError(f"{len(flags)} unique flags for {len(ious)} prompts")
    elif target_classes is not None and scene_classes is not None:
        if len(target_classes) != len(ious) or len(scene_classes) != len(ious):
            raise ValueError("target_classes and scene_classes need one entry per prompt")
        flags = unique_flags(target_classes, scene_classes)
    else:
        flags = np.full(len(ious), -1, dtype=np.int8)
    overall = accuracy_table(ious, thresholds)
    out = dict(overall)
    out["Overall"] = overall
    out["Unique"] = accuracy_table(ious[flags == 1], thresholds)
    out["Multiple"] = accuracy_table(ious[flags == 0], thresholds)
    out["mode"] = mode
    return out
