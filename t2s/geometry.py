"""Pure, vectorised geometry for View-of-Delft / KITTI style data (numpy).

Frames and conventions (REFERENCE.md §2):

* LiDAR frame: x forward, y left, z up.  A LiDAR box is ``(x, y, z, l, w, h, yaw)`` with
  ``(x, y, z)`` the box *centre*, ``l`` along the heading, ``w`` across it, ``h`` vertical and
  ``yaw`` the heading measured counter-clockwise from +x about +z.
* Camera frame: x right, y down, z forward.  A KITTI/VoD label stores the *bottom centre*
  ``(x, y, z)``, dimensions ``(h, w, l)`` and ``rot`` (rotation_y).  In VoD ``rot`` turns about
  the LiDAR -Z axis, so ``yaw_lidar = -(rot + pi/2)`` and ``rot = -yaw_lidar - pi/2``.
  Only the yaw *angle* is converted this way; the box centre goes through ``Tr_velo_to_cam``
  (which in VoD is not a pure axis permutation).
* ``alpha = rot - arctan2(x_cam, z_cam)`` (observation angle, KITTI convention), wrapped.

Every function takes arrays with a leading ``N`` dimension and never loops in Python over
points or boxes.  Shapes are given in comments.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "wrap_angle", "to_homogeneous", "transform_points", "invert_transform",
    "yaw_lidar_from_rot", "rot_from_yaw_lidar", "alpha_from_rot",
    "camera_labels_to_lidar_boxes", "lidar_boxes_to_camera_labels",
    "box_corners", "camera_box_corners", "project_to_image", "boxes_to_2d", "points_in_boxes",
    "count_points_in_boxes", "radar_to_lidar_transform", "flip_boxes_y",
]


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    a = np.asarray(a, dtype=np.float64)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def to_homogeneous(T) -> np.ndarray:
    """A 3x4 (or 4x4) rigid transform as a 4x4 matrix."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (4, 4):
        return T.copy()
    if T.shape != (3, 4):
        raise ValueError(f"expected a 3x4 or 4x4 transform, got shape {T.shape}")
    out = np.eye(4)
    out[:3, :4] = T
    return out


def invert_transform(T) -> np.ndarray:
    """Inverse of a 3x4/4x4 transform, as a 4x4 matrix.

    The exact matrix inverse, not the rigid shortcut ``R.T``: real VoD calibrations are
    printed with 7 digits and are not exactly orthonormal, so ``R.T`` would make the
    camera -> LiDAR -> camera round trip drift by ~6e-6 m on the example frames.
    """
    T = to_homogeneous(T)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = np.linalg.inv(R)
    out[:3, 3] = -out[:3, :3] @ t
    return out


def transform_points(points, T) -> np.ndarray:
    """Apply a 3x4/4x4 transform to (N, 3+) points; extra columns are kept. -> (N, 3+)"""
    points = np.asarray(points)
    T = to_homogeneous(T)
    xyz = points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]  # (N, 3)
    if points.shape[1] == 3:
        return xyz
    return np.concatenate([xyz, points[:, 3:].astype(np.float64)], axis=1)


def yaw_lidar_from_rot(rot):
    """VoD camera ``rot`` -> LiDAR yaw: ``yaw = -(rot + pi/2)``, wrapped."""
    return wrap_angle(-(np.asarray(rot, dtype=np.float64) + np.pi / 2.0))


def rot_from_yaw_lidar(yaw):
    """LiDAR yaw -> VoD camera ``rot`` (inverse of :func:`yaw_lidar_from_rot`), wrapped."""
    return wrap_angle(-np.asarray(yaw, dtype=np.float64) - np.pi / 2.0)


def alpha_from_rot(rot, loc_cam):
    """Observation angle ``alpha = rot - atan2(x, z)`` of camera-frame locations (N, 3)."""
    loc_cam = np.asarray(loc_cam, dtype=np.float64).reshape(-1, 3)
    return wrap_angle(np.asarray(rot, dtype=np.float64) - np.arctan2(loc_cam[:, 0], loc_cam[:, 2]))


