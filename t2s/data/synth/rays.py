"""Vectorised ray casting shared by the LiDAR, radar and camera simulators.

The world is the ground plane ``z = -LIDAR_HEIGHT``, vertical building facades (rectangles
standing on the ground) and oriented boxes (object parts, poles).  Rays are cast on a 2D
grid (LiDAR: beam x azimuth column; camera: pixel row x column); each box is intersected
only with the sub-grid that its angular footprint covers, so the cost grows with the solid
angle that objects fill, not with (rays x boxes).  The nearest hit wins, which gives exact
occlusion between all surfaces.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import LIDAR_HEIGHT, Layout

KIND_NONE, KIND_GROUND, KIND_WALL, KIND_PART = 0, 1, 2, 3


def ray_box(origin, dirs, box, need_axis: bool = True):
    """Slab intersection of rays with one oriented box.

    origin (3,), dirs (R, 3) (any length), box (7,) ``x y z l w h yaw``.
    Returns t (R,) (inf where missed or where the origin is inside) and the local axis (R,)
    int of the entry face (0 x, 1 y, 2 z; None unless ``need_axis``).
    """
    c, s = np.cos(box[6]), np.sin(box[6])
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])   # local -> world
    o = (np.asarray(origin, dtype=np.float64) - box[:3]) @ rot    # (3,) local
    d = dirs @ rot                                                 # (R, 3) local
    half = 0.5 * box[3:6]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    t_lo = np.minimum(t1, t2)
    t_near = t_lo.max(1)
    t_far = np.maximum(t1, t2).min(1)
    hit = (t_near <= t_far) & (t_near > 1e-6)
    t = np.where(hit, t_near, np.inf)
    return t, (np.argmax(t_lo, axis=1) if need_axis else None)


def ray_ground(origin, dirs):
    """Distance along rays (R, 3) to the ground plane z = -LIDAR_HEIGHT (inf if never)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-LIDAR_HEIGHT - origin[2]) / dirs[:, 2]
    return np.where((dirs[:, 2] < -1e-9) & (t > 0), t, np.inf)


@dataclass
class Wall:
    p0: np.ndarray      # (2,) xy
    p1: np.ndarray      # (2,) xy
    height: float
    rgb: tuple
    refl: float


def layout_walls(layout: Layout, ego_x: float) -> list:
    """Facades of a layout in the LiDAR frame of an ego at world x = ego_x."""
    far = 400.0
    walls = []
    cols = ((150, 110, 90), (170, 160, 140))
    for side, y, h, rgb in (("l", layout.facade_left, layout.building_heights[0], cols[0]),
                            ("r", layout.facade_right, layout.building_heights[1], cols[1])):
        if layout.cross_x is None:
            segs = [(-far, far)]
        else:
            a, b = layout.cross_x - layout.cross_width / 2, layout.cross_x + layout.cross_width / 2
            segs = [(-far, a), (b, far)]
            # side-street facades (perpendicular to the main street)
            yy = (y, y + np.sign(y) * 60.0)
            for xw in (a, b):
                walls.append(Wall(np.array([xw - ego_x, yy[0]]), np.array([xw - ego_x, yy[1]]),
                                  h, rgb, 70.0))
        for x0, x1 in segs:
            walls.append(Wall(np.array([x0 - ego_x, y]), np.array([x1 - ego_x, y]), h, rgb, 70.0))
    return walls


