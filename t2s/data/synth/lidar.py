"""A 64-beam rotating LiDAR (HDL-64-like vertical field) simulated by ray casting.

Beams: an upper block of 32 lasers from +2.0 to -8.33 deg (about 1/3 deg apart) and a lower
block of 32 from -8.83 to -24.33 deg (1/2 deg apart), as on a Velodyne HDL-64; ``columns``
azimuth steps per revolution (2650 by default: 64 x 2650 = 169,600 rays, the order of a real
VoD frame's ~170k points).  Every ray returns its nearest surface (ground, facade, object part,
pole), so occlusion is exact.  Range noise is Gaussian, returns drop out at random and more at
long range, and reflectance (1..255) depends on the material and the incidence angle only:
an object's colour never reaches the LiDAR.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import rays as R
from .scene import LIDAR_HEIGHT, Layout, Snapshot

UPPER = np.linspace(2.0, -8.33, 32)
LOWER = np.linspace(-8.83, -24.33, 32)
ELEVATIONS_DEG = np.concatenate([UPPER, LOWER])   # (64,)


@dataclass(frozen=True)
class LidarConfig:
    columns: int = 2650
    range_noise: float = 0.02       # m (1 sigma)
    dropout: float = 0.04           # random loss of returns
    far_dropout_range: float = 70.0  # m, beyond this returns fade out linearly ...
    max_range: float = 120.0        # ... to nothing at this range
    min_range: float = 2.0          # m, returns off the ego vehicle are removed


_DIR_CACHE: dict = {}


def beam_directions(columns: int) -> np.ndarray:
    """Unit ray directions (64, columns, 3) of one revolution, azimuth from -pi."""
    if columns not in _DIR_CACHE:
        el = np.radians(ELEVATIONS_DEG)[:, None]
        az = (-np.pi + (np.arange(columns) + 0.5) * 2 * np.pi / columns)[None, :]
        _DIR_CACHE[columns] = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                        np.sin(el) * np.ones_like(az)], axis=-1)
    return _DIR_CACHE[columns]


def angular_footprint(box, origin, margin_deg=0.3):
    """Conservative azimuth interval (centre, half width) and elevation interval of a box.

    Returns None when the origin is inside (or almost inside) the box's bounding circle.
    """
    d = box[:2] - origin[:2]
    dist = float(np.hypot(d[0], d[1]))
    half_diag = 0.5 * float(np.hypot(box[3], box[4]))
    if dist <= half_diag + 0.05:
        return None
    az_c = float(np.arctan2(d[1], d[0]))
    az_half = float(np.arcsin(min(1.0, half_diag / dist))) + np.radians(margin_deg)
    r_lo, r_hi = dist - half_diag, dist + half_diag
    z_lo, z_hi = box[2] - box[5] / 2 - origin[2], box[2] + box[5] / 2 - origin[2]
    els = np.arctan2([z_lo, z_lo, z_hi, z_hi], [r_lo, r_hi, r_lo, r_hi])
    m = np.radians(margin_deg)
    return az_c, az_half, float(els.min() - m), float(els.max() + m)


def _selector(columns, origin):
    el = np.radians(ELEVATIONS_DEG)
    daz = 2 * np.pi / columns

    def select(box):
        fp = angular_footprint(box, origin)
        if fp is None:
            return np.arange(64), np.arange(columns)
        az_c, az_half, el_lo, el_hi = fp
        rows = np.nonzero((el >= el_lo) & (el <= el_hi))[0]
        c0 = int(np.floor((az_c - az_half + np.pi) / daz))
        c1 = int(np.ceil((az_c + az_half + np.pi) / daz))
        return rows, np.arange(c0, c1 + 1) % columns
    return select


def _ground_reflectance(layout: Layout, x_world, y):
    """Base reflectance of the ground at world (x, y): asphalt, paint, cycle lane, pavement."""
    names = [b[0] for b in layout.bands]
    base = np.array([20.0 if n.startswith("cycle") else 32.0 if n.startswith(("sidewalk", "parking"))
                     else 14.0 for n in names] + [32.0])
    drive = np.array([n in ("ego_lane", "oncoming_lane") for n in names] + [False])
    bi = layout.band_index(y)
    refl = base[bi]
    cross = layout.in_cross_street(x_world) & ~drive[bi]
    refl[cross] = 14.0
    # lane markings: dashed centre line and solid edges of the driving lanes
    lo, hi = layout.band("ego_lane")
    far = layout.band("oncoming_lane")[1]
    paint = (np.abs(y - lo) < 0.08) | (np.abs(y - far) < 0.08) | \
        ((np.abs(y - hi) < 0.07) & ((x_world % 9.0) < 3.0))
    refl[paint] = 140.0
    return refl


def simulate_lidar(snap: Snapshot, layout: Layout, rng, cfg: LidarConfig = LidarConfig()):
    """One revolution in the LiDAR frame.

    Returns points (N, 4) float32 ``[x, y, z, reflectance]``, per-object hit counts (O,) and
    per-object unoccluded footprints (O,) (rays that would hit the object if it were alone).
    """
    origin = np.zeros(3)
    dirs = beam_directions(cfg.columns)
    walls = R.layout_walls(layout, snap.ego_offset[0])
    hits = R.cast_grid(origin, dirs, walls, snap.parts, _selector(cfg.columns, origin))
    t = hits.t.reshape(-1)
    kind = hits.kind.reshape(-1)
    index = hits.index.reshape(-1)
    axis = hits.axis.reshape(-1)
    flat = dirs.reshape(-1, 3)
    n_obj = len(snap.boxes)
    # keep-probability: random dropout and fading returns at long range
    keep_p = (1.0 - cfg.dropout) * np.clip((cfg.max_range - t) / (cfg.max_range - cfg.far_dropout_range), 0, 1)
    keep = np.isfinite(t) & (t >= cfg.min_range) & (rng.random(len(t)) < keep_p)
    t, kind, index, axis, d = t[keep], kind[keep], index[keep], axis[keep], flat[keep]
    rng_noisy = t + rng.normal(0.0, cfg.range_noise, len(t))
    xyz = d * rng_noisy[:, None]
    # reflectance: material x incidence, with speckle
    refl = np.empty(len(t))
    cos_inc = np.ones(len(t))
    g = kind == R.KIND_GROUND
    refl[g] = _ground_reflectance(layout, xyz[g, 0] + snap.ego_offset[0], xyz[g, 1])
    cos_inc[g] = np.abs(d[g, 2])
    w = kind == R.KIND_WALL
    refl[w] = 70.0
    cos_inc[w] = np.abs(d[w, 1])
    p = kind == R.KIND_PART
    if p.any():
        refl[p] = snap.part_refl[index[p]]
        nrm = R.face_normals(snap.parts, index[p], axis[p], d[p])
        cos_inc[p] = np.abs(np.sum(nrm * d[p], axis=1))
    refl = refl * (0.3 + 0.7 * np.sqrt(cos_inc)) * rng.lognormal(0.0, 0.25, len(t))
    refl = np.clip(np.round(refl), 1, 255)
    pts = np.concatenate([xyz, refl[:, None]], axis=1).astype(np.float32)
    owner = np.full(len(t), -1)
    owner[p] = snap.part_owner[index[p]]
    counts = np.bincount(owner[owner >= 0], minlength=n_obj)[:n_obj]
    unocc = np.zeros(n_obj, dtype=np.int64)
    po = snap.part_owner
    np.add.at(unocc, po[po >= 0], hits.unoccluded[po >= 0])
    return pts, counts, unocc
