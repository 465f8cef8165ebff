"""Differentiable rotated IoU / GIoU (t2s.models.iou3d) and the box code (t2s.models.box_coder).

The torch IoU is checked against the exact float64 polygon clipper of t2s.eval.iou on a few
thousand pairs that include the degenerate cases (identical, touching, collinear, nested,
disjoint, rotated by pi), and its gradients are checked to be finite in all of them.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from t2s.eval.iou import bev_iou_pairs, iou_3d_pairs
from t2s.models.box_coder import decode_boxes, encode_boxes
from t2s.models.iou3d import bev_iou, giou3d, iou3d, iou_giou3d, _enclosing_area

torch.set_num_threads(1)


def _rand_boxes(rng, n, spread=4.0):
    b = np.empty((n, 7))
    b[:, 0:2] = rng.uniform(-spread, spread, (n, 2))
    b[:, 2] = rng.uniform(-1, 1, n)
    b[:, 3:6] = rng.uniform(0.3, 5.0, (n, 3))
    b[:, 6] = rng.uniform(-2 * math.pi, 2 * math.pi, n)
    return b


def _hard_pairs(seed=0):
    """~2,600 pairs (a, b) and the case name of each: generic plus every degenerate case."""
    rng = np.random.default_rng(seed)
    A, B, kind = [], [], []

    def add(a, b, name):
        A.append(a), B.append(b), kind.extend([name] * len(a))

    # generic overlapping / near pairs
    a = _rand_boxes(rng, 1000)
    b = _rand_boxes(rng, 1000)
    b[:, :2] = a[:, :2] + rng.normal(0, 1.5, (1000, 2))
    add(a, b, "generic")
    # identical boxes (the official code's failure case), at any angle
    a = _rand_boxes(rng, 300)
    add(a, a.copy(), "identical")
    # the same box turned by pi (and by 2 pi): same box
    b = a.copy()
    b[:, 6] += rng.choice([math.pi, -math.pi, 2 * math.pi], 300)
    add(a, b, "rot_pi")
    # touching along an edge: shifted by exactly l along the heading or w across it
    a = _rand_boxes(rng, 300)
    b = a.copy()
    c, s = np.cos(a[:, 6]), np.sin(a[:, 6])
    half = rng.random(300) < 0.5
    step = np.where(half, a[:, 3], a[:, 4])
    dirx = np.where(half, c, -s)
    diry = np.where(half, s, c)
    b[:, 0] += step * dirx
    b[:, 1] += step * diry
    b[:, 6] += rng.choice([0.0, math.pi / 2 * 0, math.pi], 300)
    add(a, b, "touching")
    # collinear edges: same yaw, shifted across the heading by less than w (partial overlap
    # with two shared edge lines), also axis-aligned
    a = _rand_boxes(rng, 300)
    a[:150, 6] = rng.choice([0.0, math.pi / 2, -math.pi / 2, math.pi], 150)
    b = a.copy()
    c, s = np.cos(a[:, 6]), np.sin(a[:, 6])
    t = rng.uniform(-1, 1, 300) * a[:, 4]
    b[:, 0] += -s * t
    b[:, 1] += c * t
    add(a, b, "collinear")
    # nested: a smaller box fully inside (any yaw: its circumcircle inside the inner circle)
    a = _rand_boxes(rng, 300)
    b = a.copy()
    r_in = 0.5 * np.minimum(a[:, 3], a[:, 4])
    scale = rng.uniform(0.2, 0.95, 300) * r_in
    ang = rng.uniform(0, 2 * math.pi, 300)
    b[:, 3] = 2 * scale * np.cos(ang % (math.pi / 2)) * 0.99
    b[:, 4] = 2 * scale * np.sin(ang % (math.pi / 2)) * 0.99 + 1e-3
    b[:, 6] = rng.uniform(-math.pi, math.pi, 300)
    b[:, 5] = a[:, 5] * rng.uniform(0.2, 1.0, 300)
    b[:, 2] = a[:, 2] + (a[:, 5] - b[:, 5]) * rng.uniform(-0.5, 0.5, 300)
    add(a, b, "nested")
    # disjoint in BEV, and disjoint in height only
    a = _rand_boxes(rng, 200)
    b = _rand_boxes(rng, 200)
    b[:, 0] = a[:, 0] + 12.0
    add(a, b, "disjoint")
    b = a.copy()
    b[:, 2] = a[:, 2] + a[:, 5] + rng.uniform(0, 1, 200)  # above: shares at most a face
    add(a, b, "height_disjoint")
    a, b = np.concatenate(A), np.concatenate(B)
    return a, b, np.array(kind)


def test_matches_exact_float64_iou_on_hard_pairs():
    a, b, kind = _hard_pairs()
    assert len(a) >= 2000
    ref3 = iou_3d_pairs(a, b)
    refb = bev_iou_pairs(a, b)
    ta = torch.tensor(a, dtype=torch.float64, requires_grad=True)
    tb = torch.tensor(b, dtype=torch.float64, requires_grad=True)
    i3, g3 = iou_giou3d(ta, tb, aligned=True)
    ib = bev_iou(ta, tb, aligned=True)
    err3 = np.abs(i3.detach().numpy() - ref3)
    errb = np.abs(ib.detach().numpy() - refb)
    for k in np.unique(kind):
        m = kind == k
        assert err3[m].max() <= 1e-5, (k, err3[m].max())
        assert errb[m].max() <= 1e-5, (k, errb[m].max())
    # finite gradients in every case, through IoU, GIoU and BEV IoU together
    (i3.sum() + g3.sum() + ib.sum()).backward()
    assert torch.isfinite(ta.grad).all() and torch.isfinite(tb.grad).all()
    # the case values themselves
    assert np.allclose(i3.detach().numpy()[kind == "identical"], 1.0, atol=1e-9)
    assert np.allclose(i3.detach().numpy()[kind == "rot_pi"], 1.0, atol=1e-9)
    assert np.all(i3.detach().numpy()[kind == "touching"] <= 1e-9)
    assert np.all(i3.detach().numpy()[kind == "disjoint"] == 0.0)


def test_pairwise_equals_aligned_and_reference_matrix():
    rng = np.random.default_rng(1)
    a, b = _rand_boxes(rng, 17, 3.0), _rand_boxes(rng, 9, 3.0)
    from t2s.eval.iou import iou_3d
    m = iou3d(torch.tensor(a), torch.tensor(b)).numpy()
    assert m.shape == (17, 9)
    assert np.abs(m - iou_3d(a, b)).max() <= 1e-9
    ii, jj = np.meshgrid(np.arange(17), np.arange(9), indexing="ij")
    al = iou3d(torch.tensor(a[ii.ravel()]), torch.tensor(b[jj.ravel()]), aligned=True)
    assert np.allclose(al.numpy().reshape(17, 9), m, atol=1e-12)
    assert iou3d(torch.zeros(0, 7), torch.tensor(b)).shape == (0, 9)


def test_hand_values():
    box = torch.tensor([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.7]], dtype=torch.float64)
    inner = box.clone()
    inner[0, 3:6] = torch.tensor([2.0, 1.0, 1.5])  # same centre and yaw, 1/4 of the volume
    far = box.clone()
    far[0, 0] += 20.0
    assert iou3d(box, box).item() == pytest.approx(1.0, abs=1e-12)
    assert iou3d(box, inner).item() == pytest.approx(0.25, abs=1e-12)
    assert iou3d(box, far).item() == 0.0
    # half overlap in height only: I = V/2, U = 3V/2
    up = box.clone()
    up[0, 2] += 0.75
    assert iou3d(box, up).item() == pytest.approx(1 / 3, abs=1e-12)
    # axis-aligned touching boxes: IoU 0 and GIoU 0 (enclosing box = union)
    a = torch.tensor([[0.0, 0, 0, 4, 2, 1, 0]], dtype=torch.float64)
    b = torch.tensor([[4.0, 0, 0, 4, 2, 1, 0]], dtype=torch.float64)
    i, g = iou_giou3d(a, b)
    assert i.item() == pytest.approx(0.0, abs=1e-12) and g.item() == pytest.approx(0.0, abs=1e-12)
    # far apart along x: GIoU = -(C - U) / C with C = 14 x 2 x 1, U = 16
    b[0, 0] = 10.0
    assert giou3d(a, b).item() == pytest.approx(-(28 - 16) / 28, abs=1e-12)


def test_rotation_by_pi_and_swap_symmetric():
    rng = np.random.default_rng(2)
    a = torch.tensor(_rand_boxes(rng, 200, 2.0))
    b = torch.tensor(_rand_boxes(rng, 200, 2.0))
    ap = a.clone()
    ap[:, 6] += math.pi
    i0, g0 = iou_giou3d(a, b, aligned=True)
    i1, g1 = iou_giou3d(ap, b, aligned=True)
    i2, g2 = iou_giou3d(b, a, aligned=True)
    assert torch.allclose(i0, i1, atol=1e-10) and torch.allclose(g0, g1, atol=1e-10)
    assert torch.allclose(i0, i2, atol=1e-10) and torch.allclose(g0, g2, atol=1e-10)


def test_giou_bounds():
    a, b, _ = _hard_pairs(seed=3)
    i, g = iou_giou3d(torch.tensor(a), torch.tensor(b), aligned=True)
    assert torch.all(g <= i + 1e-12)
    assert torch.all(g >= -1.0) and torch.all(g <= 1.0 + 1e-12)
    ia, ga = iou_giou3d(torch.tensor(a), torch.tensor(b), aligned=True, enclosing="aligned")
    assert torch.all(ga <= g + 1e-12)  # the axis-aligned box encloses at least as much
    with pytest.raises(ValueError, match="enclosing"):
        giou3d(torch.tensor(a[:2]), torch.tensor(b[:2]), enclosing="bogus")


def test_enclosing_rectangle_is_the_smallest():
    """Exact minimum over hull directions vs a brute-force scan of 7,200 directions."""
    rng = np.random.default_rng(4)
    a, b = _rand_boxes(rng, 100, 5.0), _rand_boxes(rng, 100, 5.0)
    ours = _enclosing_area(torch.tensor(a), torch.tensor(b), "min_rect").numpy()
    from t2s.geometry import box_corners
    pts = np.concatenate([box_corners(a)[:, :4, :2], box_corners(b)[:, :4, :2]], 1)  # (N, 8, 2)
    th = np.linspace(0, math.pi / 2, 7200, endpoint=False)
    d = np.stack([np.cos(th), np.sin(th)], -1)                                        # (T, 2)
    u = pts @ d.T                                                                     # (N, 8, T)
    v = pts @ np.stack([-d[:, 1], d[:, 0]], -1).T
    brute = ((u.max(1) - u.min(1)) * (v.max(1) - v.min(1))).min(1)
    assert np.all(ours <= brute + 1e-9)
    assert np.all(brute - ours <= 1e-3 * brute)


def test_gradients_finite_in_special_cases():
    base = [0.3, -0.2, 0.1, 3.0, 1.5, 1.2, 0.4]
    cases = {
        "identical": base,
        "rot_pi": base[:6] + [0.4 + math.pi],
        "touching": [0.3 + 3.0 * math.cos(0.4), -0.2 + 3.0 * math.sin(0.4)] + base[2:],
        "corner_touch": [0.3 + 3.0, -0.2 + 1.5] + base[2:6] + [0.0],
        "nested": base[:3] + [1.0, 0.5, 0.6] + [1.3],
        "disjoint": [30.0] + base[1:],
        "height_touch": base[:2] + [1.3] + base[3:],
        "axis_aligned_same": [0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0],
    }
    for name, other in cases.items():
        a = torch.tensor([base], dtype=torch.float64, requires_grad=True)
        if name == "corner_touch":
            a = torch.tensor([base[:6] + [0.0]], dtype=torch.float64, requires_grad=True)
        if name == "axis_aligned_same":
            a = torch.tensor([other], dtype=torch.float64, requires_grad=True)
        b = torch.tensor([other], dtype=torch.float64, requires_grad=True)
        i, g = iou_giou3d(a, b, aligned=True)
        (i + g + bev_iou(a, b, aligned=True)).sum().backward()
        assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all(), name
        # also through the box code (zero-initialised head: sin = cos = 0)
    code = torch.zeros(1, 8, requires_grad=True)
    tgt = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    (1 - giou3d(decode_boxes(code), tgt, aligned=True)).sum().backward()
    assert torch.isfinite(code.grad).all()


def test_float32_close_to_float64():
    a, b, _ = _hard_pairs(seed=5)
    i64 = iou3d(torch.tensor(a), torch.tensor(b), aligned=True)
    i32 = iou3d(torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32),
                aligned=True)
    assert i32.dtype == torch.float32
    assert (i32.double() - i64).abs().max() < 2e-3


def test_box_code_round_trip_and_layout():
    rng = np.random.default_rng(6)
    boxes = torch.tensor(_rand_boxes(rng, 50)).reshape(5, 10, 7)  # any leading dims
    code = encode_boxes(boxes)
    assert code.shape == (5, 10, 8)
    assert torch.allclose(code[..., 3], boxes[..., 4].log())  # log w
    assert torch.allclose(code[..., 4], boxes[..., 5].log())  # log h
    assert torch.allclose(code[..., 5], boxes[..., 3].log())  # log l
    assert torch.allclose(code[..., 6], boxes[..., 6].sin())
    back = decode_boxes(code)
    assert torch.allclose(back[..., :6], boxes[..., :6], atol=1e-12)
    dyaw = torch.remainder(back[..., 6] - boxes[..., 6] + math.pi, 2 * math.pi) - math.pi
    assert dyaw.abs().max() < 1e-9
    assert back[..., 6].abs().max() <= math.pi
    with pytest.raises(ValueError, match="last dimension"):
        encode_boxes(torch.zeros(3, 6))
    with pytest.raises(ValueError, match="last dimension"):
        decode_boxes(torch.zeros(3, 7))


def test_gradients_are_correct_and_giou_pulls_disjoint_boxes_together():
    a = torch.tensor([[0.2, -0.1, 0.1, 3.0, 1.6, 1.4, 0.35],
                      [5.0, 1.0, 0.0, 2.0, 1.0, 1.0, -0.8]], dtype=torch.float64, requires_grad=True)
    b = torch.tensor([[0.9, 0.4, -0.2, 2.5, 1.9, 1.2, -0.4],
                      [5.5, 1.3, 0.3, 1.5, 1.2, 1.1, 0.5]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: iou_giou3d(x, y, aligned=True), (a, b))
    assert torch.autograd.gradcheck(lambda x, y: iou3d(x, y), (a, b))
    # disjoint: IoU has no gradient, GIoU moves a towards b
    a = torch.tensor([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.3]], dtype=torch.float64, requires_grad=True)
    b = torch.tensor([[6.0, 2.0, 0.0, 2.0, 1.0, 1.0, -0.2]], dtype=torch.float64)
    giou3d(a, b, aligned=True).sum().backward()
    assert a.grad[0, 0] > 0 and a.grad[0, 1] > 0
