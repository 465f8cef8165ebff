"""KITTI-format prediction folders in and out, and ground-truth / prediction folder pairs.

A prediction line has 16 fields: ``class truncated occluded alpha x1 y1 x2 y2 h w l x y z
rot score`` (camera frame, ``x y z`` the bottom centre).  The writer takes LiDAR boxes and
produces everything the VoD protocol looks at from them: the camera-frame label through
``Tr_velo_to_cam`` (:func:`t2s.geometry.lidar_boxes_to_camera_labels`), the real 2D box of
the projected box clipped to the image (:func:`t2s.geometry.boxes_to_2d`; the 40-pixel
height rule reads it) and ``alpha = rot - atan2(x, z)``.  Fields the protocol does not use
are written as ``truncated 0`` and ``occluded 0``.  A box with no corner in front of the
camera is written with the empty 2D box ``0 0 0 0``: the protocol ignores it (< 40 px).
Every frame gets a file, empty when it has no box: the official evaluation silently skips
frames whose file is missing.

Reading a GT / prediction pair (:func:`load_folders`): the frames are the ground-truth files
(or the ids given); a frame with ground truth but no prediction file counts its ground truth
as missed (an empty prediction) and is named in a :class:`~t2s.errors.DataWarning`;
``missing="skip"`` drops such frames instead, which is what the official code does
(silently there, with the warning here).  A prediction file without ground truth, or a
prediction line without a score, raises :class:`~t2s.errors.DataError`.  Only ``*.txt``
files directly in each folder are read (the official reader also walks subfolders).
"""
from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from ..data.calib import Calib
from ..data.kitti import (VOD_CLASSES, Labels, format_labels, labels_from_rows,
                          parse_label_lines)
from ..errors import DataError, DataWarning
from ..geometry import alpha_from_rot, boxes_to_2d, lidar_boxes_to_camera_labels
from ..io import atomic_write_text

__all__ = ["predictions_to_labels", "format_predictions", "write_predictions",
           "write_labels_file", "read_predictions", "read_ground_truth", "list_frames", "load_folders"]

_TXT = re.compile(r"^(\d+)\.txt$")


def _frame_name(frame_id) -> str:
    s = str(frame_id).strip()
    if not s.isdigit():
        raise DataError(f"frame id {frame_id!r} is not a number")
    return s.zfill(5)


def _class_names(labels, n: int) -> np.ndarray:
    labels = np.asarray(labels).reshape(-1)
    if len(labels) != n:
        raise ValueError(f"{n} boxes but {len(labels)} labels")
    if labels.dtype.kind in "iu":
        if n and (labels.min() < 0 or labels.max() >= len(VOD_CLASSES)):
            raise ValueError(f"class index out of range 0..{len(VOD_CLASSES) - 1}: {labels}")
        return np.array([VOD_CLASSES[i] for i in labels], dtype=object)
    names = labels.astype(str)
    bad = [s for s in names if not s or " " in s]
    if bad:
        raise ValueError(f"class names must be non-empty words, got {bad[:3]}")
    return names.astype(object)


def predictions_to_labels(boxes_lidar, scores, labels, calib: Calib, image_size) -> Labels:
    """LiDAR boxes (K, 7) + scores (K,) + classes (K,) names or VOD_CLASSES indices -> Labels.

    ``image_size`` is (width, height) of the image the 2D boxes are clipped to.
    """
    boxes = np.asarray(boxes_lidar, dtype=np.float64).reshape(-1, 7)
    k = len(boxes)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(scores) != k:
        raise ValueError(f"{k} boxes but {len(scores)} scores")
    names = _class_names(labels, k)
    if not np.isfinite(boxes).all() or not np.isfinite(scores).all():
        raise ValueError("boxes and scores must be finite")
    T = calib.sensor_to_cam
    loc, dims, rot = lidar_boxes_to_camera_labels(boxes, T)  # (K,3) bottom centre, (K,3) hwl, (K,)
    bbox, valid = boxes_to_2d(boxes, T, calib.P2, image_size)  # (K, 4), (K,)
    bbox = np.where(valid[:, None], bbox, 0.0)
    return Labels(name=names, truncated=np.zeros(k), occluded=np.zeros(k, dtype=np.int64),
                  alpha=alpha_from_rot(rot, loc) if k else np.zeros(0), bbox=bbox,
                  dims_hwl=dims, loc=loc, rot=rot, score=scores)


def format_predictions(labels: Labels) -> str:
    """KITTI text of prediction labels: 16 fields a line (with the score)."""
    return format_labels(labels, with_score=True)


def write_predictions(folder, frame_id, boxes_lidar, scores, labels, calib: Calib,
                      image_size) -> Path:
    """Write ``<folder>/<frame_id>.txt`` (16 fields a line; an empty file for no box)."""
    path = Path(folder) / f"{_frame_name(frame_id)}.txt"
    atomic_write_text(path, format_predictions(
        predictions_to_labels(boxes_lidar, scores, labels, calib, image_size)))
    return path


