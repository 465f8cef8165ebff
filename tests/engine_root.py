"""A tiny VoD-layout root built by hand for the engine tests (no generator needed).

Each frame: a 128 x 80 image with one coloured rectangle per object at its projected 2D box,
LiDAR points sampled inside every box plus ground points, a few radar points per object with
radial velocities, a prompt naming the referred object's colour and class, label_2 holding
the referred object only, ImageSets train/val. Small enough to write in well under a second.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from t2s.data.calib import Calib, format_calib
from t2s.data.kitti import Labels, format_labels, write_points
from t2s.geometry import alpha_from_rot, boxes_to_2d, lidar_boxes_to_camera_labels

W, H = 128, 80
COLOURS = {"red": (220, 40, 40), "blue": (40, 60, 220), "green": (40, 200, 60)}
SIZES = {"Car": (3.9, 1.7, 1.5), "Pedestrian": (0.7, 0.7, 1.75), "Cyclist": (1.8, 0.7, 1.7)}


def tiny_calib() -> Calib:
    # LiDAR (x fwd, y left, z up) -> camera (x right, y down, z fwd), camera 0.2 m to the left
    Tr = np.array([[0, -1, 0, 0.2], [0, 0, -1, 0.3], [1, 0, 0, 0.1], [0, 0, 0, 1]], float)
    P2 = np.array([[70.0, 0, 64.0, 0], [0, 70.0, 40.0, 0], [0, 0, 1, 0]])
    return Calib(P2=P2, R0_rect=np.eye(3), Tr_velo_to_cam=Tr)


def make_tiny_root(root, n_train: int = 8, n_val: int = 4, seed: int = 0) -> Path:
    from PIL import Image

    root = Path(root)
    rng = np.random.default_rng(seed)
    calib = tiny_calib()
    lidar_t = root / "lidar" / "training"
    radar_t = root / "radar_5frames" / "training"
    for d in ("velodyne", "calib", "image_2", "label_2", "prompt"):
        (lidar_t / d).mkdir(parents=True, exist_ok=True)
    for d in ("velodyne", "calib"):
        (radar_t / d).mkdir(parents=True, exist_ok=True)
    ids = [f"{i:05d}" for i in range(n_train + n_val)]
    for fid in ids:
        n_obj = int(rng.integers(2, 4))
        classes = rng.choice(list(SIZES), n_obj)
        colours = rng.choice(list(COLOURS), n_obj, replace=False)
        boxes = []
        for c in classes:
            l, w, h = SIZES[c]
            x, y = rng.uniform(8, 30), rng.uniform(-6, 6)
            boxes.append([x, y, -1.6 + h / 2, l, w, h, rng.uniform(-np.pi, np.pi)])
        boxes = np.array(boxes)
        # image: background + rectangles, far objects first
        img = np.full((H, W, 3), 90, np.uint8)
        img[H // 2:] = 60
        b2d, valid = boxes_to_2d(boxes, calib.Tr_velo_to_cam, calib.P2, (W, H))
        for k in np.argsort(-boxes[:, 0]):
            if valid[k]:
                x1, y1, x2, y2 = b2d[k].astype(int)
                img[y1:y2 + 1, x1:x2 + 1] = COLOURS[colours[k]]
        Image.fromarray(img).save(lidar_t / "image_2" / f"{fid}.png")
        # LiDAR: points inside every box + ground
        pts = []
        for b in boxes:
            n = 60
            local = rng.uniform(-0.5, 0.5, (n, 3)) * b[3:6]
            c, s = np.cos(b[6]), np.sin(b[6])
            xy = local[:, :2] @ np.array([[c, s], [-s, c]])
            pts.append(np.c_[xy + b[:2], local[:, 2] + b[2], rng.uniform(1, 255, n)])
        ground = np.c_[rng.uniform(0, 50, 300), rng.uniform(-25, 25, 300),
                       np.full(300, -1.6), rng.uniform(1, 50, 300)]
        lidar = np.concatenate(pts + [ground]).astype(np.float32)
        write_points(lidar_t / "velodyne" / f"{fid}.bin", lidar)
        # radar (radar frame = LiDAR frame here): 4 points per object, radial velocity
        rad = []
        for b in boxes:
            p = b[:3] + rng.normal(0, 0.3, (4, 3))
            v = rng.uniform(-3, 3)
            rad.append(np.c_[p, rng.uniform(-10, 10, 4), np.full(4, v), np.full(4, v), np.zeros(4)])
        write_points(radar_t / "velodyne" / f"{fid}.bin", np.concatenate(rad).astype(np.float32))
        (lidar_t / "calib" / f"{fid}.txt").write_text(format_calib(calib))
        (radar_t / "calib" / f"{fid}.txt").write_text(format_calib(calib))
        # referred object: the first; label file holds it alone
        ref = [0]
        loc, dims, rot = lidar_boxes_to_camera_labels(boxes[ref], calib.Tr_velo_to_cam)
        labels = Labels(name=np.array(classes[ref], dtype=object), truncated=np.zeros(1),
                        occluded=np.zeros(1, np.int64), alpha=alpha_from_rot(rot, loc),
                        bbox=b2d[ref], dims_hwl=dims, loc=loc, rot=rot, score=np.ones(1))
        (lidar_t / "label_2" / f"{fid}.txt").write_text(format_labels(labels))
        (lidar_t / "prompt" / f"{fid}.txt").write_text(
            f"the {colours[0]} {classes[0].lower()} {boxes[0, 0]:.0f} metres ahead\n")
    for base in (root / "lidar", root / "radar_5frames"):
        (base / "ImageSets").mkdir(parents=True, exist_ok=True)
        (base / "ImageSets" / "train.txt").write_text("\n".join(ids[:n_train]) + "\n")
        (base / "ImageSets" / "val.txt").write_text("\n".join(ids[n_train:]) + "\n")
    return root




def synth_root(base: Path, frames: int = 16, seed: int = 0) -> Path:
    """A small root written by ``python -m t2s synth`` (once per base folder): 16 frames at a
    tenth of the image size, two frames a scene so that every split gets frames."""
    import subprocess
    import sys

    out = Path(base) / f"synth_{frames}_{seed}"
    if not (out / "lidar" / "ImageSets" / "val.txt").exists():
        subprocess.run([sys.executable, "-m", "t2s", "synth", str(out), "--frames", str(frames),
                        "--seed", str(seed), "--image-scale", "0.1", "--frames-per-scene", "2",
                        "--workers", "1", "--quiet"], check=True,
                       cwd=Path(__file__).resolve().parents[1])
    return out
