"""Batch norm of the camera CNNs: the initialisation of convolutions and batch norm, frozen
affine parameters and statistics kept in eval mode (the ResNets and EfficientNet-Lite share
these helpers)."""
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


def init_conv_bn(module: nn.Module) -> None:
    """Kaiming-normal (fan out, ReLU) convolutions, batch norm at weight 1 and bias 0."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
