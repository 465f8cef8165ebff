"""Multi-scale deformable attention against a naive per-point bilinear loop."""
from __future__ import annotations

import math

import pytest
import torch

from t2s.models.deform_attn import (flatten_maps, init_circle_offsets, level_normalizer,
                                    ms_deform_attn)


def bilinear_zero_pad(img: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """Read img (C, H, W) at continuous (x, y) in [0, 1] units, pixel i covering [i, i+1)."""
    c, h, w = img.shape
    px, py = x * w - 0.5, y * h - 0.5          # pixel-centre coordinates
    x0, y0 = math.floor(px), math.floor(py)
    out = torch.zeros(c, dtype=img.dtype)
    for xi, wx in ((x0, 1 - (px - x0)), (x0 + 1, px - x0)):
        for yi, wy in ((y0, 1 - (py - y0)), (y0 + 1, py - y0)):
            if 0 <= xi < w and 0 <= yi < h:
                out += wx * wy * img[:, yi, xi]
    return out


def naive(value, shapes, loc, weights):
    b, _, hh, dh = value.shape
    _, nq, _, nl, npt, _ = loc.shape
    starts = [0]
    for h, w in shapes:
        starts.append(starts[-1] + h * w)
    out = torch.zeros(b, nq, hh, dh, dtype=value.dtype)
    for bi in range(b):
        for q in range(nq):
            for head in range(hh):
                for lvl, (h, w) in enumerate(shapes):
                    img = value[bi, starts[lvl]:starts[lvl + 1], head].T.reshape(dh, h, w)
                    for p in range(npt):
                        x, y = loc[bi, q, head, lvl, p].tolist()
                        out[bi, q, head] += weights[bi, q, head, lvl, p] * \
                            bilinear_zero_pad(img, x, y)
    return out.reshape(b, nq, hh * dh)


def test_matches_naive_bilinear_loop():
    g = torch.Generator().manual_seed(0)
    shapes = [(5, 7), (3, 4)]
    b, nq, hh, dh, npt = 2, 3, 2, 3, 4
    value = torch.randn(b, sum(h * w for h, w in shapes), hh, dh, generator=g, dtype=torch.float64)
    # locations partly outside [0, 1] to exercise the zero padding
    loc = torch.rand(b, nq, hh, len(shapes), npt, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2
    weights = torch.rand(b, nq, hh, len(shapes), npt, generator=g, dtype=torch.float64)
    weights = weights / weights.sum((-1, -2), keepdim=True)
    fast = ms_deform_attn(value, torch.tensor(shapes), loc, weights)
    slow = naive(value, shapes, loc, weights)
    assert fast.shape == (b, nq, hh * dh)
    torch.testing.assert_close(fast, slow, rtol=1e-10, atol=1e-10)


def test_pixel_centre_reads_that_pixel_exactly():
    img = torch.arange(12.0).view(1, 3, 4)             # (C=1, H=3, W=4)
    value = img.flatten(1).T.reshape(1, 12, 1, 1)      # (B, S, Hh, Dh)
    loc = torch.tensor([[(2 + 0.5) / 4, (1 + 0.5) / 3]]).view(1, 1, 1, 1, 1, 2)
    out = ms_deform_attn(value, [(3, 4)], loc, torch.ones(1, 1, 1, 1, 1))
    assert out.item() == pytest.approx(img[0, 1, 2].item())


def test_bad_shapes_raise():
    value = torch.zeros(1, 10, 1, 1)
    with pytest.raises(ValueError, match="sum to"):
        ms_deform_attn(value, [(3, 4)], torch.zeros(1, 1, 1, 1, 1, 2), torch.zeros(1, 1, 1, 1, 1))


def test_circle_offsets_init_and_normaliser():
    lin = torch.nn.Linear(8, 4 * 2 * 3 * 2)
    init_circle_offsets(lin, heads=4, levels=2, points=3)
    off = lin(torch.randn(5, 8)).view(5, 4, 2, 3, 2)
    assert torch.allclose(off, off[:1].expand_as(off))          # zero weight: query-independent
    # head 0 points along +x at distances 1, 2, 3; head 1 along +y
    torch.testing.assert_close(off[0, 0, 0], torch.tensor([[1.0, 0], [2, 0], [3, 0]]))
    torch.testing.assert_close(off[0, 1, 1], torch.tensor([[0.0, 1], [0, 2], [0, 3]]),
                               atol=1e-6, rtol=0)
    assert level_normalizer([(5, 7), (3, 4)]).tolist() == [[7, 5], [4, 3]]
    flat, shapes = flatten_maps([torch.zeros(2, 6, 5, 7), torch.zeros(2, 6, 3, 4)])
    assert flat.shape == (2, 47, 6) and shapes == [(5, 7), (3, 4)]
