"""Convolutions that keep clear of a oneDNN kernel that corrupts the heap, and index checks.

**The defect.** On x86 CPUs, PyTorch's oneDNN backend computes the weight gradient of a
*strided 1x1* f32 convolution whose input is channels-last (NHWC) with fewer input channels
than the kernel's channel block (8 on AVX2, 16 on AVX-512) through a "reduce to unit stride"
workspace that it books too small, and writes past it (reported upstream as oneDNN issue
6035, "1x1 convolution backward_weights writes past the rtus workspace (nhwc, IC <
ic_block)"; seen here with torch 2.13.0). The symptom is a crash inside ``loss.backward()``
("corrupted double-linked list", "free(): invalid size", a segfault or a bus error), often in
a later, unrelated kernel. A ResNet's stride-2 1x1 downsample with 8-12 input channels (the
``tiny`` preset's camera at ``camera_base_channels: 8``) running channels-last hits it as
soon as the maps are a few dozen pixels wide: the real 1936 x 1216 frames at half scale.

**The way round.** A 1x1 convolution of stride ``s`` with no padding reads exactly the
pixels ``x[..., ::s, ::s]``; :class:`PointwiseConv2d` subsamples first and convolves with
stride 1, the same numbers and gradients without the strided kernel. It is an
``nn.Conv2d`` (same parameters, state-dict names and ``repr``), so checkpoints load as
before. Every 1x1 convolution with a stride in ``t2s.models`` is built as one;
:func:`unsafe_strided_pointwise` lists any that is not, and tests/test_conv_safety.py
checks every system of the registry with it.

:func:`check_index` is the bounds check at the places where indices into a buffer are
computed (scatter / index_add targets): an index out of range there is a clear error naming
the place, never a write outside the buffer on a device whose kernel does not check.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["PointwiseConv2d", "pointwise_conv", "unsafe_strided_pointwise", "check_index"]


class PointwiseConv2d(nn.Conv2d):
    """``nn.Conv2d(cin, cout, 1, stride)`` computed as a stride-1 1x1 convolution of
    ``x[..., ::sh, ::sw]`` (module docstring): ``(B, Cin, H, W) -> (B, Cout, ceil(H / sh),
    ceil(W / sw))``, the output size of the strided convolution."""

    def __init__(self, in_channels: int, out_channels: int, stride=1, bias: bool = True,
                 groups: int = 1):
        super().__init__(in_channels, out_channels, 1, stride=stride, padding=0, bias=bias,
                         groups=groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        sh, sw = self.stride
        if sh != 1 or sw != 1:
            x = x[..., ::sh, ::sw]                                   # (B, Cin, H', W')
        return F.conv2d(x, self.weight, self.bias, 1, 0, 1, self.groups)


def pointwise_conv(cin: int, cout: int, stride: int = 1, bias: bool = True) -> nn.Conv2d:
    """A 1x1 convolution: :class:`PointwiseConv2d` when strided, a plain ``nn.Conv2d``
    otherwise."""
    if stride == 1:
        return nn.Conv2d(cin, cout, 1, bias=bias)
    return PointwiseConv2d(cin, cout, stride, bias=bias)


def unsafe_strided_pointwise(module: nn.Module) -> list[str]:
    """Names of the submodules of ``module`` that are 1x1 convolutions with a stride and
    would run oneDNN's strided 1x1 kernel (module docstring); empty when none."""
    bad = []
    for name, m in module.named_modules():
        if (isinstance(m, nn.Conv2d) and not isinstance(m, PointwiseConv2d)
                and tuple(m.kernel_size) == (1, 1) and tuple(m.stride) != (1, 1)):
            bad.append(name)
    return bad


def check_index(index: torch.Tensor, size: int, where: str) -> None:
    """Raise ``IndexError`` naming ``where`` unless every entry of ``index`` lies in
    ``[0, size)``. On CPU a min / max over the index (cheap beside the scatter it guards);
    on an accelerator an asynchronous device assert, so no host synchronisation."""
    if index.numel() == 0:
        return
    if index.device.type == "cpu":
        lo, hi = int(index.min()), int(index.max())
        if lo < 0 or hi >= size:
            raise IndexError(f"{where}: computed index out of range [0, {size}): "
                             f"min {lo}, max {hi}")
    else:
        torch._assert_async(((index >= 0) & (index < size)).all(),
                            f"{where}: computed index out of range [0, {size})")
