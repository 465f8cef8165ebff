"""Exact IoU of rotated boxes (float64, numpy): BEV polygon clipping and 3D = BEV x height.

The bird's-eye-view intersection of two rotated rectangles is found by clipping one
rectangle against the four half-planes of the other (Sutherland-Hodgman, vectorised over
pairs) and measuring the clipped convex polygon with the shoelace formula.  Clipping keeps a
vertex whose signed distance is >= 0 and only ever inserts points *on* the segment between a
vertex inside and one outside, so the result is right in the degenerate cases that break
corner-collection methods:

* identical boxes -> IoU 1 (to rounding, ~1e-15);
* touching boxes (a shared edge or a corner) -> IoU 0;
* nested boxes -> area(inner) / area(outer);
* disjoint boxes -> exactly 0 (a bounding-circle test skips the clipping).

The official VoD / KITTI evaluation code computes the rotated IoU in float32 by collecting
the corners of each box that lie inside the other plus the edge-edge crossings, then sorting
them by angle.  For two *exactly identical* boxes every corner lies on the other box's
boundary and the collinear edges give no well-defined crossings, so that code returns 0 or
1/3 instead of 1 at most angles (1 only at multiples of pi/2; checked against vod-tudelft
1.0.3, which is why that package shifts one side by +0.01 rad).  The functions here are right there; ``tests/test_eval_iou.py`` checks it.

Box layouts
-----------
* LiDAR boxes ``(N, 7) [x, y, z_centre, l, w, h, yaw]`` (:mod:`t2s.geometry`): BEV in the
  x-y plane, ``l`` along the heading ``(cos yaw, sin yaw)``, height ``[z - h/2, z + h/2]``.
* Camera-frame KITTI boxes ``(N, 7) [x, y, z, l, h, w, ry]`` as the official code stacks
  them (``location`` bottom centre, ``dimensions`` in l-h-w order, ``rotation_y``): BEV in
  the camera x-z plane, ``l`` along ``(cos ry, -sin ry)`` in (x, z), height ``[y - h, y]``
  (camera y points down).  :func:`camera_boxes_from_labels` builds them from
  :class:`t2s.data.kitti.Labels`.
* Generic rectangles ``(N, 5) [cx, cy, dx, dy, theta]``: ``dx`` along ``(cos t, sin t)``.
* Image boxes ``(N, 4) [x1, y1, x2, y2]`` for :func:`iou_2d` (KITTI: no +1 pixel).

Every ``*_pairs`` function works on aligned pairs ``(P, .) x (P, .) -> (P,)``; the plain
functions return the full ``(N, M)`` matrix.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "rect_intersection_pairs", "rect_intersection", "polygon_area",
    "bev_iou", "iou_3d", "bev_iou_pairs", "iou_3d_pairs",
    "camera_boxes_from_labels", "bev_iou_camera", "iou_3d_camera",
    "bev_iou_camera_pairs", "iou_3d_camera_pairs", "iou_2d", "iou_2d_pairs",
]


def polygon_area(V, n) -> np.ndarray:
    """Shoelace area of convex polygons V (P, K, 2) with n (P,) leading valid vertices -> (P,)."""
    P, K, _ = V.shape
    if K == 0:
        return np.zeros(P)
    idx = np.arange(K)
    nxt = np.where(idx[None, :] + 1 < n[:, None], idx[None, :] + 1, 0)  # (P, K)
    Vn = np.take_along_axis(V, nxt[..., None], axis=1)  # (P, K, 2)
    cross = V[..., 0] * Vn[..., 1] - V[..., 1] * Vn[..., 0]  # (P, K)
    cross = np.where(idx[None, :] < n[:, None], cross, 0.0)
    return 0.5 * np.abs(cross.sum(1))


def _clip(V, n, d):
    """Clip convex polygons V (P, K, 2), n (P,) valid vertices, by the half-planes d >= 0.

    d (P, K) is the signed distance of each vertex (>= 0 inside).  For every edge i -> i+1
    the vertex i is kept when inside, and the crossing point is inserted when the two ends
    lie on different sides.  Returns the compacted polygons (P, K', 2) and counts (P,).
    """
    P, K, _ = V.shape
    idx = np.arange(K)
    valid = idx[None, :] < n[:, None]  # (P, K)
    nxt = np.where(idx[None, :] + 1 < n[:, None], idx[None, :] + 1, 0)  # (P, K)
    Vn = np.take_along_axis(V, nxt[..., None], axis=1)  # (P, K, 2)
    dn = np.take_along_axis(d, nxt, axis=1)  # (P, K)
    inside, inside_n = d >= 0.0, dn >= 0.0
    keep = valid & inside
    cross = valid & (inside != inside_n)
    t = d / np.where(cross, d - dn, 1.0)  # in [0, 1] where cross (opposite signs)
    X = V + (Vn - V) * t[..., None]  # (P, K, 2) crossing points
    cand = np.stack([V, X], axis=2).reshape(P, 2 * K, 2)
    cmask = np.stack([keep, cross], axis=2).reshape(P, 2 * K)
    n_new = cmask.sum(1)
    K_new = int(n_new.max()) if P else 0
    out = np.zeros((P, max(K_new, 1), 2))
    if K_new:
        pos = np.cumsum(cmask, axis=1) - 1  # (P, 2K) target slot of each kept candidate
        rows, cols = np.nonzero(cmask)
        out[rows, pos[rows, cols]] = cand[rows, cols]
    return out, n_new


def rect_intersection_pairs(a, b) -> np.ndarray:
    """Intersection area of aligned pairs of rectangles a, b (P, 5) [cx, cy, dx, dy, theta] -> (P,)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    if a.shape != b.shape:
        raise ValueError(f"pairs need equal shapes, got {a.shape} and {b.shape}")
    P = len(a)
    out = np.zeros(P)
    if P == 0:
        return out
    # bounding circles: pairs farther apart than the half-diagonals cannot meet
    ra = 0.5 * np.hypot(a[:, 2], a[:, 3])
    rb = 0.5 * np.hypot(b[:, 2], b[:, 3])
    dc = a[:, :2] - b[:, :2]  # (P, 2)
    near = np.hypot(dc[:, 0], dc[:, 1]) < ra + rb
    near &= (a[:, 2] > 0) & (a[:, 3] > 0) & (b[:, 2] > 0) & (b[:, 3] > 0)
    sel = np.nonzero(near)[0]
    if len(sel) == 0:
        return out
    a, b, dc = a[sel], b[sel], dc[sel]
    # a's corners in b's frame: rotate by -theta_b about b's centre
    cb, sb = np.cos(b[:, 4]), np.sin(b[:, 4])
    phi = a[:, 4] - b[:, 4]
    cp, sp = np.cos(phi), np.sin(phi)
    ox = cb * dc[:, 0] + sb * dc[:, 1]  # (S,) a's centre in b's frame
    oy = -sb * dc[:, 0] + cb * dc[:, 1]
    ux = np.array([0.5, -0.5, -0.5, 0.5])  # counter-clockwise corners of the unit square
    uy = np.array([0.5, 0.5, -0.5, -0.5])
    lx = a[:, 2:3] * ux  # (S, 4) local corner offsets of a
    ly = a[:, 3:4] * uy
    V = np.stack([cp[:, None] * lx - sp[:, None] * ly + ox[:, None],
                  sp[:, None] * lx + cp[:, None] * ly + oy[:, None]], axis=-1)  # (S, 4, 2)
    n = np.full(len(sel), 4)
    hx, hy = b[:, 2:3] / 2.0, b[:, 3:4] / 2.0  # (S, 1)
    # b = {|x| <= hx, |y| <= hy}: four half-planes
    for axis, sign, half in ((0, 1.0, hx), (0, -1.0, hx), (1, 1.0, hy), (1, -1.0, hy)):
        d = half - sign * V[..., axis]  # (S, K) >= 0 inside
        V, n = _clip(V, n, d)
    area = polygon_area(V, n)
    out[sel] = np.minimum(area, np.minimum(a[:, 2] * a[:, 3], b[:, 2] * b[:, 3]))
    return out


def _pairs_index(n, m):
    ii, jj = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    return ii.ravel(), jj.ravel()


def rect_intersection(a, b) -> np.ndarray:
    """Intersection areas of all pairs of rectangles a (N, 5), b (M, 5) -> (N, M)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    ii, jj = _pairs_index(len(a), len(b))
    return rect_intersection_pairs(a[ii], b[jj]).reshape(len(a), len(b))


def _safe_ratio(num, den):
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


def _check(boxes, name):
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim == 1 and boxes.size == 7:
        boxes = boxes[None]
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"{name}: expected boxes of shape (N, 7), got {boxes.shape}")
    return boxes


# ---------------------------------------------------------------- LiDAR boxes
def _lidar_rect(boxes):  # (P, 7) -> (P, 5) [x, y, l, w, yaw]
    return boxes[:, [0, 1, 3, 4, 6]]


def bev_iou_pairs(a, b) -> np.ndarray:
    """BEV IoU of aligned pairs of LiDAR boxes (P, 7) -> (P,)."""
    a, b = _check(a, "a"), _check(b, "b")
    inter = rect_intersection_pairs(_lidar_rect(a), _lidar_rect(b))
    union = a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter
    return _safe_ratio(inter, union)


def iou_3d_pairs(a, b) -> np.ndarray:
    """3D IoU of aligned pairs of LiDAR boxes (P, 7) -> (P,): BEV area x height overlap."""
    a, b = _check(a, "a"), _check(b, "b")
    inter = rect_intersection_pairs(_lidar_rect(a), _lidar_rect(b))
    top = np.minimum(a[:, 2] + a[:, 5] / 2.0, b[:, 2] + b[:, 5] / 2.0)
    bottom = np.maximum(a[:, 2] - a[:, 5] / 2.0, b[:, 2] - b[:, 5] / 2.0)
    inter3 = inter * np.clip(top - bottom, 0.0, None)
    union = np.prod(a[:, 3:6], 1) + np.prod(b[:, 3:6], 1) - inter3
    return _safe_ratio(inter3, union)


def _matrix(fn, a, b):
    a, b = _check(a, "a"), _check(b, "b")
    ii, jj = _pairs_index(len(a), len(b))
    return fn(a[ii], b[jj]).reshape(len(a), len(b))


def bev_iou(a, b) -> np.ndarray:
    """BEV IoU of every LiDAR box in a (N, 7) with every box in b (M, 7) -> (N, M) float64."""
    return _matrix(bev_iou_pairs, a, b)


def iou_3d(a, b) -> np.ndarray:
    """3D IoU of every LiDAR box in a (N, 7) with every box in b (M, 7) -> (N, M) float64."""
    return _matrix(iou_3d_pairs, a, b)


# ---------------------------------------------------------------- camera-frame KITTI boxes
def camera_boxes_from_labels(labels) -> np.ndarray:
    """:class:`~t2s.data.kitti.Labels` -> (N, 7) ``[x, y, z, l, h, w, ry]`` camera boxes."""
    d = np.asarray(labels.dims_hwl, dtype=np.float64).reshape(-1, 3)
    return np.concatenate([np.asarray(labels.loc, dtype=np.float64).reshape(-1, 3),
                           d[:, [2, 0, 1]], np.asarray(labels.rot, dtype=np.float64)[:, None]], 1)


def _camera_rect(boxes):  # (P, 7) [x y z l h w ry] -> (P, 5) in the (x, z) plane
    return np.stack([boxes[:, 0], boxes[:, 2], boxes[:, 3], boxes[:, 5], -boxes[:, 6]], axis=1)


def bev_iou_camera_pairs(a, b) -> np.ndarray:
    """BEV (camera x-z plane) IoU of aligned pairs of camera boxes (P, 7) -> (P,)."""
    a, b = _check(a, "a"), _check(b, "b")
    inter = rect_intersection_pairs(_camera_rect(a), _camera_rect(b))
    union = a[:, 3] * a[:, 5] + b[:, 3] * b[:, 5] - inter
    return _safe_ratio(inter, union)


def iou_3d_camera_pairs(a, b) -> np.ndarray:
    """3D IoU of aligned pairs of camera boxes (P, 7); height ``[y - h, y]`` (y down) -> (P,)."""
    a, b = _check(a, "a"), _check(b, "b")
    inter = rect_intersection_pairs(_camera_rect(a), _camera_rect(b))
    low = np.minimum(a[:, 1], b[:, 1])  # bottoms (largest y)
    high = np.maximum(a[:, 1] - a[:, 4], b[:, 1] - b[:, 4])  # tops
    inter3 = inter * np.clip(low - high, 0.0, None)
    union = np.prod(a[:, 3:6], 1) + np.prod(b[:, 3:6], 1) - inter3
    return _safe_ratio(inter3, union)


def bev_iou_camera(a, b) -> np.ndarray:
    """BEV IoU of camera boxes a (N, 7) x b (M, 7) -> (N, M)."""
    return _matrix(bev_iou_camera_pairs, a, b)


def iou_3d_camera(a, b) -> np.ndarray:
    """3D IoU of camera boxes a (N, 7) x b (M, 7) -> (N, M)."""
    return _matrix(iou_3d_camera_pairs, a, b)


# ---------------------------------------------------------------- image boxes
def iou_2d_pairs(a, b) -> np.ndarray:
    """IoU of aligned pairs of image boxes (P, 4) [x1 y1 x2 y2] (KITTI: no +1) -> (P,)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    iw = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    ih = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    union = ((a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
             - inter)
    return np.where(inter > 0, inter / np.where(inter > 0, union, 1.0), 0.0)


def iou_2d(a, b) -> np.ndarray:
    """IoU of image boxes a (N, 4) x b (M, 4) -> (N, M)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    ii, jj = _pairs_index(len(a), len(b))
    return iou_2d_pairs(a[ii], b[jj]).reshape(len(a), len(b))
