"""Differentiable rotated 3D IoU and GIoU of LiDAR boxes in pure torch (for matching and loss).

Boxes are ``(..., 7) [x, y, z, l, w, h, yaw]`` (centre, yaw about +z; ``t2s.geometry``).
Every function comes in two forms: pairwise ``(N, 7) x (M, 7) -> (N, M)`` and aligned
``(N, 7) x (N, 7) -> (N,)`` (``aligned=True``; in fact any broadcastable leading dims).

Method (3D = BEV area x height overlap):

1. BEV intersection of two rotated rectangles, a convex polygon whose vertices are among 24
   candidates: the 4 corners of each box lying inside the other (inclusive, with a tolerance
   of a few rounding errors) and the 16 edge-edge crossings that lie inside both boxes
   (parallel edges give none: their common stretch is bounded by corners already counted;
   the inside test also rejects the ill-conditioned crossings of nearly collinear edges).
2. The valid candidates are ordered by angle around their mean (the order is taken from
   detached values, the points themselves keep their gradient), invalid slots and duplicates
   are filled with the first point (zero-area steps) and the shoelace formula gives the area.
3. Height overlap ``max(0, min(top) - max(bottom))``; ``IoU = I / (Va + Vb - I)``.
4. GIoU (the 3D version of the paper's Eq. 24/25 GIoU term) ``= IoU - (C - U) / C`` with ``C``
   the enclosing volume = area of the *smallest enclosing BEV rectangle* of the 8 corners x
   the enclosing height.  The smallest enclosing rectangle has a side on an edge of the
   convex hull; a hull edge is an edge of one box or joins a corner of each box, so the
   minimum over 18 directions (both yaws and the 16 corner-to-corner directions) is exact.
   Corner pairs closer than 1e-4 x the box size are skipped (their direction is noise and
   would give huge gradients); the result is then still an enclosing rectangle, so
   ``GIoU <= IoU`` and ``GIoU >= -1`` hold.  Option ``enclosing="aligned"`` uses the
   axis-aligned BEV box of the 8 corners instead (cheaper, not rotation invariant).

Robustness: no square root on the autograd path (only in detached validity tests), every
denominator guarded, the angle sort detached, so the gradient is finite for identical,
touching, collinear, nested and disjoint boxes.  Pairs whose circumscribed circles do not
meet skip the clipping (their intersection is exactly 0).  Inputs
in half precision are computed in float32.  Accuracy against the exact float64 polygon IoU
(``t2s.eval.iou``) is tested in ``tests/test_iou3d.py``.
"""
from __future__ import annotations

import torch

__all__ = ["bev_corners", "bev_intersection_area", "bev_iou", "iou3d", "giou3d",
           "iou_giou3d"]

# Pairs per chunk in the pairwise form (bounds memory: ~24 candidates x a few tensors each).
_CHUNK_PAIRS = 1 << 16


# sin^2 of the smallest angle at which two edges count as crossing (float32, float64)
_PARALLEL = (1e-10, 1e-20)


def _tol(dtype: torch.dtype) -> float:
    """Absolute inclusion tolerance in metres (a few rounding errors at 100 m coordinates)."""
    return 1e-9 if dtype == torch.float64 else 2e-5


def _prep(a: torch.Tensor, b: torch.Tensor, aligned: bool):
    a, b = torch.as_tensor(a), torch.as_tensor(b)
    for t, n in ((a, "a"), (b, "b")):
        if t.shape[-1] != 7:
            raise ValueError(f"iou3d: boxes {n} must be (..., 7) [x y z l w h yaw], "
                             f"got {tuple(t.shape)}")
    dtype = torch.promote_types(a.dtype, b.dtype)
    if not dtype.is_floating_point or dtype in (torch.float16, torch.bfloat16):
        dtype = torch.float32
    a, b = a.to(dtype), b.to(dtype)
    if not aligned:
        if a.dim() != 2 or b.dim() != 2:
            raise ValueError(f"iou3d pairwise form needs (N, 7) and (M, 7), got "
                             f"{tuple(a.shape)} and {tuple(b.shape)} (use aligned=True)")
    return a, b


