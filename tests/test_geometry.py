"""Geometry checked against hand computations (REFERENCE.md §2 conventions)."""
from __future__ import annotations

import numpy as np
import pytest

from t2s import geometry as g

PI = np.pi
# LiDAR (x fwd, y left, z up) -> camera (x right, y down, z fwd): x_c = -y_l, y_c = -z_l, z_c = x_l
PERM = np.array([[0., -1., 0., 0.], [0., 0., -1., 0.], [1., 0., 0., 0.]])


def random_rigid(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return np.concatenate([R, rng.normal(size=(3, 1))], axis=1)


def test_wrap_angle_hand_values():
    a = np.array([0.0, 1.5 * PI, -1.5 * PI, PI, -PI, 5 * PI + 0.1, 2 * PI])
    np.testing.assert_allclose(g.wrap_angle(a), [0.0, -0.5 * PI, 0.5 * PI, -PI, -PI, -PI + 0.1, 0.0],
                               atol=1e-12)


def test_yaw_rot_conversion_hand_values():
    # rot = 0: heading along camera +x (right) = LiDAR -y -> yaw = -pi/2
    rot = np.array([0.0, -PI / 2, PI / 2, -3.6391201501911303])
    yaw = g.yaw_lidar_from_rot(rot)
    np.testing.assert_allclose(yaw[:3], [-PI / 2, 0.0, -PI], atol=1e-12)
    # a real VoD value outside [-pi, pi]: -(-3.639 + pi/2) = 2.0683
    np.testing.assert_allclose(yaw[3], 3.6391201501911303 - PI / 2, atol=1e-12)
    back = g.rot_from_yaw_lidar(yaw)
    np.testing.assert_allclose(g.wrap_angle(back - rot), 0.0, atol=1e-12)


def test_alpha_from_rot_hand_values():
    loc = np.array([[5.0, 1.0, 5.0], [0.0, 1.0, 10.0], [-3.0, 0.0, 3.0]])
    rot = np.array([0.0, 0.3, PI])
    # alpha = rot - atan2(x, z): -pi/4, 0.3, pi + pi/4 -> wrapped -3pi/4
    np.testing.assert_allclose(g.alpha_from_rot(rot, loc), [-PI / 4, 0.3, -0.75 * PI], atol=1e-12)


def test_box_corners_rotated_hand_values():
    box = np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 6.0, PI / 2]])
    c = g.box_corners(box)[0]  # (8, 3)
    # corner 0 is local (+l/2, +w/2, -h/2) = (2, 1, -3); yaw 90 deg maps (x, y) -> (-y, x)
    np.testing.assert_allclose(c[0], [1 - 1, 2 + 2, 0.0], atol=1e-12)
    np.testing.assert_allclose(c[6], [1 + 1, 2 - 2, 6.0], atol=1e-12)  # local (-2, -1, +3)
    np.testing.assert_allclose(c.mean(0), [1, 2, 3], atol=1e-12)
    # edges: |c0 - c1| = l, |c1 - c2| = w, |c0 - c4| = h
    assert np.isclose(np.linalg.norm(c[0] - c[1]), 4.0)
    assert np.isclose(np.linalg.norm(c[1] - c[2]), 2.0)
    assert np.isclose(np.linalg.norm(c[0] - c[4]), 6.0)


def test_points_in_rotated_box():
    box = np.array([[0.0, 0.0, 0.0, 4.0, 1.0, 2.0, PI / 4]])  # long axis along the diagonal y = x
    pts = np.array([[1.0, 1.0, 0.0],     # local x = 1.41 < 2, local y = 0      -> in
                    [1.0, -1.0, 0.0],    # local y = -1.41 > 0.5               -> out
                    [1.9, 0.0, 0.0],     # inside the unrotated box, local y = -1.34 -> out
                    [1.0, 1.0, 1.1],     # above the top (h/2 = 1)             -> out
                    [-1.3, -1.3, -0.9]])  # local x = -1.84                     -> in
    np.testing.assert_array_equal(g.points_in_boxes(pts, box)[:, 0], [True, False, False, False, True])
    unrotated = box.copy()
    unrotated[0, 6] = 0.0
    assert g.points_in_boxes(pts[2:3], unrotated)[0, 0]


def test_count_points_chunked_equals_unchunked():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-5, 5, size=(5000, 4))
    boxes = np.array([[0, 0, 0, 3, 2, 2, 0.4], [2, -1, 0.5, 1, 1, 1, -2.0], [9, 9, 9, 1, 1, 1, 0]])
    full = g.points_in_boxes(pts, boxes).sum(0)
    np.testing.assert_array_equal(g.count_points_in_boxes(pts, boxes, chunk=777), full)
    assert full[2] == 0 and full[0] > 0


def test_camera_label_to_lidar_box_with_axis_permutation():
    # camera bottom centre (1, 2, 10) -> LiDAR (10, -1, -2); centre lifted by h/2 = 0.75
    box = g.camera_labels_to_lidar_boxes([[1.0, 2.0, 10.0]], [[1.5, 0.8, 4.0]], [0.0], PERM)
    np.testing.assert_allclose(box[0], [10.0, -1.0, -2.0 + 0.75, 4.0, 0.8, 1.5, -PI / 2], atol=1e-12)


