"""Exact rotated IoU (t2s.eval.iou) against hand values and invariants."""
import numpy as np
import pytest

from t2s.eval.iou import (bev_iou, bev_iou_camera, iou_2d, iou_3d, iou_3d_camera,
                          rect_intersection_pairs)
from t2s.geometry import lidar_boxes_to_camera_labels


def box(x=0.0, y=0.0, z=0.0, l=4.0, w=2.0, h=1.5, yaw=0.0):
    return np.array([[x, y, z, l, w, h, yaw]], dtype=np.float64)


@pytest.mark.parametrize("yaw", np.linspace(-np.pi, np.pi, 17))
def test_identical_boxes_give_one_at_every_angle(yaw):
    # the official float32 corner-collecting IoU fails exactly here
    b = box(x=12.3, y=-4.1, z=0.7, yaw=yaw)
    assert bev_iou(b, b)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert iou_3d(b, b)[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_touching_boxes_give_zero():
    a = box(yaw=0.3)
    d = np.array([np.cos(0.3), np.sin(0.3)]) * 4.0  # shift by l along the heading: shared edge
    b = box(x=d[0], y=d[1], yaw=0.3)
    assert bev_iou(a, b)[0, 0] == pytest.approx(0.0, abs=1e-12)
    corner = box(x=4.0, y=2.0)  # axis-aligned, touching at one corner
    assert bev_iou(box(), corner)[0, 0] == 0.0
    stacked = box(z=1.5)  # on top of the other: BEV overlap 1, 3D overlap 0
    assert bev_iou(box(), stacked)[0, 0] == pytest.approx(1.0)
    assert iou_3d(box(), stacked)[0, 0] == 0.0


def test_nested_and_disjoint():
    outer, inner = box(l=4, w=2, h=2), box(x=0.5, l=2, w=1, h=1, yaw=0.2)
    # inner fits inside (its corners reach at most ~1.6 m along x, 0.7 m along y)
    assert bev_iou(outer, inner)[0, 0] == pytest.approx(2.0 / 8.0, abs=1e-12)
    assert iou_3d(outer, inner)[0, 0] == pytest.approx(2.0 / 16.0, abs=1e-12)
    assert bev_iou(outer, box(x=10.0))[0, 0] == 0.0


def test_rotated_square_hand_value():
    # a 2 x 2 square and the same square turned by 45 degrees: octagon of area 8 (sqrt2 - 1)
    s, r = box(l=2, w=2, h=1), box(l=2, w=2, h=1, yaw=np.pi / 4)
    assert bev_iou(s, r)[0, 0] == pytest.approx(1.0 / np.sqrt(2.0), abs=1e-12)
    inter = rect_intersection_pairs([[0, 0, 2, 2, 0.0]], [[0, 0, 2, 2, np.pi / 4]])
    assert inter[0] == pytest.approx(8 * (np.sqrt(2) - 1), abs=1e-12)


def test_half_height_and_half_length_shifts():
    a = box(h=2.0)
    assert iou_3d(a, box(z=1.0, h=2.0))[0, 0] == pytest.approx(1.0 / 3.0, abs=1e-12)
    assert bev_iou(a, box(x=2.0))[0, 0] == pytest.approx(1.0 / 3.0, abs=1e-12)


def test_matrix_shape_symmetry_and_rigid_invariance():
    rng = np.random.default_rng(3)
    A = np.c_[rng.uniform(-2, 2, (20, 3)), rng.uniform(0.5, 4, (20, 3)), rng.uniform(-4, 4, 20)]
    B = np.c_[rng.uniform(-2, 2, (15, 3)), rng.uniform(0.5, 4, (15, 3)), rng.uniform(-4, 4, 15)]
    M = iou_3d(A, B)
    assert M.shape == (20, 15) and M.dtype == np.float64
    assert (M >= 0).all() and (M <= 1).all() and (M > 0).any()
    np.testing.assert_allclose(M, iou_3d(B, A).T, atol=1e-12)
    th, t = 0.7, np.array([5.0, -3.0, 1.0])
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])

    def move(X):
        Y = X.copy()
        Y[:, :2] = X[:, :2] @ R.T + t[:2]
        Y[:, 2] += t[2]
        Y[:, 6] += th
        return Y
    np.testing.assert_allclose(iou_3d(move(A), move(B)), M, atol=1e-10)
    assert bev_iou(np.zeros((0, 7)), B).shape == (0, 15)


def test_area_against_a_fine_grid():
    rng = np.random.default_rng(5)
    g = (np.arange(1200) + 0.5) / 1200 * 12 - 6  # 1 cm cells over [-6, 6]^2
    X, Y = np.meshgrid(g, g)
    for _ in range(4):
        a = np.r_[rng.uniform(-1, 1, 2), 0, rng.uniform(1, 4, 2), 1, rng.uniform(-3, 3)]
        b = np.r_[rng.uniform(-1, 1, 2), 0, rng.uniform(1, 4, 2), 1, rng.uniform(-3, 3)]

        def inside(bx):
            dx, dy = X - bx[0], Y - bx[1]
            c, s = np.cos(bx[6]), np.sin(bx[6])
            return (np.abs(dx * c + dy * s) <= bx[3] / 2) & (np.abs(-dx * s + dy * c) <= bx[4] / 2)
        ia, ib = inside(a), inside(b)
        grid = (ia & ib).sum() / (ia | ib).sum()
        assert bev_iou(a, b)[0, 0] == pytest.approx(grid, abs=3e-3)


def test_camera_frame_matches_lidar_frame():
    # camera = axis permutation of LiDAR: the camera-frame IoU must equal the LiDAR one
    Tr = np.array([[0, -1, 0, 0.1], [0, 0, -1, 0.2], [1, 0, 0, -0.3], [0, 0, 0, 1.0]])
    rng = np.random.default_rng(7)
    A = np.c_[rng.uniform(5, 8, (12, 2)), rng.uniform(-1, 1, 12), rng.uniform(0.5, 4, (12, 3)),
              rng.uniform(-4, 4, 12)]

    def cam(X):
        loc, hwl, rot = lidar_boxes_to_camera_labels(X, Tr)
        return np.c_[loc, hwl[:, [2, 0, 1]], rot]  # [x y z l h w ry]
    np.testing.assert_allclose(iou_3d_camera(cam(A), cam(A[::-1])), iou_3d(A, A[::-1]), atol=1e-10)
    np.testing.assert_allclose(bev_iou_camera(cam(A), cam(A[::-1])), bev_iou(A, A[::-1]), atol=1e-10)


def test_iou_2d_hand_values():
    a = np.array([[0, 0, 10, 10.0]])
    b = np.array([[5, 0, 15, 10.0], [10, 0, 20, 10.0], [2, 2, 4, 4.0]])
    np.testing.assert_allclose(iou_2d(a, b), [[50 / 150, 0.0, 4 / 100]])


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        bev_iou(np.zeros((3, 6)), np.zeros((2, 7)))
