"""Batch norm of pretrained backbones: frozen affine parameters and statistics kept in eval
mode (the ResNets and EfficientNet-Lite share these two helpers)."""
from __future__ import annotations

from torch import nn


def freeze_batch_norm(module: nn.Module) -> None:
    """No gradient for the affine parameters of every BatchNorm2d in ``module``."""
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            for p in m.parameters():
                p.requires_grad_(False)


def batch_norm_eval(module: nn.Module) -> None:
    """Every BatchNorm2d of ``module`` in eval mode (running statistics neither used from
    the batch nor updated); call after ``module.train()``."""
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eval()
