"""Reader for Mono3DRefer (the Mono3DVG release, REFERENCE.md §6) on KITTI folders.

Layout (the release's names; the KITTI names are accepted too)::

    ROOT/Mono3DRefer.json                       list of records (below)
    ROOT/Mono3DRefer_{train,val,test}_image.txt image names of each split, one a line
    ROOT/images/<im>.png   (or image_2/)        KITTI left colour images
    ROOT/calib/<im>.txt                         KITTI calibration (P2, R0_rect, Tr_velo_to_cam)
    ROOT/velodyne/<im>.bin                      optional: KITTI LiDAR, float32 N x 4
    ROOT/label_2/<im>.txt                       optional: all objects of the scene (KITTI labels)
    ROOT/test_instanceID_split.json             optional: {"Unique": [instanceID, ...], ...}

A record is ``{"im_name", "instanceID", "ann_id", "objectName", "description", "label_2"}``
where ``label_2`` is a *string* holding a Python list of one KITTI label's fields
``[type, truncated, occluded, alpha, x1, y1, x2, y2, h, w, l, x, y, z, ry(, score)]``.
Each record is one expression with one target.  Image names are KITTI's 6-digit ids.

``Unique`` (the target's class occurs once in the scene): from the release's instance-id
list when present, else from ``label_2/`` (all objects of the scene, DontCare excluded),
else unknown (-1).
"""
from __future__ import annotations

import ast
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError
from .calib import Calib, read_calib
from .kitti import LIDAR_RECORD, Labels, parse_label_lines, read_labels, read_points

__all__ = ["Mono3DReferSample", "Mono3DRefer", "parse_label_field"]

RECORD_KEYS = ("im_name", "instanceID", "ann_id", "objectName", "description", "label_2")
SPLITS = ("train", "val", "test")


@dataclass
class Mono3DReferSample:
    """One expression and its target (camera frame)."""

    im_name: str          # 6-digit KITTI image id
    instance_id: int
    ann_id: int
    object_name: str      # the record's class name (lower case in the release)
    description: str
    label: Labels         # the target as a one-object KITTI label
    box_camera: np.ndarray  # (7,) [x, y, z, l, h, w, ry], location = bottom centre


def parse_label_field(text, where: str = "<label_2>") -> Labels:
    """The record's ``label_2`` string (a Python list of KITTI fields) -> one-object Labels."""
    if isinstance(text, (list, tuple)):
        fields = list(text)
    else:
        try:
            fields = ast.literal_eval(str(text))
        except (ValueError, SyntaxError):
            raise DataError(f"{where}: 'label_2' is not a Python list literal: {str(text)[:60]!r}") from None
    if (isinstance(fields, (list, tuple)) and len(fields) == 1
            and isinstance(fields[0], (list, tuple))):
        fields = list(fields[0])
    if not isinstance(fields, (list, tuple)) or len(fields) not in (15, 16):
        n = len(fields) if isinstance(fields, (list, tuple)) else "no"
        raise DataError(f"{where}: 'label_2' must list 15 or 16 KITTI fields, found {n}")
    return parse_label_lines([" ".join(str(f) for f in fields)], where)


def _im(name) -> str:
    s = str(name).strip()
    if s.endswith((".png", ".jpg")):
        s = s[:-4]
    if not s.isdigit():
        raise DataError(f"image name {name!r} is not a KITTI id")
    return s.zfill(6)


class Mono3DRefer:
    """Index of a Mono3DRefer root: ``.samples(split)``, ``.calib(im)``, ``.scene_labels(im)``."""

    def __init__(self, root):
        self.root = Path(root)
        path = self.root / "Mono3DRefer.json"
        if not path.is_file():
            raise DataError(f"{path}: Mono3DRefer annotation file is missing")
        try:
            records = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(records, list):
            raise DataError(f"{path}: expected a JSON list of records, found {type(records).__name__}")
        self._samples = [self._sample(path, i, r) for i, r in enumerate(records)]
        self.splits = {}
        for s in SPLITS:
            f = self.root / f"Mono3DRefer_{s}_image.txt"
            if f.is_file():
                self.splits[s] = [_im(x) for x in f.read_text().split()]
        self.image_dir = next((self.root / d for d in ("images", "image_2")
                               if (self.root / d).is_dir()), self.root / "images")
        self.unique_ids = None
        u = self.root / "test_instanceID_split.json"
        if u.is_file():
            try:
                self.unique_ids = {int(x) for x in json.loads(u.read_text()).get("Unique", [])}
            except (json.JSONDecodeError, AttributeError, TypeError, ValueError) as e:
                raise DataError(f"{u}: expected {{'Unique': [instance ids]}} ({e})") from None

    @staticmethod
    def _sample(path, i, r) -> Mono3DReferSample:
        where = f"{path} record {i}"
        if not isinstance(r, dict):
            raise DataError(f"{where}: expected an object, found {type(r).__name__}")
        missing = [k for k in RECORD_KEYS if k not in r]
        if missing:
            raise DataError(f"{where}: missing key(s) {missing}")
        lab = parse_label_field(r["label_2"], where)
        d = lab.dims_hwl[0]
        box = np.array([*lab.loc[0], d[2], d[0], d[1], lab.rot[0]], dtype=np.float64)
        try:
            iid, aid = int(r["instanceID"]), int(r["ann_id"])
        except (TypeError, ValueError):
            raise DataError(f"{where}: instanceID / ann_id must be integers") from None
        return Mono3DReferSample(im_name=_im(r["im_name"]), instance_id=iid, ann_id=aid,
                                 object_name=str(r["objectName"]), description=str(r["description"]),
                                 label=lab, box_camera=box)

    def samples(self, split: str | None = None) -> list[Mono3DReferSample]:
        """The expressions of a split (all records when ``split`` is None)."""
        if split is None:
            return list(self._samples)
        if split not in self.splits:
            raise DataError(f"{self.root}: split file Mono3DRefer_{split}_image.txt is missing "
                            f"(found: {sorted(self.splits)})")
        keep = set(self.splits[split])
        return [s for s in self._samples if s.im_name in keep]

    def __len__(self) -> int:
        return len(self._samples)

    def image_path(self, im_name) -> Path:
        im = _im(im_name)
        for ext in (".png", ".jpg"):
            p = self.image_dir / f"{im}{ext}"
            if p.is_file():
                return p
        raise DataError(f"{self.image_dir / (im + '.png')}: image is missing")

    def calib(self, im_name) -> Calib:
        return read_calib(self.root / "calib" / f"{_im(im_name)}.txt")

    def velodyne(self, im_name) -> np.ndarray | None:
        """LiDAR points (N, 4) of the image, or None when the root has no velodyne/ folder."""
        d = self.root / "velodyne"
        if not d.is_dir():
            return None
        return read_points(d / f"{_im(im_name)}.bin", LIDAR_RECORD)

    def scene_labels(self, im_name) -> Labels | None:
        """All objects of the scene from ``label_2/`` (None when the folder is absent)."""
        d = self.root / "label_2"
        if not d.is_dir():
            return None
        return read_labels(d / f"{_im(im_name)}.txt")

    def unique_flag(self, sample: Mono3DReferSample) -> int:
        """1 if the target's class occurs once in the scene, 0 if not, -1 if unknown."""
        if self.unique_ids is not None:
            return int(sample.instance_id in self.unique_ids)
        scene = self.scene_labels(sample.im_name)
        if scene is None:
            return -1
        names = [n.lower() for n in scene.name if n != "DontCare"]
        return int(names.count(str(sample.label.name[0]).lower()) == 1)