def bev_corners(boxes: torch.Tensor) -> torch.Tensor:
    """BEV corners ``(..., 7) -> (..., 4, 2)``, counter-clockwise, starting at (+l/2, +w/2)."""
    sx = boxes.new_tensor([0.5, -0.5, -0.5, 0.5])
    sy = boxes.new_tensor([0.5, 0.5, -0.5, -0.5])
    lx = boxes[..., 3:4] * sx  # (..., 4)
    ly = boxes[..., 4:5] * sy
    c, s = boxes[..., 6:7].cos(), boxes[..., 6:7].sin()
    x = c * lx - s * ly + boxes[..., 0:1]
    y = s * lx + c * ly + boxes[..., 1:2]
    return torch.stack([x, y], dim=-1)


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _inside(pts: torch.Tensor, box: torch.Tensor, tol: float) -> torch.Tensor:
    """Which of ``pts (..., K, 2)`` lie in the BEV rectangle of ``box (..., 7)`` (inclusive)."""
    d = pts - box[..., None, 0:2]  # (..., K, 2)
    c, s = box[..., None, 6].cos(), box[..., None, 6].sin()
    u = d[..., 0] * c + d[..., 1] * s  # along the heading
    v = -d[..., 0] * s + d[..., 1] * c
    return (u.abs() <= box[..., None, 3] / 2 + tol) & (v.abs() <= box[..., None, 4] / 2 + tol)


