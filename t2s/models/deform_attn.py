"""Multi-scale deformable attention in pure PyTorch (no compiled extension; CPU and CUDA alike).

Conventions (the usual ones of Deformable-DETR style code):

* ``value``               (B, S, Hh, Dh)   S = sum over levels of H_l * W_l, flattened row-major
* ``spatial_shapes``      (L, 2) as (H_l, W_l)
* ``sampling_locations``  (B, Nq, Hh, L, P, 2) as (x, y) in [0, 1] of each level's map
* ``attention_weights``   (B, Nq, Hh, L, P), already normalised by the caller
* output                  (B, Nq, Hh * Dh)

Each location is turned into a ``grid_sample`` grid by ``2 * loc - 1`` and read with bilinear
interpolation, zeros padding and ``align_corners=False`` (so x = 0 is the left edge of the first
pixel and x = 1 the right edge of the last one).  Locations outside [0, 1] read zeros.

:func:`ms_deform_attn_maps` is the same attention with the value projection folded in, read
straight off the encoder maps: bilinear sampling is linear, so sampling the maps and then
projecting the (attention-weighted) samples equals projecting every map position and sampling
the projected values -- but only ``B * Hh * Nq * L * P`` samples are projected instead of all
``B * S`` positions, and no flattened copy of the maps is made.  The projection's bias is
weighted by the in-range part of each bilinear kernel (zeros padding reads 0 outside the map,
so a sample next to the border sees only part of the bias).  Where the queries are dense
for a map (BEVFormer's 1,024 BEV queries), sampling every head's ``C`` channels costs more
than projecting the map once, and that level is projected first (:func:`project_first`;
the same value, another cost).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .conv import check_index


PROJECT_FIRST_RATIO = 8.0   # see project_first


def _shapes_list(spatial_shapes) -> list[tuple[int, int]]:
    if torch.is_tensor(spatial_shapes):
        spatial_shapes = spatial_shapes.tolist()
    return [(int(h), int(w)) for h, w in spatial_shapes]


def ms_deform_attn(value: torch.Tensor, spatial_shapes, sampling_locations: torch.Tensor,
                   attention_weights: torch.Tensor) -> torch.Tensor:
    """Weighted sum of bilinear samples of ``value`` at ``sampling_locations`` (module docstring)."""
    shapes = _shapes_list(spatial_shapes)
    b, s, hh, dh = value.shape
    _, nq, _, nl, npt, _ = sampling_locations.shape
    if sum(h * w for h, w in shapes) != s:
        raise ValueError(f"value holds {s} positions but spatial_shapes {shapes} sum to "
                         f"{sum(h * w for h, w in shapes)}")
    if nl != len(shapes):
        raise ValueError(f"sampling_locations has {nl} levels, spatial_shapes {len(shapes)}")
    per_level = value.split([h * w for h, w in shapes], dim=1)
    grids = 2.0 * sampling_locations - 1.0                                  # (B, Nq, Hh, L, P, 2)
    out = None                                                          # (B*Hh, Dh, Nq)
    for lvl, (h, w) in enumerate(shapes):
        # (B, HW, Hh, Dh) -> (B*Hh, Dh, H, W)
        v = per_level[lvl].permute(0, 2, 3, 1).reshape(b * hh, dh, h, w)
        # (B, Nq, Hh, P, 2) -> (B*Hh, Nq, P, 2)
        g = grids[:, :, :, lvl].transpose(1, 2).reshape(b * hh, nq, npt, 2)
        smp = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros",
                            align_corners=False)                        # (B*Hh, Dh, Nq, P)
        wl = attention_weights[:, :, :, lvl].transpose(1, 2).reshape(b * hh, 1, nq, npt)
        # the levels' weighted sums added one by one (no stacked copy of every sample)
        ol = (smp * wl).sum(-1)                                         # (B*Hh, Dh, Nq)
        out = ol if out is None else out + ol
    return out.view(b, hh * dh, nq).transpose(1, 2).contiguous()        # (B, Nq, Hh*Dh)


class MapGrad:
    """The gradient of one map from all the samplings of one backward pass, in one buffer.

    Autograd gives every ``grid_sample`` of a map its own full-size zero-filled gradient and
    then adds them up; the decoder samples each map in every layer at a few hundred points.
    :func:`tap` makes the map's node collect those samplings' sparse contributions into this
    buffer instead (one full-size buffer a pass) and hand it on once they are all in.
    """
    __slots__ = ("buf",)

    def __init__(self):
        self.buf = None


class _Tap(torch.autograd.Function):
    @staticmethod
    def forward(ctx, m, acc):
        ctx.acc = acc
        ctx.set_materialize_grads(False)
        return m.view_as(m)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        buf, ctx.acc.buf = ctx.acc.buf, None   # every sampling of the map has run (they
        if buf is None:                        # depend on this node): hand the sum on
            return grad, None
        return (buf if grad is None else buf.add_(grad)), None


def tap(m: torch.Tensor) -> tuple[torch.Tensor, MapGrad]:
    """``(m', acc)``: ``m'`` equals ``m``; pass both to :func:`ms_deform_attn_maps` (``grads``)
    for every sampling of ``m`` in one forward pass."""
    acc = MapGrad()
    return _Tap.apply(m, acc), acc


class _Sample(torch.autograd.Function):
    """``grid_sample(m, grid)`` (bilinear, zeros padding, ``align_corners=False``) whose map
    gradient goes to a :class:`MapGrad` (the map must come from :func:`tap`)."""

    @staticmethod
    def forward(ctx, m, grid, acc):
        ctx.save_for_backward(m, grid)
        ctx.acc = acc
        return F.grid_sample(m, grid, mode="bilinear", padding_mode="zeros", align_corners=False)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        m, grid = ctx.saved_tensors
        grad_grid = None
        if ctx.needs_input_grad[1]:
            grad_grid = torch.ops.aten.grid_sampler_2d_backward(
                grad, m, grid, 0, 0, False, [False, True])[1]
        if ctx.needs_input_grad[0]:
            b, c, h, w = m.shape
            n = grid.shape[1] * grid.shape[2]
            # grid_sample's corners and weights: pixel i covers [i, i + 1) of (g + 1) * size / 2
            ix = ((grid[..., 0].reshape(b, n) + 1) * w - 1) / 2
            iy = ((grid[..., 1].reshape(b, n) + 1) * h - 1) / 2
            x0, y0 = torch.floor(ix), torch.floor(iy)
            x1, y1 = x0 + 1, y0 + 1
            idx, wts = [], []
            for cx, cy, wgt in ((x0, y0, (x1 - ix) * (y1 - iy)), (x1, y0, (ix - x0) * (y1 - iy)),
                                (x0, y1, (x1 - ix) * (iy - y0)), (x1, y1, (ix - x0) * (iy - y0))):
                inside = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
                idx.append(torch.where(inside, cy * w + cx, 0).long())
                wts.append(wgt * inside.to(wgt))
            idx, wts = torch.cat(idx, 1), torch.cat(wts, 1)              # (B, 4n), corner-major
            check_index(idx, h * w, "deformable sampling backward (map pixels)")
            vals = (grad.reshape(b, c, 1, n) * wts.view(b, 1, 4, n).to(grad.dtype)).view(b, c, 4 * n)
            if ctx.acc.buf is None:
                ctx.acc.buf = torch.zeros_like(m, memory_format=torch.contiguous_format)
            ctx.acc.buf.view(b, c, h * w).scatter_add_(2, idx[:, None, :].expand(b, c, -1), vals)
        return None, grad_grid, None


def ms_deform_attn_maps(maps: list[torch.Tensor], weight: torch.Tensor, bias: torch.Tensor | None,
                        sampling_locations: torch.Tensor, attention_weights: torch.Tensor,
                        grads: list[MapGrad] | None = None) -> torch.Tensor:
    """``ms_deform_attn(Linear(weight, bias)(flatten_maps(maps)) viewed as heads, ...)``,
    computed by sampling ``maps`` first and projecting the samples (module docstring).

    maps: list of L (B, C, H_l, W_l); weight (Hh * Dh, C) and bias (Hh * Dh,) of the value
    projection; sampling_locations (B, Nq, Hh, L, P, 2); attention_weights (B, Nq, Hh, L, P)
    -> (B, Nq, Hh * Dh), heads major as in :func:`ms_deform_attn`. ``grads``: the
    :class:`MapGrad` of each map where ``maps`` come from :func:`tap` (same values, fewer
    full-size gradient buffers).
    """
    b, nq, hh, nl, npt, _ = sampling_locations.shape
    if nl != len(maps):
        raise ValueError(f"sampling_locations has {nl} levels, got {len(maps)} maps")
    cin = maps[0].shape[1]
    if weight.shape[1] != cin or weight.shape[0] % hh:
        raise ValueError(f"value projection {tuple(weight.shape)} does not fit {cin} map channels "
                         f"and {hh} heads")
    dh = weight.shape[0] // hh
    # one layout change of the small per-query tensors: (L, B, Hh * Nq, P, ...)
    grids = (2.0 * sampling_locations - 1.0).permute(3, 0, 2, 1, 4, 5).reshape(nl, b, hh * nq, npt, 2)
    attn = attention_weights.permute(3, 0, 2, 1, 4).reshape(nl, b, 1, hh * nq, npt)
    z = None                                        # (B, C, Hh * Nq): weighted raw samples
    u = None                                        # (B, Hh * Nq): their in-range kernel mass
    dense = None                                    # (B, Hh, Nq, Dh): levels projected first
    for lvl, m in enumerate(maps):
        g = grids[lvl].to(m.dtype)
        h, w = int(m.shape[-2]), int(m.shape[-1])
        if project_first(hh, nq, npt, h, w):
            # v = W m + b at every position, sampled per head: (B*Hh, Dh, Nq, P)
            v = F.conv2d(m, weight.view(hh * dh, cin, 1, 1), bias).reshape(b * hh, dh, h, w)
            s = F.grid_sample(v, g.reshape(b * hh, nq, npt, 2), mode="bilinear",
                              padding_mode="zeros", align_corners=False)
            dl = (s * attn[lvl].reshape(b * hh, 1, nq, npt)).sum(-1)             # (B*Hh, Dh, Nq)
            dl = dl.view(b, hh, dh, nq).transpose(2, 3)                          # (B, Hh, Nq, Dh)
            dense = dl if dense is None else dense + dl
            continue
        s = (_Sample.apply(m, g, grads[lvl]) if grads is not None else
             F.grid_sample(m, g, mode="bilinear", padding_mode="zeros", align_corners=False))
        # s: (B, C, Hh * Nq, P)
        zl = (s * attn[lvl]).sum(-1)
        z = zl if z is None else z + zl
        if bias is not None:
            ul = (_in_map_mass(g, h, w) * attn[lvl][:, 0]).sum(-1)               # (B, Hh * Nq)
            u = ul if u is None else u + ul
    out = dense
    if z is not None:
        wh = weight.view(hh, dh, cin)
        sf = torch.matmul(z.view(b, cin, hh, nq).permute(0, 2, 3, 1), wh.transpose(1, 2))
        if u is not None:                                                        # (B,Hh,Nq,Dh)
            sf = sf + u.view(b, hh, nq, 1) * bias.view(1, hh, 1, dh)
        out = sf if out is None else out + sf
    return out.permute(0, 2, 1, 3).reshape(b, nq, hh * dh)


def project_first(heads: int, queries: int, points: int, h: int, w: int) -> bool:
    """Which order :func:`ms_deform_attn_maps` computes a level in (the same value either
    way): sampling the raw ``C``-channel map for every head costs ``Hh * Nq * P * C`` bilinear
    reads (forward and backward), projecting the map first ``H * W * C * C`` multiply-adds (a
    matrix product, far cheaper per operation) and then ``Nq * P * C`` reads. Dense queries
    (BEVFormer's grid of BEV queries into the camera and into the BEV map itself) project
    first; a decoder's few hundred queries into large maps sample first. The rule:
    ``Hh * Nq * P > PROJECT_FIRST_RATIO * H * W``."""
    return heads * queries * points > PROJECT_FIRST_RATIO * h * w


def _in_map_mass(grid: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """``grid_sample`` of an ``h x w`` map of ones at ``grid (..., 2)`` (bilinear, zeros
    padding, ``align_corners=False``): the part of each bilinear kernel inside the map,
    separable into the x and y weights that fall on existing columns and rows."""
    def axis(g, n):
        i = ((g + 1) * n - 1) / 2                   # grid_sample's pixel coordinate
        i0 = torch.floor(i)
        inside0 = ((i0 >= 0) & (i0 < n)).to(g)
        inside1 = ((i0 >= -1) & (i0 < n - 1)).to(g)
        return (i0 + 1 - i) * inside0 + (i - i0) * inside1
    return axis(grid[..., 0], w) * axis(grid[..., 1], h)


def init_circle_offsets(linear: nn.Linear, heads: int, levels: int, points: int) -> None:
    """Zero weight and a bias that puts head h's point p at distance p+1 along angle 2*pi*h/Hh.

    ``linear`` maps a query to ``heads * levels * points * 2`` offsets (in pixels of each level).
    """
    if linear.out_features != heads * levels * points * 2:
        raise ValueError(f"offset layer has {linear.out_features} outputs, expected "
                         f"{heads}*{levels}*{points}*2")
    nn.init.zeros_(linear.weight)
    theta = torch.arange(heads, dtype=torch.float32) * (2.0 * math.pi / heads)
    grid = torch.stack([theta.cos(), theta.sin()], -1)                  # (Hh, 2)
    grid = grid / grid.abs().max(-1, keepdim=True)[0]                   # onto the unit square
    grid = grid.view(heads, 1, 1, 2).repeat(1, levels, points, 1)
    grid = grid * torch.arange(1, points + 1, dtype=torch.float32).view(1, 1, points, 1)
    with torch.no_grad():
        linear.bias.copy_(grid.flatten())


def level_normalizer(spatial_shapes, device=None, dtype=torch.float32) -> torch.Tensor:
    """Omega of Eq. 6: (L, 2) as (W_l, H_l), the divisor turning pixel offsets into [0, 1] units."""
    shapes = _shapes_list(spatial_shapes)
    return torch.tensor([[w, h] for h, w in shapes], device=device, dtype=dtype)


def flatten_maps(maps: list[torch.Tensor]) -> tuple[torch.Tensor, list[tuple[int, int]]]:
    """List of (B, C, H_l, W_l) -> ((B, sum HW, C), [(H_l, W_l), ...])."""
    shapes = [(int(m.shape[-2]), int(m.shape[-1])) for m in maps]
    flat = torch.cat([m.flatten(2).transpose(1, 2) for m in maps], dim=1)
    return flat, shapes
