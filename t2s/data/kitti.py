"""KITTI-format label files and point-cloud ``.bin`` files, as VoD stores them.

A label line has 15 fields, or 16 with a score (REFERENCE.md §2):
``class truncated occluded alpha x1 y1 x2 y2 h w l x y z rot [score]``.
In VoD ``truncated`` holds the moving flag (1 moving, 0 not) or a track id, so it is kept as a
float and exposed as :attr:`Labels.moving` only through the reader's interpretation.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError, DataWarning

VOD_CLASSES = (
    "Car", "Pedestrian", "Cyclist", "rider", "bicycle", "bicycle_rack", "human_depiction",
    "moped_scooter", "motor", "ride_other", "ride_uncertain", "truck", "vehicle_other",
)
EVAL_CLASSES = ("Car", "Pedestrian", "Cyclist")
LABEL_FIELDS = ("class", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2",
                "h", "w", "l", "x", "y", "z", "rot", "score")

LIDAR_RECORD = 4   # x, y, z, reflectance
RADAR_RECORD = 7   # x, y, z, RCS, v_r, v_r_compensated, time


@dataclass
class Labels:
    """Objects of one label file, as parallel arrays (N = number of objects)."""

    name: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))  # (N,) str
    truncated: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) VoD: moving flag
    occluded: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (N,)
    alpha: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,)
    bbox: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # (N, 4) x1 y1 x2 y2
    dims_hwl: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) h w l
    loc: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) bottom centre, cam
    rot: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,)
    score: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) 1.0 when absent

    def __len__(self) -> int:
        return len(self.name)

    def select(self, mask) -> "Labels":
        mask = np.asarray(mask)
        return Labels(**{k: getattr(self, k)[mask] for k in self.__dataclass_fields__})

    @staticmethod
    def concat(parts) -> "Labels":
        parts = list(parts)
        if not parts:
            return Labels()
        return Labels(**{k: np.concatenate([getattr(p, k) for p in parts])
                         for k in Labels.__dataclass_fields__})


def parse_label_lines(lines, path="<labels>") -> Labels:
    """Parse label lines; a malformed line raises DataError with file:line and the field."""
    rows = []
    for i, line in enumerate(lines, start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (15, 16):
            raise DataError(f"{path}:{i}: expected 15 or 16 fields, found {len(parts)}")
        vals = []
        for j, p in enumerate(parts[1:], start=1):
            try:
                v = float(p)
            except ValueError:
                raise DataError(f"{path}:{i}: field '{LABEL_FIELDS[j]}' is not a number: {p!r}") from None
            if not np.isfinite(v):
                raise DataError(f"{path}:{i}: field '{LABEL_FIELDS[j]}' is not finite: {p!r}")
            vals.append(v)
        if len(vals) == 14:
            vals.append(1.0)
        rows.append((parts[0], vals))
    if not rows:
        return Labels()
    names = np.array([r[0] for r in rows], dtype=object)
    v = np.array([r[1] for r in rows], dtype=np.float64)  # (N, 15)
    return Labels(name=names, truncated=v[:, 0], occluded=v[:, 1].astype(np.int64), alpha=v[:, 2],
                  bbox=v[:, 3:7], dims_hwl=v[:, 7:10], loc=v[:, 10:13], rot=v[:, 13], score=v[:, 14])


def read_labels(path) -> Labels:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: label file is missing")
    return parse_label_lines(path.read_text().splitlines(), path)


def format_labels(labels: Labels, with_score: bool = False) -> str:
    """KITTI text of ``labels`` (15 fields, or 16 with ``with_score``)."""
    out = []
    for i in range(len(labels)):
        f = [labels.name[i], f"{labels.truncated[i]:g}", f"{int(labels.occluded[i])}",
             f"{labels.alpha[i]:.6f}", *[f"{x:.4f}" for x in labels.bbox[i]],
             *[f"{x:.6f}" for x in labels.dims_hwl[i]], *[f"{x:.6f}" for x in labels.loc[i]],
             f"{labels.rot[i]:.6f}"]
        if with_score:
            f.append(f"{labels.score[i]:.6f}")
        out.append(" ".join(f))
    return "\n".join(out) + ("\n" if out else "")


def read_points(path, record: int, drop_nonfinite: bool = True) -> np.ndarray:
    """Read a float32 ``.bin`` of ``record`` values per point -> (N, record) float32.

    A size that is not a whole number of records raises DataError (size and record size named);
    rows with non-finite values are dropped with a counted :class:`DataWarning`.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: point file is missing")
    size = path.stat().st_size
    rec_bytes = 4 * record
    if size % rec_bytes:
        raise DataError(f"{path}: size {size} bytes is not a whole number of {record}-float32 "
                        f"records ({rec_bytes} bytes each)")
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, record)
    if drop_nonfinite:
        ok = np.isfinite(pts).all(1)
        if not ok.all():
            warnings.warn(f"{path}: dropped {int((~ok).sum())} of {len(pts)} points with "
                          f"non-finite values", DataWarning, stacklevel=2)
            pts = pts[ok]
    return pts


def write_points(path, points) -> None:
    from ..io import atomic_write_bytes
    atomic_write_bytes(path, np.ascontiguousarray(points, dtype=np.float32).tobytes())
