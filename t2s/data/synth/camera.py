"""The camera: the scene ray-traced through the calibration's projection (a per-pixel z-buffer).

Each pixel's ray (from ``P2`` and ``Tr_velo_to_cam``, so a scaled calibration renders a
scaled image) meets the nearest surface: sky, road (asphalt, lane markings, red cycle lanes,
paved sidewalks and parking bays), building facades with windows, poles, and object parts
shaded in their colour (Lambert term towards a per-scene sun, ambient light and exposure).
Nearer surfaces hide farther ones exactly.  Colour is the one property that only this
sensor sees.
"""
from __future__ import annotations

import io

import numpy as np

from ...geometry import box_corners, invert_transform, project_to_image, transform_points
from ..calib import Calib
from . import rays as R
from .scene import Layout, Snapshot

_GROUND_RGB = {"ego_lane": (78, 78, 82), "oncoming_lane": (78, 78, 82),
               "cycle_lane_left": (150, 72, 62), "cycle_lane_right": (150, 72, 62),
               "parking_left": (98, 96, 94), "parking_right": (98, 96, 94),
               "sidewalk_left": (160, 152, 142), "sidewalk_right": (160, 152, 142),
               "building": (120, 118, 112)}


_RAY_CACHE: dict = {}


def pixel_rays(calib: Calib, size):
    """Camera origin (3,) and unit ray directions (H, W, 3), both in the LiDAR frame (cached)."""
    key = (tuple(size), calib.P2.tobytes(), calib.sensor_to_cam.tobytes())
    if key not in _RAY_CACHE:
        _RAY_CACHE.clear()
        _RAY_CACHE[key] = _pixel_rays(calib, size)
    return _RAY_CACHE[key]


def _pixel_rays(calib: Calib, size):
    W, H = size
    K = calib.P2[:, :3]
    Kinv = np.linalg.inv(K)
    c_off = -Kinv @ calib.P2[:, 3]                # camera centre in the rectified camera frame
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    pix = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
    d_cam = pix @ Kinv.T                          # (H*W, 3)
    cam_to_lidar = invert_transform(calib.sensor_to_cam)
    d = d_cam @ cam_to_lidar[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origin = transform_points(c_off[None], cam_to_lidar)[0]
    return origin, d.reshape(H, W, 3)


def _selector(calib: Calib, size):
    W, H = size
    to_cam = calib.sensor_to_cam

    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                      [0, 4], [1, 5], [2, 6], [3, 7]])
    near = 0.1

    def select(box):
        corners = transform_points(box_corners(box[None])[0], to_cam)   # (8, 3) camera frame
        front = corners[:, 2] > near
        if not front.any():
            return None
        pts = corners[front]
        if not front.all():
            # the part in front of the near plane is the hull of the front corners and the
            # points where the box edges cross that plane
            a, b = corners[edges[:, 0]], corners[edges[:, 1]]
            cross = (a[:, 2] > near) != (b[:, 2] > near)
            a, b = a[cross], b[cross]
            lam = (near - a[:, 2]) / (b[:, 2] - a[:, 2])
            pts = np.concatenate([pts, a + lam[:, None] * (b - a)])
        uv, _ = project_to_image(pts, calib.P2)
        x0, y0 = np.floor(uv.min(0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(0)).astype(int) + 1
        x0, x1 = max(x0, 0), min(x1, W - 1)
        y0, y1 = max(y0, 0), min(y1, H - 1)
        if x1 < x0 or y1 < y0:
            return None
        return np.arange(y0, y1 + 1), np.arange(x0, x1 + 1)
    return select


def render(snap: Snapshot, layout: Layout, calib: Calib, size, sun, exposure, rng) -> np.ndarray:
    """Render the image (H, W, 3) uint8 of a snapshot."""
    W, H = size
    origin, dirs = pixel_rays(calib, size)
    walls = R.layout_walls(layout, snap.ego_offset[0])
    hits = R.cast_grid(origin, dirs, walls, snap.parts, _selector(calib, size))
    t = hits.t.reshape(-1)
    kind = hits.kind.reshape(-1)
    index = hits.index.reshape(-1)
    d = dirs.reshape(-1, 3)
    img = np.zeros((len(t), 3))
    # sky: brighter towards the horizon
    s = kind == R.KIND_NONE
    up = np.clip(d[s, 2], 0, 1)[:, None]
    img[s] = (1 - up) * np.array([200, 215, 230]) + up * np.array([95, 140, 205])
    fin = np.where(np.isfinite(t), t, 0.0)
    p = origin + d * fin[:, None]
    # ground
    g = kind == R.KIND_GROUND
    if g.any():
        xw, y = p[g, 0] + snap.ego_offset[0], p[g, 1]
        bi = layout.band_index(y)
        names = [b[0] for b in layout.bands] + ["building"]
        table = np.array([_GROUND_RGB.get(n, (120, 118, 112)) for n in names], dtype=np.float64)
        col = table[bi]
        is_drive = np.array([n in ("ego_lane", "oncoming_lane") for n in names] + [False])
        is_walk = np.array([n.startswith("sidewalk") for n in names] + [False])
        drive, walk = is_drive[bi], is_walk[bi]
        for n, lo, hi in layout.bands:
            if n == "ego_lane":
                col[np.abs(y - lo) < 0.08] = (225, 225, 220)
                col[(np.abs(y - hi) < 0.07) & ((xw % 9.0) < 3.0)] = (225, 225, 220)
            if n == "oncoming_lane":
                col[np.abs(y - hi) < 0.08] = (225, 225, 220)
        cross = layout.in_cross_street(xw) & ~drive
        col[cross] = (78, 78, 82)
        paved = walk & ~cross
        tile = ((np.floor(xw / 0.3) + np.floor(y / 0.3)) % 2 == 0)
        col[paved & tile] *= 0.93
        img[g] = col * (0.55 + 0.45 * max(sun[2], 0.0))
    # facades with windows
    w = kind == R.KIND_WALL
    if w.any():
        wi = index[w]
        base = np.array([wl.rgb for wl in walls], dtype=np.float64)[wi]
        along_x = np.array([abs(wl.p1[0] - wl.p0[0]) > abs(wl.p1[1] - wl.p0[1]) for wl in walls])
        along = np.where(along_x[wi], p[w, 0] + snap.ego_offset[0], p[w, 1])
        zz = p[w, 2]
        window = ((along % 3.0) > 1.7) & (((zz + 1.5) % 3.2) > 1.3) & (zz > 0.0)
        base[window] = (60, 70, 85)
        lam = np.abs(sun[1]) * 0.5 + 0.5
        img[w] = base * lam
    # object parts and poles: Lambert shading in their colour
    m = kind == R.KIND_PART
    if m.any():
        nrm = R.face_normals(snap.parts, index[m], hits.axis.reshape(-1)[m], d[m])
        lam = 0.5 + 0.5 * np.clip(nrm @ sun, 0, 1)
        img[m] = snap.part_rgb[index[m]] * lam[:, None]
    # aerial perspective and exposure
    haze = np.clip(fin / 250.0, 0, 0.5)[:, None] * (~s)[:, None]
    img = img * (1 - haze) + haze * np.array([190, 200, 210])
    img = img * exposure + rng.normal(0, 3.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8).reshape(H, W, 3)


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
