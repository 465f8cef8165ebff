"""KITTI-format label files and point-cloud ``.bin`` files, as VoD stores them.

A label line has 15 fields, or 16 with a score (REFERENCE.md §2):
``class truncated occluded alpha x1 y1 x2 y2 h w l x y z rot [score]``.
In VoD ``truncated`` holds the moving flag (1 moving, 0 not) or a track id, so it is kept as a
float and exposed as :attr:`Labels.moving` only through the reader's interpretation.
Every line is checked for plausibility (:func:`labels_from_rows`: positive sizes, angles in
range, known truncation / occlusion codes, one field count a file), so that a line missing a
field is refused with ``file:line`` and the field instead of being read shifted.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError, DataWarning
from ..io import atomic_write_bytes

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


# Plausibility of a label line (every reader goes through :func:`labels_from_rows`).  A line
# missing a middle field is still 15 fields long when it had a score: every later field moves
# one place left, which these checks catch (a location read as a size, a rot read as z ...).
LINE_FIELDS = (15, 16)
OCCLUSION_CODES = (0, 1, 2, 3)  # KITTI: 0 visible .. 3 unknown; VoD uses 0, 1, 2
ANGLE_TOL = 1e-3                # written angles are rounded to 6 decimals
ROT_LIMIT = 2 * np.pi           # VoD's own rot reaches -4.7 (outside [-pi, pi], REFERENCE.md §2)
ALPHA_LIMIT = np.pi             # alpha is wrapped to [-pi, pi] in VoD, KITTI and our writers
ALPHA_MISMATCH = 0.1            # rad: VoD alpha is rot - atan2(x, z) exactly
_alpha_warned: set = set()      # files warned about (a few, not one per frame of a data set)
_ALPHA_WARN_FILES = 3


def _layout_hint(n: int) -> str:
    names = " ".join(LABEL_FIELDS[:15])
    return f"expected 15 or 16 fields, found {n} (layout: {names} [score])"


def _line_problem(name: str, tok: list, v: np.ndarray, zero_size_ok: bool):
    """(field, message) of the first implausible field of one line (v: 15 values), or None."""
    if name == "DontCare":  # KITTI's placeholders (-1, -10, -1000) are not boxes
        return None
    t, occ, alpha = v[0], v[1], v[2]
    if t < 0 or (t > 1 and t != np.round(t)):
        return "truncated", (f"is {tok[1]}: expected a truncation in [0, 1], VoD's moving flag "
                             f"(0 or 1) or a track id (a whole number >= 0)")
    if occ not in OCCLUSION_CODES:
        return "occluded", f"is {tok[2]}: expected an occlusion code 0, 1, 2 or 3"
    if abs(alpha) > ALPHA_LIMIT + ANGLE_TOL:
        return "alpha", f"is {tok[3]}: outside [-pi, pi]"
    if v[5] < v[3] - ANGLE_TOL:
        return "x2", f"is {tok[6]}, left of x1 = {tok[4]}: the 2D box is inverted"
    if v[6] < v[4] - ANGLE_TOL:
        return "y2", f"is {tok[7]}, above y1 = {tok[5]}: the 2D box is inverted"
    for j, key in ((7, "h"), (8, "w"), (9, "l")):
        if v[j] < 0 or (v[j] == 0 and not zero_size_ok):
            return key, f"is {tok[j + 1]}: box sizes (h, w, l) must be positive"
    if abs(v[13]) > ROT_LIMIT + ANGLE_TOL:
        return "rot", f"is {tok[14]}: outside [-2 pi, 2 pi]"
    return None


def labels_from_rows(rows, values, path="<labels>", zero_size_ok: bool = False,
                     check_alpha: bool = False) -> Labels:
    """Labels from parsed rows after the plausibility checks; the first bad line raises
    :class:`DataError` with ``file:line`` and the field.

    ``rows``: ``(line_number, tokens)`` per non-empty line (15 or 16 tokens); ``values``:
    (N, 15) floats of the fields after the class, the score column 1.0 where absent.
    Checks: sizes ``h, w, l > 0`` (``>= 0`` with ``zero_size_ok``, for prediction files whose
    sizes are rounded to 6 decimals), ``alpha`` within [-pi, pi] and ``rot`` within
    [-2 pi, 2 pi] (a 1e-3 tolerance), ``truncated`` in [0, 1] or a whole number >= 0 (VoD: the
    moving flag or a track id), ``occluded`` one of 0-3, ``x1 <= x2`` and ``y1 <= y2``, and one
    field count for the whole file.  ``DontCare`` lines are only checked for numbers.  With
    ``check_alpha`` (VoD-layout roots, whose alpha is ``rot - atan2(x, z)`` exactly) a line
    whose alpha disagrees by more than 0.1 rad gets a :class:`DataWarning`: a missing field
    that leaves every value plausible shows there.
    """
    if not rows:
        return Labels()
    v = np.asarray(values, dtype=np.float64).reshape(len(rows), 15)
    counts = [len(tok) for _, tok in rows]
    usual = max(LINE_FIELDS, key=counts.count)
    for (i, tok), vals, n in zip(rows, v, counts):
        bad = _line_problem(tok[0], tok, vals, zero_size_ok)
        if bad is not None:
            hint = ""
            if n != usual:
                hint = (f" (this line has {n} fields, the file's other lines {usual}: a missing "
                        f"or extra field shifts the ones after it)")
            elif n == 15:
                hint = " (15 fields: is one missing?)"
            raise DataError(f"{path}:{i}: field '{bad[0]}' {bad[1]}{hint}")
    odd = next(((i, n) for (i, _), n in zip(rows, counts) if n != usual), None)
    if odd is not None:
        k = next(i for (i, _), n in zip(rows, counts) if n == usual)
        raise DataError(f"{path}:{odd[0]}: {odd[1]} fields, but line {k} has {usual}: a field is "
                        f"missing or extra (every line of a file has the same layout)")
    if check_alpha:
        _check_alpha(rows, v, path)
    names = np.array([tok[0] for _, tok in rows], dtype=object)
    return Labels(name=names, truncated=v[:, 0], occluded=v[:, 1].astype(np.int64), alpha=v[:, 2],
                  bbox=v[:, 3:7], dims_hwl=v[:, 7:10], loc=v[:, 10:13], rot=v[:, 13], score=v[:, 14])


def _check_alpha(rows, v, path) -> None:
    key = str(path)
    if key in _alpha_warned or len(_alpha_warned) >= _ALPHA_WARN_FILES:
        return
    x, z = v[:, 10], v[:, 12]
    expect = v[:, 13] - np.arctan2(x, z)
    diff = np.abs((expect - v[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    care = np.array([tok[0] != "DontCare" for _, tok in rows]) & (np.hypot(x, z) > 0.5)
    bad = np.nonzero(care & (diff > ALPHA_MISMATCH))[0]
    if len(bad):
        j = int(bad[0])
        _alpha_warned.add(key)
        more = (" (further files are not reported)"
                if len(_alpha_warned) >= _ALPHA_WARN_FILES else "")
        warnings.warn(f"{path}:{rows[j][0]}: alpha {v[j, 2]:.4f} differs from rot - atan2(x, z) "
                      f"= {(expect[j] + np.pi) % (2 * np.pi) - np.pi:.4f} by {diff[j]:.2f} rad: "
                      f"is a field missing? (the line is read as it stands){more}",
                      DataWarning, stacklevel=4)


def parse_label_lines(lines, path="<labels>", zero_size_ok: bool = False,
                      check_alpha: bool = False) -> Labels:
    """Parse label lines; a malformed or implausible line raises DataError with file:line and
    the field (checks: :func:`labels_from_rows`)."""
    rows, values = [], []
    for i, line in enumerate(lines, start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in LINE_FIELDS:
            raise DataError(f"{path}:{i}: {_layout_hint(len(parts))}")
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
        rows.append((i, parts))
        values.append(vals)
    return labels_from_rows(rows, values, path, zero_size_ok=zero_size_ok, check_alpha=check_alpha)


def read_labels(path, zero_size_ok: bool = False, check_alpha: bool = False) -> Labels:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: label file is missing")
    return parse_label_lines(path.read_text().splitlines(), path, zero_size_ok=zero_size_ok,
                             check_alpha=check_alpha)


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
    atomic_write_bytes(path, np.ascontiguousarray(points, dtype=np.float32).tobytes())