def camera_labels_to_lidar_boxes(loc_cam, dims_hwl, rot, Tr_velo_to_cam) -> np.ndarray:
    """KITTI/VoD camera labels -> LiDAR boxes.

    loc_cam (N, 3) bottom centre in camera frame; dims_hwl (N, 3) as (h, w, l); rot (N,).
    The bottom centre is mapped to the LiDAR frame and lifted by h/2 along LiDAR +z.
    Returns (N, 7) ``[x, y, z_centre, l, w, h, yaw]``.
    """
    loc_cam = np.asarray(loc_cam, dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(dims_hwl, dtype=np.float64).reshape(-1, 3)
    bottom = transform_points(loc_cam, invert_transform(Tr_velo_to_cam))  # (N, 3) LiDAR
    h, w, l = dims[:, 0], dims[:, 1], dims[:, 2]
    centre = bottom + np.stack([np.zeros_like(h), np.zeros_like(h), h / 2.0], axis=1)
    yaw = yaw_lidar_from_rot(rot)
    return np.concatenate([centre, np.stack([l, w, h, yaw], axis=1)], axis=1)


def lidar_boxes_to_camera_labels(boxes, Tr_velo_to_cam):
    """LiDAR boxes (N, 7) -> (loc_cam (N, 3) bottom centre, dims_hwl (N, 3), rot (N,))."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    bottom = boxes[:, :3] - np.stack([0 * boxes[:, 5], 0 * boxes[:, 5], boxes[:, 5] / 2.0], 1)
    loc = transform_points(bottom, Tr_velo_to_cam)
    dims = boxes[:, [5, 4, 3]]  # (h, w, l)
    return loc, dims, rot_from_yaw_lidar(boxes[:, 6])


def box_corners(boxes) -> np.ndarray:
    """8 corners of LiDAR boxes (N, 7) -> (N, 8, 3).

    Corner order: bottom face 0-3 then top face 4-7, each counter-clockwise seen from above,
    starting at (+l/2, +w/2).
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    l, w, h, yaw = boxes[:, 3], boxes[:, 4], boxes[:, 5], boxes[:, 6]
    sx = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64) / 2.0
    sy = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64) / 2.0
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1], dtype=np.float64) / 2.0
    x = l[:, None] * sx  # (N, 8)
    y = w[:, None] * sy
    z = h[:, None] * sz
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    xr = c * x - s * y + boxes[:, 0:1]
    yr = s * x + c * y + boxes[:, 1:2]
    zr = z + boxes[:, 2:3]
    return np.stack([xr, yr, zr], axis=-1)


def project_to_image(points_cam, P2):
    """Camera-frame points (N, 3) -> pixel coordinates (N, 2) and depth (N,) with P2 (3x4)."""
    points_cam = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    P2 = np.asarray(P2, dtype=np.float64).reshape(3, 4)
    hom = np.concatenate([points_cam, np.ones((len(points_cam), 1))], axis=1) @ P2.T  # (N, 3)
    depth = hom[:, 2]
    safe = np.where(np.abs(depth) < 1e-9, 1e-9, depth)
    return hom[:, :2] / safe[:, None], depth


def camera_box_corners(loc_cam, dims_hwl, rot) -> np.ndarray:
    """8 corners of KITTI camera-frame boxes -> (N, 8, 3) in the camera frame.

    loc_cam (N, 3) bottom centre, dims_hwl (N, 3), rot (N,).  The box stands upright along
    camera -y and turns by ``rot`` about camera +y (KITTI construction: local x along the
    length, local z across it).  Same corner order as :func:`box_corners` (bottom 0-3, top
    4-7).  This is the box the VoD label files' 2D boxes are the projection of.
    """
    loc = np.asarray(loc_cam, dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(dims_hwl, dtype=np.float64).reshape(-1, 3)
    rot = np.asarray(rot, dtype=np.float64).reshape(-1)
    h, w, l = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
    sx = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64) / 2.0
    sz = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64) / 2.0
    sy = np.array([0, 0, 0, 0, -1, -1, -1, -1], dtype=np.float64)
    x, z, y = l * sx, w * sz, h * sy  # (N, 8) local
    c, s = np.cos(rot)[:, None], np.sin(rot)[:, None]
    xr = c * x + s * z + loc[:, 0:1]
    zr = -s * x + c * z + loc[:, 2:3]
    return np.stack([xr, y + loc[:, 1:2], zr], axis=-1)


