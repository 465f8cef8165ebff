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
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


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
    samples = []
    for lvl, (h, w) in enumerate(shapes):
        # (B, HW, Hh, Dh) -> (B*Hh, Dh, H, W)
        v = per_level[lvl].permute(0, 2, 3, 1).reshape(b * hh, dh, h, w)
        # (B, Nq, Hh, P, 2) -> (B*Hh, Nq, P, 2)
        g = grids[:, :, :, lvl].transpose(1, 2).reshape(b * hh, nq, npt, 2)
        samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros",
                                     align_corners=False))             # (B*Hh, Dh, Nq, P)
    sampled = torch.stack(samples, dim=-2).flatten(-2)                  # (B*Hh, Dh, Nq, L*P)
    w = attention_weights.transpose(1, 2).reshape(b * hh, 1, nq, nl * npt)
    out = (sampled * w).sum(-1)                                         # (B*Hh, Dh, Nq)
    return out.view(b, hh * dh, nq).transpose(1, 2).contiguous()        # (B, Nq, Hh*Dh)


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
