"""Box code of the regression head (torch).

A LiDAR box is ``(..., 7) [x, y, z, l, w, h, yaw]`` (``t2s.geometry``: centre, length along the
heading, width across it, height, yaw counter-clockwise about +z).  The head regresses the
8-number code of the paper's Training Objectives (yaw as ``[sin, cos]`` to remove the 2*pi
discontinuity before the L1 loss)::

    code = [x, y, z, log w, log h, log l, sin yaw, cos yaw]      (..., 8)

The centre stays in metres (LiDAR frame).  Both functions accept any leading dimensions and
are differentiable.
"""
from __future__ import annotations

import torch

__all__ = ["CODE_SIZE", "encode_boxes", "decode_boxes", "safe_atan2"]

CODE_SIZE = 8
# Sizes below this are clamped before the log (a zero-sized target would give -inf).
MIN_SIZE = 1e-6
# Log-sizes are clamped into this range on decoding so that exp() never overflows
# (exp(20) m is far beyond any real object; gradients vanish only outside the range).
LOG_SIZE_RANGE = (-20.0, 20.0)
# Below this squared norm of (sin, cos) the heading is undefined: yaw 0 with zero gradient.
_ATAN2_EPS2 = 1e-12


def _check_last(t: torch.Tensor, n: int, name: str) -> None:
    if t.shape[-1] != n:
        raise ValueError(f"{name}: expected last dimension {n}, got shape {tuple(t.shape)}")


def encode_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """``(..., 7) [x y z l w h yaw]`` -> ``(..., 8) [x y z log w, log h, log l, sin, cos]``.

    Sizes are clamped to at least ``MIN_SIZE`` before the logarithm.
    """
    boxes = torch.as_tensor(boxes)
    _check_last(boxes, 7, "encode_boxes")
    if not boxes.is_floating_point():
        boxes = boxes.float()
    l, w, h = (boxes[..., i].clamp_min(MIN_SIZE) for i in (3, 4, 5))
    yaw = boxes[..., 6]
    return torch.stack([boxes[..., 0], boxes[..., 1], boxes[..., 2],
                        w.log(), h.log(), l.log(), yaw.sin(), yaw.cos()], dim=-1)


def safe_atan2(s: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """``atan2(s, c)`` with a finite gradient everywhere.

    Where ``s**2 + c**2 < 1e-12`` (a zero-initialised head predicts ``sin = cos = 0``) the
    angle is undefined; there it is 0 and its gradient is 0 instead of NaN.
    """
    ok = (s * s + c * c) > _ATAN2_EPS2
    return torch.atan2(torch.where(ok, s, torch.zeros_like(s)),
                       torch.where(ok, c, torch.ones_like(c)))


def decode_boxes(code: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`encode_boxes`: ``(..., 8)`` -> ``(..., 7) [x y z l w h yaw]``.

    ``yaw = atan2(sin, cos)`` in (-pi, pi] (the pair need not be unit length); log-sizes are
    clamped to ``LOG_SIZE_RANGE`` before ``exp``.
    """
    code = torch.as_tensor(code)
    _check_last(code, CODE_SIZE, "decode_boxes")
    lw, lh, ll = (code[..., i].clamp(*LOG_SIZE_RANGE) for i in (3, 4, 5))
    yaw = safe_atan2(code[..., 6], code[..., 7])
    return torch.stack([code[..., 0], code[..., 1], code[..., 2],
                        ll.exp(), lw.exp(), lh.exp(), yaw], dim=-1)