def test_camera_lidar_round_trip_random_transform():
    rng = np.random.default_rng(1)
    Tr = random_rigid(rng)
    loc = rng.uniform(-10, 10, size=(20, 3))
    dims = rng.uniform(0.5, 5, size=(20, 3))
    rot = rng.uniform(-4, 4, size=20)
    boxes = g.camera_labels_to_lidar_boxes(loc, dims, rot, Tr)
    loc2, dims2, rot2 = g.lidar_boxes_to_camera_labels(boxes, Tr)
    np.testing.assert_allclose(loc2, loc, atol=1e-9)
    np.testing.assert_allclose(dims2, dims, atol=1e-12)
    np.testing.assert_allclose(g.wrap_angle(rot2 - rot), 0.0, atol=1e-12)


def test_camera_box_corners_match_lidar_corners_when_axes_agree():
    # with the pure axis permutation the camera-upright and LiDAR-upright boxes coincide
    loc, dims, rot = np.array([[1.0, 2.0, 10.0]]), np.array([[1.5, 0.8, 4.0]]), np.array([0.7])
    cam = g.camera_box_corners(loc, dims, rot)[0]
    lidar = g.box_corners(g.camera_labels_to_lidar_boxes(loc, dims, rot, PERM))[0]
    np.testing.assert_allclose(g.transform_points(lidar, PERM), cam, atol=1e-12)
    assert np.allclose(cam[:4, 1], 2.0) and np.allclose(cam[4:, 1], 0.5)  # bottom y, top y - h


def test_boxes_to_2d_hand_projection_and_clipping():
    P2 = np.array([[100.0, 0, 50, 0], [0, 100.0, 40, 0], [0, 0, 1, 0]])
    # a 2 m cube centred 10 m ahead on the optical axis: faces at depth 9 and 11
    cube = np.array([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    box2d, valid = g.boxes_to_2d(cube, PERM, P2, (100, 80))
    np.testing.assert_allclose(box2d[0], [50 - 100 / 9, 40 - 100 / 9, 50 + 100 / 9, 40 + 100 / 9])
    assert valid[0]
    # moved 4 m to the right (LiDAR -y): u from 50 + 300/11 to 50 + 500/9, clipped to W - 1
    right = cube.copy()
    right[0, 1] = -4.0
    box2d, valid = g.boxes_to_2d(right, PERM, P2, (100, 80))
    np.testing.assert_allclose(box2d[0, [0, 2]], [50 + 300 / 11, 99.0])
    assert valid[0]
    behind = cube.copy()
    behind[0, 0] = -10.0
    assert not g.boxes_to_2d(behind, PERM, P2, (100, 80))[1][0]


def test_radar_to_lidar_transform_hand_values():
    # radar 2.5 m ahead of and 1 m below the LiDAR, same axes
    T_lidar_cam = np.concatenate([PERM[:, :3], [[0.1], [0.2], [0.3]]], axis=1)
    offset = np.array([2.5, 0.0, -1.0])
    T_radar_cam = T_lidar_cam.copy()
    T_radar_cam[:, 3] = PERM[:, :3] @ offset + T_lidar_cam[:, 3]
    T = g.radar_to_lidar_transform(T_radar_cam, T_lidar_cam)
    pts = g.transform_points(np.array([[10.0, 1.0, 0.5, 7.0]]), T)
    np.testing.assert_allclose(pts[0], [12.5, 1.0, -0.5, 7.0], atol=1e-12)  # extra column kept


def test_flip_boxes_y_mirrors_boxes_and_membership():
    boxes = np.array([[5.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3], [8.0, -3.0, 0.0, 1.0, 0.6, 1.7, 3.0]])
    flipped = g.flip_boxes_y(boxes)
    np.testing.assert_allclose(flipped[0], [5.0, -2.0, 0.0, 4.0, 2.0, 1.5, -0.3])
    np.testing.assert_allclose(flipped[1, 6], -3.0)
    rng = np.random.default_rng(2)
    pts = rng.uniform([2, -6, -1], [10, 6, 1], size=(3000, 3))
    mirrored = pts * [1, -1, 1]
    np.testing.assert_array_equal(g.points_in_boxes(pts, boxes), g.points_in_boxes(mirrored, flipped))
    np.testing.assert_allclose(g.flip_boxes_y(flipped), boxes, atol=1e-12)


def test_to_homogeneous_rejects_bad_shape():
    with pytest.raises(ValueError, match="3x4 or 4x4"):
        g.to_homogeneous(np.eye(3))


def test_invert_transform_is_exact_for_non_orthonormal_calibs():
    # a calib rotation rounded to 4 digits is not orthonormal: R.T is not its inverse
    rng = np.random.default_rng(3)
    T = np.round(random_rigid(rng), 4)
    T[:, 3] = [0.151, -0.461, -0.915]
    inv = g.invert_transform(T)
    np.testing.assert_allclose(inv @ g.to_homogeneous(T), np.eye(4), atol=1e-12)
    pts = rng.uniform(-30, 30, size=(100, 3))
    np.testing.assert_allclose(g.transform_points(g.transform_points(pts, T), inv), pts, atol=1e-10)