def ray_wall(origin, dirs, wall: Wall):
    """Distance along rays (R, 3) to a vertical rectangle standing on the ground (inf if missed)."""
    e = wall.p1 - wall.p0
    w = wall.p0 - origin[:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = dirs[:, 0] * e[1] - dirs[:, 1] * e[0]
        t = (w[0] * e[1] - w[1] * e[0]) / denom
        s = (w[0] * dirs[:, 1] - w[1] * dirs[:, 0]) / denom
    z = origin[2] + t * dirs[:, 2]
    ok = (np.abs(denom) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1) \
        & (z >= -LIDAR_HEIGHT) & (z <= -LIDAR_HEIGHT + wall.height)
    return np.where(ok, t, np.inf)


@dataclass
class Hits:
    """Nearest hits on a ray grid (G = grid shape)."""

    t: np.ndarray       # G  distance along the (unnormalised) ray, inf = no hit
    kind: np.ndarray    # G  KIND_*
    index: np.ndarray   # G  part index (KIND_PART) or wall index (KIND_WALL), else -1
    axis: np.ndarray    # G  entry-face axis of a part hit
    unoccluded: np.ndarray  # (P,) rays that would hit each part if it were alone (its footprint)


def cast_grid(origin, dirs, walls, parts, select):
    """Cast a grid of rays against ground, walls and parts.

    origin (3,); dirs (Gr, Gc, 3); parts (P, 7); ``select(part) -> (rows, cols)`` integer index
    arrays (or None to skip) naming the sub-grid that can hit a part.
    """
    shape = dirs.shape[:2]
    flat = dirs.reshape(-1, 3)
    t, kind, index = _background_hits(origin, flat, walls)
    t = t.reshape(shape)
    kind = kind.reshape(shape)
    index = index.reshape(shape)
    axis = np.zeros(shape, dtype=np.int8)
    unocc = np.zeros(len(parts), dtype=np.int64)
    for p in range(len(parts)):
        sel = select(parts[p])
        if sel is None:
            continue
        rows, cols = sel
        if len(rows) == 0 or len(cols) == 0:
            continue
        ix = np.ix_(rows, cols)
        sub = dirs[ix].reshape(-1, 3)
        tp, ax = ray_box(origin, sub, parts[p])
        unocc[p] = int(np.isfinite(tp).sum())
        tp = tp.reshape(len(rows), len(cols))
        closer = tp < t[ix]
        if not closer.any():
            continue
        t_sub, k_sub, i_sub, a_sub = t[ix], kind[ix], index[ix], axis[ix]
        t_sub[closer] = tp[closer]
        k_sub[closer] = KIND_PART
        i_sub[closer] = p
        a_sub[closer] = ax.reshape(tp.shape)[closer]
        t[ix], kind[ix], index[ix], axis[ix] = t_sub, k_sub, i_sub, a_sub
    return Hits(t=t, kind=kind, index=index, axis=axis, unoccluded=unocc)


def _background_hits(origin, flat, walls):
    """Nearest hit of rays (R, 3) on the ground and the walls -> t (R,), kind (R,), index (R,)."""
    t = ray_ground(origin, flat)
    kind = np.where(np.isfinite(t), KIND_GROUND, KIND_NONE).astype(np.int8)
    index = np.full(t.shape, -1, dtype=np.int32)
    for k, wall in enumerate(walls):
        tw = ray_wall(origin, flat, wall)
        closer = tw < t
        t = np.where(closer, tw, t)
        kind[closer] = KIND_WALL
        index[closer] = k
    return t, kind, index


def cast_rays(origin, dirs, walls, parts):
    """Nearest hit of a few arbitrary rays (R, 3) (no sub-grid selection) -> t, kind, index."""
    flat = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    t, kind, index = _background_hits(origin, flat, walls)
    for p in range(len(parts)):
        tp, _ = ray_box(origin, flat, parts[p], need_axis=False)
        closer = tp < t
        t = np.where(closer, tp, t)
        kind[closer] = KIND_PART
        index[closer] = p
    return t, kind, index


def face_normals(parts, index, axis, dirs):
    """World normals (R, 3) of part hits (index, axis (R,)), facing against the rays (R, 3)."""
    yaw = parts[index, 6]
    c, s = np.cos(yaw), np.sin(yaw)
    n = np.zeros((len(index), 3))
    n[axis == 0, 0], n[axis == 0, 1] = c[axis == 0], s[axis == 0]
    n[axis == 1, 0], n[axis == 1, 1] = -s[axis == 1], c[axis == 1]
    n[axis == 2, 2] = 1.0
    flip = np.sign(np.sum(n * dirs, axis=1))
    return -n * np.where(flip == 0, 1.0, flip)[:, None]
