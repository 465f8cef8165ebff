"""Write tiny VoD-layout roots into a temporary folder, with point counts known by construction.

Each frame holds a Car (static) and a Pedestrian (moving) whose LiDAR boxes are fixed; the
LiDAR scan has ``LIDAR_IN`` points inside each box plus background points far outside; the
radar folder for ``Rk`` has ``k * RADAR_IN_PER_SCAN`` points inside each box (written in the
radar frame, 2.5 m ahead of and 1 m below the LiDAR).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from t2s import geometry as g
from t2s.data.calib import Calib, format_calib
from t2s.data.kitti import Labels, format_labels, write_points

BOXES = np.array([[10.0, 2.0, -0.8, 4.0, 1.8, 1.6, 0.3],      # Car
                  [8.0, -3.0, -0.9, 0.6, 0.6, 1.7, 0.0]])     # Pedestrian
CLASSES = ("Car", "Pedestrian")
MOVING = (0.0, 1.0)
LIDAR_IN = (50, 12)  # LiDAR points inside each box
RADAR_IN_PER_SCAN = (2, 1)  # radar points inside each box per accumulated scan
IMAGE_SIZE = (64, 40)
P2 = np.array([[40.0, 0, 32, 0], [0, 40.0, 20, 0], [0, 0, 1, 0]])
TR_LIDAR = np.array([[0., -1., 0., 0.05], [0., 0., -1., -0.2], [1., 0., 0., -0.1], [0, 0, 0, 1]])
RADAR_IN_LIDAR = np.array([2.5, 0.0, -1.0])  # radar origin in the LiDAR frame
TR_RADAR = TR_LIDAR.copy()
TR_RADAR[:3, 3] = TR_LIDAR[:3, :3] @ RADAR_IN_LIDAR + TR_LIDAR[:3, 3]
RADAR_DIRS = {"R1": ("radar", 1), "R3": ("radar_3frames", 3), "R5": ("radar_5frames", 5)}


def points_inside(rng, box, n):
    local = rng.uniform(-0.45, 0.45, size=(n, 3)) * box[3:6]
    c, s = np.cos(box[6]), np.sin(box[6])
    xy = np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], 1)
    return np.concatenate([xy + box[:2], local[:, 2:3] + box[2]], axis=1)


def labels_for(boxes=BOXES, classes=CLASSES, moving=MOVING) -> Labels:
    loc, dims, rot = g.lidar_boxes_to_camera_labels(boxes, TR_LIDAR)
    bbox, _ = g.boxes_to_2d(boxes, TR_LIDAR, P2, IMAGE_SIZE)
    return Labels(name=np.array(classes, dtype=object), truncated=np.array(moving),
                  occluded=np.zeros(len(boxes), np.int64), alpha=g.alpha_from_rot(rot, loc),
                  bbox=bbox, dims_hwl=dims, loc=loc, rot=rot, score=np.ones(len(boxes)))


def write_root(root, ids=("00001", "00002"), splits=None, radars=("R1",), prompts=True,
               radar_extras="absent", sidecars=False, test_in_testing=False, seed=0):
    """Write a root; ``splits`` maps split -> ids (None: no ImageSets); returns ``root``.

    ``radar_extras``: how image_2/label_2/pose appear in the radar folders: "absent",
    "symlink" or "copy".  Test-split frames get no label file.  With ``test_in_testing``
    test frames go to ``testing/`` instead of ``training/``.
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    split_of = {i: s for s, lst in (splits or {}).items() for i in lst}
    from PIL import Image
    for fid in ids:
        split = split_of.get(fid, "all")
        sub = "testing" if (split == "test" and test_in_testing) else "training"
        L = root / "lidar" / sub
        inside = [points_inside(rng, b, n) for b, n in zip(BOXES, LIDAR_IN)]
        background = np.concatenate([rng.uniform([30, -20, -2], [45, 20, 2], size=(300, 3))])
        xyz = np.concatenate(inside + [background])
        lidar = np.concatenate([xyz, rng.uniform(1, 255, size=(len(xyz), 1))], axis=1)
        write_points(L / "velodyne" / f"{fid}.bin", lidar)
        (L / "calib").mkdir(parents=True, exist_ok=True)
        (L / "calib" / f"{fid}.txt").write_text(format_calib(Calib(P2, np.eye(3), TR_LIDAR)))
        (L / "image_2").mkdir(parents=True, exist_ok=True)
        Image.new("RGB", IMAGE_SIZE, (90, 120, 150)).save(L / "image_2" / f"{fid}.png")
        (L / "pose").mkdir(parents=True, exist_ok=True)
        (L / "pose" / f"{fid}.json").write_text("\n".join(
            json.dumps({k: np.eye(4).ravel().tolist()})
            for k in ("odomToCamera", "mapToCamera", "UTMToCamera")) + "\n")
        if split != "test":
            (L / "label_2").mkdir(parents=True, exist_ok=True)
            (L / "label_2" / f"{fid}.txt").write_text(format_labels(labels_for()))
        if prompts:
            (L / "prompt").mkdir(parents=True, exist_ok=True)
            (L / "prompt" / f"{fid}.txt").write_text(f"  the moving pedestrian left of the "
                                                       f"car in frame {fid}\n")
        if sidecars:
            for d in ("label_all", "objects", "prompt_meta"):
                (L / d).mkdir(parents=True, exist_ok=True)
            (L / "label_all" / f"{fid}.txt").write_text(format_labels(labels_for()))
            (L / "objects" / f"{fid}.json").write_text(json.dumps({"objects": [
                {"class": c, "colour": "red", "velocity": [0.0, 0.0, 0.0], "moving": bool(m),
                 "referred": True} for c, m in zip(CLASSES, MOVING)]}))
            (L / "prompt_meta" / f"{fid}.json").write_text(json.dumps(
                {"cues": ["lidar", "radar"], "meaning": {"class": "Pedestrian"}}))
        for key in radars:
            name, scans = RADAR_DIRS[key]
            R = root / name / sub
            pts = np.concatenate([points_inside(rng, b, n * scans)
                                  for b, n in zip(BOXES, RADAR_IN_PER_SCAN)]
                                 + [rng.uniform([30, -20, -2], [45, 20, 2], size=(20, 3))])
            pts_radar = pts - RADAR_IN_LIDAR  # same axes, shifted origin
            feats = np.concatenate([pts_radar, rng.normal(size=(len(pts), 3)),
                                    -rng.integers(0, scans, size=(len(pts), 1))], axis=1)
            write_points(R / "velodyne" / f"{fid}.bin", feats)
            (R / "calib").mkdir(parents=True, exist_ok=True)
            (R / "calib" / f"{fid}.txt").write_text(format_calib(Calib(P2, np.eye(3), TR_RADAR)))
    for key in radars:
        for sub in ("training", "testing"):
            R = root / RADAR_DIRS[key][0] / sub
            if not R.is_dir():
                continue
            for d in ("image_2", "label_2", "pose"):
                src = root / "lidar" / sub / d
                if not src.is_dir() or radar_extras == "absent":
                    continue
                if radar_extras == "symlink":
                    os.symlink(os.path.relpath(src, R), R / d)
                else:
                    shutil.copytree(src, R / d)
    if splits:
        sets = root / "lidar" / "ImageSets"
        sets.mkdir(parents=True, exist_ok=True)
        for s, lst in splits.items():
            (sets / f"{s}.txt").write_text("".join(f"{i}\n" for i in lst))
    return root
