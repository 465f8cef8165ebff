"""KITTI/VoD calibration files: ``P0..P3``, ``R0_rect``, ``Tr_velo_to_cam``, ``Tr_imu_to_velo``.

In a VoD root the ``lidar/`` calib maps LiDAR -> camera and the ``radar/`` calib maps
radar -> camera under the same key ``Tr_velo_to_cam`` (REFERENCE.md §2).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..geometry import to_homogeneous


@dataclass
class Calib:
    """One calibration file. ``P2`` (3, 4), ``R0_rect`` (3, 3), ``Tr_velo_to_cam`` (4, 4)."""

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray

    @property
    def sensor_to_cam(self) -> np.ndarray:
        """4x4 transform from this file's sensor (LiDAR or radar) to the rectified camera."""
        R0 = np.eye(4)
        R0[:3, :3] = self.R0_rect
        return R0 @ self.Tr_velo_to_cam

    @property
    def sensor_to_img(self) -> np.ndarray:
        """4x4 projection sensor -> image (homogeneous: rows 0-2 are P2 @ sensor_to_cam)."""
        out = np.eye(4)
        out[:3, :] = self.P2 @ self.sensor_to_cam
        return out

    def scaled(self, factor: float) -> "Calib":
        """Calibration of an image resized by ``factor`` (intrinsics scaled together)."""
        P2 = self.P2.copy()
        P2[:2, :] *= factor
        return Calib(P2=P2, R0_rect=self.R0_rect.copy(), Tr_velo_to_cam=self.Tr_velo_to_cam.copy())


def _floats(path, key, values, n):
    try:
        arr = np.array([float(v) for v in values], dtype=np.float64)
    except ValueError as e:
        raise DataError(f"{path}: key '{key}' holds a non-number ({e})") from None
    if arr.size != n:
        raise DataError(f"{path}: key '{key}' has {arr.size} numbers, expected {n}")
    return arr


def read_calib(path) -> Calib:
    """Read a calib .txt; raises :class:`DataError` naming the file and key on bad input."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: calibration file is missing")
    entries = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        entries[key.strip()] = rest.split()
    for key in ("P2", "Tr_velo_to_cam"):
        if key not in entries:
            raise DataError(f"{path}: calibration key '{key}' is missing")
    P2 = _floats(path, "P2", entries["P2"], 12).reshape(3, 4)
    R0 = (_floats(path, "R0_rect", entries["R0_rect"], 9).reshape(3, 3)
          if entries.get("R0_rect") else np.eye(3))
    Tr = to_homogeneous(_floats(path, "Tr_velo_to_cam", entries["Tr_velo_to_cam"], 12).reshape(3, 4))
    return Calib(P2=P2, R0_rect=R0, Tr_velo_to_cam=Tr)


def format_calib(calib: Calib) -> str:
    """Text of a calib file in VoD's layout (P0..P3 equal to P2, empty Tr_imu_to_velo)."""
    def fmt(a):
        return " ".join(f"{v:.12g}" for v in np.asarray(a).ravel())
    p = fmt(calib.P2)
    lines = [f"P{i}: {p}" for i in range(4)]
    lines.append(f"R0_rect: {fmt(calib.R0_rect)}")
    lines.append(f"Tr_velo_to_cam: {fmt(calib.Tr_velo_to_cam[:3, :])}")
    lines.append("Tr_imu_to_velo: ")
    return "\n".join(lines) + "\n"
