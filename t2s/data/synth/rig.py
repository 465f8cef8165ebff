"""The template sensor rig: VoD's camera intrinsics and LiDAR / radar extrinsics.

The numbers are the calibration of the public View-of-Delft example frames (REFERENCE.md §2:
focal length about 1495 px, principal point about (961, 625), image 1936 x 1216; the radar
2.5 m ahead of and 1.15 m below the LiDAR).  They are facts about the real rig, kept here so
the generator needs no data on disk.
"""
from __future__ import annotations

import numpy as np

from ..calib import Calib
from ...geometry import radar_to_lidar_transform, to_homogeneous

IMAGE_SIZE = (1936, 1216)   # (W, H) full resolution

P2 = np.array([[1495.468642, 0.0, 961.272442, 0.0],
               [0.0, 1495.468642, 624.89592, 0.0],
               [0.0, 0.0, 1.0, 0.0]])
TR_LIDAR_TO_CAM = np.array([
    [-0.0079802, -0.9998541, 0.0151049, 0.151],
    [0.118497, -0.0159445, -0.9928264, -0.461],
    [0.9929224, -0.0061331, 0.1186069, -0.915]])
TR_RADAR_TO_CAM = np.array([
    [-0.013857, -0.9997468, 0.01772762, 0.05283124],
    [0.10934269, -0.01913807, -0.99381983, 0.98100483],
    [0.99390751, -0.01183297, 0.1095802, 1.44445002]])


def calibs(image_scale: float = 1.0):
    """(lidar Calib, radar Calib, image size (W, H)) for an image resized by ``image_scale``."""
    lid = Calib(P2=P2.copy(), R0_rect=np.eye(3), Tr_velo_to_cam=to_homogeneous(TR_LIDAR_TO_CAM))
    rad = Calib(P2=P2.copy(), R0_rect=np.eye(3), Tr_velo_to_cam=to_homogeneous(TR_RADAR_TO_CAM))
    size = image_size(image_scale)
    if image_scale != 1.0:
        # scale by the realised size ratio so that P2 matches the written pixels exactly
        fx, fy = size[0] / IMAGE_SIZE[0], size[1] / IMAGE_SIZE[1]
        for c in (lid, rad):
            c.P2[0, :] *= fx
            c.P2[1, :] *= fy
    return lid, rad, size


def image_size(image_scale: float):
    if not (0.0 < image_scale <= 1.0):
        raise ValueError(f"image scale must lie in (0, 1], got {image_scale}")
    return (max(16, int(round(IMAGE_SIZE[0] * image_scale))),
            max(16, int(round(IMAGE_SIZE[1] * image_scale))))


def radar_to_lidar() -> np.ndarray:
    """4x4 transform radar -> LiDAR of the template rig."""
    return radar_to_lidar_transform(to_homogeneous(TR_RADAR_TO_CAM), to_homogeneous(TR_LIDAR_TO_CAM))