def write_labels_file(folder, frame_id, labels: Labels, with_score: bool = False) -> Path:
    """Write a KITTI label file (15 fields, or 16 with scores) for ``frame_id``."""
    path = Path(folder) / f"{_frame_name(frame_id)}.txt"
    atomic_write_text(path, format_labels(labels, with_score=with_score))
    return path


def _parse_fast(lines, path, need_score: bool) -> Labels:
    """Bulk parse of label lines (numbers converted by numpy in one call), then the
    plausibility checks of :func:`t2s.data.kitti.labels_from_rows`.

    Any irregularity (field count, a non-number, a non-finite value) falls back to
    :func:`t2s.data.kitti.parse_label_lines`, whose error names the file, line and field.
    Prediction files may hold zero sizes (the writer rounds to 6 decimals); ground truth not.
    """
    zero_ok = need_score
    if need_score:
        for i, line in enumerate(lines, start=1):
            if len(line.split()) == 15:
                raise DataError(f"{path}:{i}: prediction line has 15 fields: the 16th (score) "
                                f"is needed to rank detections (or another field is missing)")
    rows = [(i, ln.split()) for i, ln in enumerate(lines, start=1)]
    rows = [(i, r) for i, r in rows if r]
    if not rows:
        return Labels()
    n = {len(r) for _, r in rows}
    if len(n) != 1 or n.pop() not in (15, 16):
        return parse_label_lines(lines, path, zero_size_ok=zero_ok)
    try:
        v = np.array([r[1:] for _, r in rows], dtype=np.float64)  # (N, 14 or 15)
    except ValueError:
        return parse_label_lines(lines, path, zero_size_ok=zero_ok)
    if not np.isfinite(v).all():
        return parse_label_lines(lines, path, zero_size_ok=zero_ok)
    if v.shape[1] == 14:
        v = np.concatenate([v, np.ones((len(v), 1))], axis=1)
    return labels_from_rows(rows, v, path, zero_size_ok=zero_ok)


def read_predictions(path) -> Labels:
    """Read a prediction file; every line must carry its score (16 fields)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: prediction file is missing")
    return _parse_fast(path.read_text().splitlines(), path, need_score=True)


def read_ground_truth(path) -> Labels:
    """Read a ground-truth label file (15 or 16 fields); same result as ``read_labels``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: label file is missing")
    return _parse_fast(path.read_text().splitlines(), path, need_score=False)


def list_frames(folder) -> list[str]:
    """Frame ids of the ``<digits>.txt`` files directly in ``folder``, sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: folder is missing")
    return sorted(m.group(1) for p in folder.iterdir() if (m := _TXT.match(p.name)) and p.is_file())


def load_folders(gt_dir, pred_dir, frames: Sequence | None = None, missing: str = "count"):
    """Read a ground-truth and a prediction folder for the VoD protocol.

    ``frames``: ids to evaluate (default: every ground-truth file).  ``missing``: ``"count"``
    (a frame without a prediction file counts its ground truth as missed) or ``"skip"``
    (the official behaviour: the frame is left out).  Either way missing files are named in
    a :class:`DataWarning`.  Returns ``(ids, gt_labels, pred_labels, missing_ids)``.
    """
    if missing not in ("count", "skip"):
        raise ValueError(f"missing must be 'count' or 'skip', got {missing!r}")
    gt_dir, pred_dir = Path(gt_dir), Path(pred_dir)
    gt_ids = list_frames(gt_dir)
    pred_ids = set(list_frames(pred_dir))
    if frames is None:
        ids = gt_ids
    else:
        ids = sorted({_frame_name(f) for f in frames})
        absent = sorted(set(ids) - set(gt_ids))
        if absent:
            raise DataError(f"{gt_dir}: no ground-truth file for {len(absent)} requested frame(s), "
                            f"e.g. {absent[:5]}")
    orphans = sorted(pred_ids - set(gt_ids)) if frames is None else []
    if orphans:
        raise DataError(f"{pred_dir}: {len(orphans)} prediction file(s) without ground truth in "
                        f"{gt_dir}, e.g. {[o + '.txt' for o in orphans[:5]]}")
    missing_ids = [i for i in ids if i not in pred_ids]
    if missing_ids:
        what = ("their ground truth counts as missed" if missing == "count"
                else "they are skipped (missing='skip', as the official code does)")
        warnings.warn(f"{pred_dir}: {len(missing_ids)} of {len(ids)} frame(s) have no prediction "
                      f"file ({', '.join(missing_ids[:10])}{' ...' if len(missing_ids) > 10 else ''}); "
                      f"{what}", DataWarning, stacklevel=2)
        if missing == "skip":
            ids = [i for i in ids if i in pred_ids]
    gts = [read_ground_truth(gt_dir / f"{i}.txt") for i in ids]
    preds = [read_predictions(pred_dir / f"{i}.txt") if i in pred_ids else Labels() for i in ids]
    return ids, gts, preds, missing_ids