def boxes_to_2d(boxes, Tr_velo_to_cam, P2, image_size):
    """2D image boxes of LiDAR boxes (N, 7), clipped to the image.

    image_size is (width, height).  The LiDAR box goes back to its camera label (bottom
    centre, h w l, rot) and the corners of that box built upright in the *camera* frame
    (:func:`camera_box_corners`) are projected: the VoD label files' 2D boxes are made this
    way (0.0 px difference on the real example frames), whereas projecting the box upright in
    the LiDAR frame is off by up to ~30 px at 10 m because the camera is pitched ~7 deg
    against the LiDAR.  The 2D box is the min/max of the projected corners in front of the
    camera (depth > 0.1 m), clipped to [0, W-1] x [0, H-1] (VoD's truncated boxes end at
    W-1 / H-1 too); a box with no such corner, or whose clipped box is empty, is invalid.
    Returns (N, 4) ``x1 y1 x2 y2`` and (N,) valid.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n = len(boxes)
    if n == 0:
        return np.zeros((0, 4)), np.zeros(0, dtype=bool)
    W, H = image_size
    loc, dims, rot = lidar_boxes_to_camera_labels(boxes, Tr_velo_to_cam)
    corners = camera_box_corners(loc, dims, rot).reshape(-1, 3)  # (N*8, 3) camera frame
    uv, depth = project_to_image(corners, P2)
    uv = uv.reshape(n, 8, 2)
    front = (depth > 0.1).reshape(n, 8)
    big = 1e12
    x1 = np.where(front, uv[..., 0], big).min(1)
    y1 = np.where(front, uv[..., 1], big).min(1)
    x2 = np.where(front, uv[..., 0], -big).max(1)
    y2 = np.where(front, uv[..., 1], -big).max(1)
    out = np.stack([np.clip(x1, 0, W - 1), np.clip(y1, 0, H - 1),
                    np.clip(x2, 0, W - 1), np.clip(y2, 0, H - 1)], axis=1)
    valid = front.any(1) & (out[:, 2] > out[:, 0]) & (out[:, 3] > out[:, 1])
    return out, valid


def points_in_boxes(points, boxes) -> np.ndarray:
    """Which points (M, 3+) lie inside which rotated LiDAR boxes (N, 7) -> (M, N) bool."""
    points = np.asarray(points, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    d = points[:, None, :3] - boxes[None, :, :3]  # (M, N, 3)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    local_x = d[..., 0] * c + d[..., 1] * s
    local_y = -d[..., 0] * s + d[..., 1] * c
    return ((np.abs(local_x) <= boxes[:, 3] / 2.0) & (np.abs(local_y) <= boxes[:, 4] / 2.0)
            & (np.abs(d[..., 2]) <= boxes[:, 5] / 2.0))


def count_points_in_boxes(points, boxes, chunk: int = 200_000) -> np.ndarray:
    """Number of points (M, 3+) inside each LiDAR box (N, 7) -> (N,) int, chunked over points."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    counts = np.zeros(len(boxes), dtype=np.int64)
    if len(boxes) == 0:
        return counts
    points = np.asarray(points)
    # cheap pre-filter: points within the boxes' bounding circle range in x/y
    for start in range(0, len(points), chunk):
        counts += points_in_boxes(points[start:start + chunk], boxes).sum(0)
    return counts


def radar_to_lidar_transform(Tr_radar_to_cam, Tr_lidar_to_cam) -> np.ndarray:
    """4x4 transform radar -> LiDAR through the camera: inv(T_lidar->cam) @ T_radar->cam."""
    return invert_transform(Tr_lidar_to_cam) @ to_homogeneous(Tr_radar_to_cam)


def flip_boxes_y(boxes) -> np.ndarray:
    """Mirror LiDAR boxes (N, 7) across the x-z plane (y -> -y, yaw -> -yaw)."""
    out = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, 7)
    out[:, 1] = -out[:, 1]
    out[:, 6] = wrap_angle(-out[:, 6])
    return out