def _bev_intersection(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """BEV intersection area of broadcastable ``(..., 7)`` boxes -> ``(...)``.

    Only pairs whose circumscribed circles meet are clipped (the others are exactly 0); the
    result is scattered back, which keeps the gradient of the clipped pairs.
    """
    shape = torch.broadcast_shapes(a.shape, b.shape)
    a, b = a.expand(shape).reshape(-1, 7), b.expand(shape).reshape(-1, 7)
    with torch.no_grad():
        ra2 = (a[:, 3] ** 2 + a[:, 4] ** 2) / 4
        rb2 = (b[:, 3] ** 2 + b[:, 4] ** 2) / 4
        d2 = ((a[:, :2] - b[:, :2]) ** 2).sum(-1)
        # (ra + rb)^2 = ra2 + rb2 + 2 sqrt(ra2 rb2); a margin of 1e-6 relative for rounding
        near = d2 <= (ra2 + rb2 + 2 * (ra2 * rb2).sqrt()) * (1 + 1e-6) + 1e-12
        idx = near.nonzero(as_tuple=True)[0]
    out = a.new_zeros(a.shape[0])
    if idx.numel() == a.shape[0]:
        out = _clip_area(a, b)
    elif idx.numel():
        out = out.index_put((idx,), _clip_area(a[idx], b[idx]))
    return out.reshape(shape[:-1])


def _clip_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """BEV intersection area of aligned ``(P, 7)`` boxes -> ``(P,)`` (no far-pair test)."""
    tol = _tol(a.dtype)
    ca, cb = bev_corners(a), bev_corners(b)  # (..., 4, 2)

    # (1) corners inside the other box
    in_a = _inside(ca, b, tol)  # (..., 4)
    in_b = _inside(cb, a, tol)

    # (2) edge-edge crossings: edge i of a (p + t r) with edge j of b (q + u s)
    p = ca[..., :, None, :]                                   # (..., 4, 1, 2)
    r = (ca.roll(-1, dims=-2) - ca)[..., :, None, :]          # (..., 4, 1, 2)
    q = cb[..., None, :, :]                                   # (..., 1, 4, 2)
    s = (cb.roll(-1, dims=-2) - cb)[..., None, :, :]          # (..., 1, 4, 2)
    denom = _cross(r, s)                                      # (..., 4, 4)
    rr = (r * r).sum(-1)
    ss = (s * s).sum(-1)
    # not parallel: sin^2 of the angle between the edges above a few rounding errors
    nonpar = denom * denom > _PARALLEL[a.dtype == torch.float64] * rr * ss
    den = torch.where(nonpar, denom, torch.ones_like(denom))
    qp = q - p
    t = _cross(qp, s) / den
    u = _cross(qp, r) / den
    # tolerance on the edge parameters: tol metres over the edge length (detached: no
    # gradient flows through the validity test, so this sqrt never sees autograd)
    la = rr.detach().clamp_min(tol * tol).sqrt()
    lb = ss.detach().clamp_min(tol * tol).sqrt()
    ok = nonpar & (t >= -tol / la) & (t <= 1 + tol / la) & (u >= -tol / lb) & (u <= 1 + tol / lb)
    xing = p + t[..., None] * r                               # (..., 4, 4, 2)
    # a crossing must also lie in both boxes: for nearly collinear edges t and u are
    # ill-conditioned and can point anywhere along the common line
    xf = xing.flatten(-3, -2)                                 # (..., 16, 2)
    ok = ok.flatten(-2) & _inside(xf, a, tol) & _inside(xf, b, tol)

    pts = torch.cat([ca, cb, xf], dim=-2)                     # (..., 24, 2)
    valid = torch.cat([in_a, in_b, ok], dim=-1)               # (..., 24)

    # (3) order by angle around the mean of the valid points (detached), shoelace
    with torch.no_grad():
        w = valid.to(pts.dtype)
        n = w.sum(-1, keepdim=True)                            # (..., 1)
        centre = (pts * w[..., None]).sum(-2) / n.clamp_min(1)       # (..., 2)
        d = pts - centre[..., None, :]
        ang = torch.atan2(d[..., 1], d[..., 0])
        ang = torch.where(valid, ang, torch.full_like(ang, 10.0))  # invalid last
        order = ang.argsort(dim=-1)                                # (..., 24)
        nvalid = valid.sum(-1, keepdim=True)                       # (..., 1)
        rank = torch.arange(pts.shape[-2], device=pts.device)
        keep = rank < nvalid                                       # (..., 24) after sorting
    srt = torch.gather(pts, -2, order[..., None].expand(*order.shape, 2))  # (..., 24, 2)
    srt = srt - centre[..., None, :]             # translation only (better rounding)
    first = srt[..., :1, :].expand_as(srt)
    srt = torch.where(keep[..., None], srt, first)  # pad with the first point: zero area
    nxt = srt.roll(-1, dims=-2)
    area2 = _cross(srt, nxt).sum(-1)              # twice the signed area, >= 0 for CCW
    area = 0.5 * area2.abs()
    return torch.where(nvalid[..., 0] >= 3, area, torch.zeros_like(area))


def _pairwise(fn, a: torch.Tensor, b: torch.Tensor, aligned: bool, **kw):
    """Apply a broadcasting ``fn(a, b)`` aligned, or pairwise in row chunks."""
    if aligned:
        return fn(a, b, **kw)
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        empty = a.new_zeros((n, m)) + 0 * (a.sum() + b.sum())  # keeps the graph
        return (empty, empty) if fn is _iou_giou else empty
    rows = max(1, _CHUNK_PAIRS // max(m, 1))
    parts = [fn(a[i:i + rows, None, :], b[None, :, :], **kw) for i in range(0, n, rows)]
    if isinstance(parts[0], tuple):
        return tuple(torch.cat([p[k] for p in parts], 0) for k in range(len(parts[0])))
    return torch.cat(parts, 0)


def bev_intersection_area(a, b, aligned: bool = False) -> torch.Tensor:
    """BEV intersection area: pairwise ``(N, M)`` or aligned ``(N,)``."""
    a, b = _prep(a, b, aligned)
    return _pairwise(_bev_intersection, a, b, aligned)


def _bev_iou(a, b):
    inter = _bev_intersection(a, b)
    union = a[..., 3] * a[..., 4] + b[..., 3] * b[..., 4] - inter
    return inter / union.clamp_min(1e-12)


def bev_iou(a, b, aligned: bool = False) -> torch.Tensor:
    """Rotated BEV IoU: pairwise ``(N, M)`` or aligned ``(N,)``."""
    a, b = _prep(a, b, aligned)
    return _pairwise(_bev_iou, a, b, aligned)


def _enclosing_area(a: torch.Tensor, b: torch.Tensor, enclosing: str) -> torch.Tensor:
    """Area of the enclosing BEV rectangle of two broadcastable boxes -> ``(...)``.

    ``min_rect``: the smallest enclosing rectangle has a side on an edge of the convex hull of
    the 8 corners.  A hull edge is either an edge of one box (direction yaw_a or yaw_b, up to
    90 degrees) or joins a corner of one box to a corner of the other (16 pairs); a box's
    diagonal never is.  So 18 candidate directions give the exact minimum.
    """
    shape = torch.broadcast_shapes(a.shape, b.shape)
    a, b = a.expand(shape), b.expand(shape)
    ca, cb = bev_corners(a), bev_corners(b)                       # (..., 4, 2)
    if enclosing == "aligned":
        pts = torch.cat([ca, cb], dim=-2)                         # (..., 8, 2)
        ext = pts.amax(-2) - pts.amin(-2)
        return ext[..., 0] * ext[..., 1]
    if enclosing != "min_rect":
        raise ValueError(f"giou3d: enclosing must be 'min_rect' or 'aligned', got {enclosing!r}")
    # unit directions of the box edges, then the 16 corner-to-corner directions (unnormalised)
    yaws = torch.stack([a[..., 6], b[..., 6]], -1)                # (..., 2)
    d_box = torch.stack([yaws.cos(), yaws.sin()], -1)             # (..., 2, 2)
    d = (cb[..., None, :, :] - ca[..., :, None, :]).flatten(-3, -2)  # (..., 16, 2)
    sq = (d * d).sum(-1)                                          # (..., 16)
    size = torch.maximum(a[..., 3:5].amax(-1), b[..., 3:5].amax(-1))[..., None]  # (..., 1)
    ok = sq > (1e-4 * size) ** 2   # coincident corners: direction undefined, skipped
    dx = torch.cat([d_box[..., 0], torch.where(ok, d[..., 0], torch.ones_like(sq))], -1)
    dy = torch.cat([d_box[..., 1], torch.where(ok, d[..., 1], torch.zeros_like(sq))], -1)
    n2 = torch.cat([torch.ones_like(yaws), torch.where(ok, sq, torch.ones_like(sq))], -1)
    ok = torch.cat([torch.ones_like(yaws, dtype=torch.bool), ok], -1)          # (..., 18)
    # extent of both boxes along (dx, dy) and its normal (-dy, dx), both scaled by |d|: a box
    # projects to its centre's projection +- (l/2 |d.heading| + w/2 |d.across|)
    origin = a[..., 0:2].detach()                                  # translation only

    def spans(box):
        c, s_ = box[..., 6:7].cos(), box[..., 6:7].sin()            # (..., 1)
        hl, hw = box[..., 3:4] / 2, box[..., 4:5] / 2
        x, y = box[..., 0:1] - origin[..., 0:1], box[..., 1:2] - origin[..., 1:2]
        cu = x * dx + y * dy                                        # (..., 18)
        cv = y * dx - x * dy
        eu = hl * (dx * c + dy * s_).abs() + hw * (dy * c - dx * s_).abs()
        ev = hl * (dx * s_ - dy * c).abs() + hw * (dx * c + dy * s_).abs()
        return cu, eu, cv, ev

    au, aeu, av, aev = spans(a)
    bu, beu, bv, bev = spans(b)
    wu = torch.maximum(au + aeu, bu + beu) - torch.minimum(au - aeu, bu - beu)
    wv = torch.maximum(av + aev, bv + bev) - torch.minimum(av - aev, bv - bev)
    area = wu * wv / n2
    area = torch.where(ok, area, torch.full_like(area, float("inf")))
    return area.amin(-1)


def _height_spans(a, b):
    a_lo, a_hi = a[..., 2] - a[..., 5] / 2, a[..., 2] + a[..., 5] / 2
    b_lo, b_hi = b[..., 2] - b[..., 5] / 2, b[..., 2] + b[..., 5] / 2
    h_int = (torch.minimum(a_hi, b_hi) - torch.maximum(a_lo, b_lo)).clamp_min(0)
    h_enc = torch.maximum(a_hi, b_hi) - torch.minimum(a_lo, b_lo)
    return h_int, h_enc


def _inter_union(a, b):
    """3D intersection and union volumes, plus the enclosing height."""
    h_int, h_enc = _height_spans(a, b)
    inter = _bev_intersection(a, b) * h_int
    vol_a = a[..., 3] * a[..., 4] * a[..., 5]
    vol_b = b[..., 3] * b[..., 4] * b[..., 5]
    union = (vol_a + vol_b - inter).clamp_min(1e-12)
    return inter, union, h_enc


def _iou3d(a, b):
    inter, union, _ = _inter_union(a, b)
    return inter / union


def _iou_giou(a, b, enclosing: str = "min_rect"):
    inter, union, h_enc = _inter_union(a, b)
    iou = inter / union
    enc = (_enclosing_area(a, b, enclosing) * h_enc).clamp_min(1e-12)
    giou = iou - (enc - union) / enc
    return iou, giou


def iou3d(a, b, aligned: bool = False) -> torch.Tensor:
    """Rotated 3D IoU: pairwise ``(N, M)`` or aligned ``(N,)``."""
    a, b = _prep(a, b, aligned)
    return _pairwise(_iou3d, a, b, aligned)


def iou_giou3d(a, b, aligned: bool = False, enclosing: str = "min_rect"):
    """``(IoU, GIoU)`` of rotated 3D boxes, pairwise ``(N, M)`` or aligned ``(N,)``."""
    a, b = _prep(a, b, aligned)
    return _pairwise(_iou_giou, a, b, aligned, enclosing=enclosing)


def giou3d(a, b, aligned: bool = False, enclosing: str = "min_rect") -> torch.Tensor:
    """Rotated 3D GIoU in [-1, 1]: pairwise ``(N, M)`` or aligned ``(N,)``."""
    return iou_giou3d(a, b, aligned=aligned, enclosing=enclosing)[1]
