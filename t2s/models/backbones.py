"""Camera encoder: a ResNet-style backbone and an FPN neck, in plain PyTorch.

The paper (Implementation Details) encodes images with ResNet-101 + FPN, as FUTR3D does.
This module rebuilds that pair without torchvision:

* :class:`ResNet` — depth 18/34 (basic blocks) or 50/101 (bottleneck blocks, stride on the
  3x3 conv, the "v1.5" layout of torchvision). Parameter and buffer names follow torchvision's
  ResNet state dict exactly (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer1.0.downsample.0``,
  ...), so a user's ImageNet checkpoint file loads with :meth:`ResNet.load_pretrained`.
  There is no ``fc`` layer: a checkpoint's ``fc.*`` entries are ignored.
* :class:`FPN` — lateral 1x1 convs, a nearest-neighbour top-down pathway, 3x3 output convs,
  and optional extra levels made by stride-2 3x3 convs on the last output (FUTR3D's camera
  neck: ``add_extra_convs='on_output'``, ReLU before every extra conv after the first).
* :func:`build_camera_encoder` — the pair as one module: ``images (B, 3, H, W)`` ->
  list of ``num_levels`` maps ``(B, out_channels, H / s_l, W / s_l)``.

Batch-norm handling (choice): with a pretrained file the paper's recipe (FUTR3D/mmdet) keeps
batch norm frozen (statistics and affine), which is the default here whenever ``pretrained`` is
given; training from scratch (the CPU presets) keeps ordinary batch norm. ``frozen_stages=k``
freezes the stem and ``layer1..layerk`` (parameters and BN statistics).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..io import state_dict_mismatch
from .conv import pointwise_conv
from .efficientnet import build_efficientnet_lite0
from .norm import batch_norm_eval, freeze_batch_norm, init_conv_bn

__all__ = ["BasicBlock", "Bottleneck", "ResNet", "FPN", "CameraEncoder",
           "build_camera_encoder", "RESNET_SPECS", "load_state_dict_file"]


# depth -> (block type, blocks per stage); torchvision's layouts
RESNET_SPECS = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
}


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    # strided 1x1 convolutions go round oneDNN's heap-corrupting kernel (t2s.models.conv)
    return pointwise_conv(cin, cout, stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual; ``expansion = 1`` (ResNet-18/34)."""

    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = _conv3x3(cin, width, stride)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = _conv3x3(width, width)
        self.bn2 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + identity)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (carries the stride), 1x1 expand by 4, residual (ResNet-50/101)."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = _conv1x1(cin, width)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = _conv3x3(width, width, stride)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = _conv1x1(width, width * self.expansion)
        self.bn3 = nn.BatchNorm2d(width * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + identity)


def load_state_dict_file(path: str | Path, option: str) -> dict[str, torch.Tensor]:
    """Read a checkpoint file into a flat ``name -> tensor`` dict.

    Accepts a plain state dict, or one wrapped as ``{"state_dict": ...}`` / ``{"model": ...}``
    (training checkpoints), with an optional ``module.`` prefix (DataParallel), and
    ``.safetensors`` files. ``option`` names the config option the path came from, so that the
    error tells the user what to fix.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{option}: checkpoint file {path} does not exist "
                                f"(weights are never downloaded; give a local file)")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file
        sd = load_file(str(path))
    else:
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - re-raised with the file named
            raise ValueError(f"{option}: cannot read {path} as a PyTorch state dict: {exc}") from exc
    for wrapper in ("state_dict", "model"):
        if isinstance(sd, dict) and wrapper in sd and isinstance(sd[wrapper], dict):
            sd = sd[wrapper]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError(f"{option}: {path} does not hold a state dict of tensors")
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return dict(sd)


class ResNet(nn.Module):
    """ResNet trunk without the classifier, torchvision parameter names.

    Args:
        depth: 18, 34, 50 or 101.
        base_channels: width of the stem and ``layer1`` (64 in torchvision; smaller values
            give a cheaper CPU network that can no longer load ImageNet weights).
        norm_eval: keep every BatchNorm in eval mode (running statistics frozen) in train().
        frozen_bn: ``norm_eval`` plus BN affine parameters not trained.
        frozen_stages: -1 none; 0 the stem; k >= 1 the stem and ``layer1..layerk``.

    ``forward(x (B, 3, H, W)) -> [C2, C3, C4, C5]`` with strides 4, 8, 16, 32 and channels
    ``base * (1, 2, 4, 8) * expansion`` (see :attr:`stage_channels`).
    """

    def __init__(self, depth: int = 50, base_channels: int = 64, norm_eval: bool = False,
                 frozen_bn: bool = False, frozen_stages: int = -1):
        super().__init__()
        if depth not in RESNET_SPECS:
            raise ValueError(f"ResNet depth must be one of {sorted(RESNET_SPECS)}, got {depth}")
        if not -1 <= frozen_stages <= 4:
            raise ValueError(f"frozen_stages must be in -1..4, got {frozen_stages}")
        kind, blocks = RESNET_SPECS[depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.depth, self.base_channels = depth, base_channels
        self.norm_eval = norm_eval or frozen_bn
        self.frozen_bn, self.frozen_stages = frozen_bn, frozen_stages

        self.conv1 = nn.Conv2d(3, base_channels, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(base_channels)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = base_channels
        self.stage_channels: list[int] = []
        for i, n in enumerate(blocks):
            width = base_channels * 2 ** i
            stride = 1 if i == 0 else 2
            layers = []
            for j in range(n):
                down = None
                if j == 0 and (stride != 1 or cin != width * block.expansion):
                    down = nn.Sequential(_conv1x1(cin, width * block.expansion, stride),
                                         nn.BatchNorm2d(width * block.expansion))
                layers.append(block(cin, width, stride if j == 0 else 1, down))
                cin = width * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*layers))
            self.stage_channels.append(cin)
        self._init_weights()
        self._freeze()

    def _init_weights(self) -> None:
        init_conv_bn(self)

    def _frozen_modules(self) -> list[nn.Module]:
        mods: list[nn.Module] = []
        if self.frozen_stages >= 0:
            mods += [self.conv1, self.bn1]
        mods += [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]
        return mods

    def _freeze(self) -> None:
        for m in self._frozen_modules():
            for p in m.parameters():
                p.requires_grad_(False)
        if self.frozen_bn:
            freeze_batch_norm(self)

    def train(self, mode: bool = True) -> "ResNet":
        """Train mode except for frozen stages and (``norm_eval``) every BatchNorm."""
        super().train(mode)
        if mode:
            for m in self._frozen_modules():
                m.eval()
            if self.norm_eval:
                batch_norm_eval(self)
        return self

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # (B, c, H/4, W/4)
        outs = []
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)
            outs.append(x)  # C2..C5: (B, stage_channels[i-1], H / 2^(i+1), W / 2^(i+1))
        return outs

    def load_pretrained(self, path: str | Path, option: str = "camera_pretrained") -> None:
        """Load a torchvision-layout ResNet checkpoint (e.g. an ImageNet ``resnet50-*.pth``).

        Strict on the backbone: every parameter and buffer of this module must be in the file
        with the same shape, and the file may hold nothing else except ``fc.*`` (the
        classifier, ignored). ``num_batches_tracked`` may be absent (old torchvision files).
        Errors name ``option`` and the file.
        """
        sd = load_state_dict_file(path, option)
        own = self.state_dict()
        sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
        parts = state_dict_mismatch(own, sd, lambda k: k.endswith("num_batches_tracked"))
        if parts:
            raise ValueError(
                f"{option}: {path} does not match ResNet-{self.depth} "
                f"(base_channels={self.base_channels}) in torchvision layout: " + "; ".join(parts))
        with torch.no_grad():
            for k, t in own.items():
                if k in sd:
                    t.copy_(sd[k].to(t.dtype))


class FPN(nn.Module):
    """Feature pyramid: lateral 1x1, top-down nearest upsampling + add, 3x3 output convs.

    Args:
        in_channels: channels of the input maps, finest first.
        out_channels: channels of every output level.
        num_outs: number of outputs (>= len(in_channels)); levels beyond the inputs come
            from stride-2 3x3 convs on the previous output (ReLU before all but the first).

    ``forward(list of (B, C_i, H_i, W_i), finest first) -> list of num_outs (B, out, H_l, W_l)``.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int, num_outs: int | None = None):
        super().__init__()
        num_outs = len(in_channels) if num_outs is None else num_outs
        if num_outs < len(in_channels):
            raise ValueError(f"FPN num_outs ({num_outs}) < number of inputs ({len(in_channels)})")
        self.lateral_convs = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.fpn_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1)
                                       for _ in in_channels)
        self.extra_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1)
                                         for _ in range(num_outs - len(in_channels)))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, feats: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        if len(feats) != len(self.lateral_convs):
            raise ValueError(f"FPN expects {len(self.lateral_convs)} maps, got {len(feats)}")
        lat = [conv(f) for conv, f in zip(self.lateral_convs, feats)]  # (B, out, H_i, W_i)
        for i in range(len(lat) - 1, 0, -1):  # top-down: coarse -> fine
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[-2:], mode="nearest")
        outs = [conv(x) for conv, x in zip(self.fpn_convs, lat)]
        for j, conv in enumerate(self.extra_convs):
            outs.append(conv(outs[-1] if j == 0 else F.relu(outs[-1])))
        return outs


class CameraEncoder(nn.Module):
    """ResNet + FPN: ``images (B, 3, H, W) -> list of (B, out_channels, H_l, W_l)``.

    ``strides`` gives each level's stride in pixels (``H_l = ceil(H / stride)`` for sizes that
    are not multiples of the stride).
    """

    def __init__(self, backbone: ResNet, in_stages: Sequence[int], out_channels: int, num_levels: int):
        super().__init__()
        self.backbone, self.in_stages = backbone, tuple(in_stages)
        self.neck = FPN([backbone.stage_channels[s - 2] for s in self.in_stages], out_channels, num_levels)
        self.out_channels, self.num_levels = out_channels, num_levels
        first = 2 ** self.in_stages[0]
        self.strides = [first * 2 ** i for i in range(num_levels)]

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"camera encoder expects images (B, 3, H, W), got {tuple(images.shape)}")
        # channels-last memory through the CNN (faster convolutions on CPU, same values up to
        # float rounding); the maps leave in the usual contiguous NCHW layout
        c = self.backbone(images.contiguous(memory_format=torch.channels_last))  # [C2..C5]
        return [o.contiguous() for o in self.neck([c[s - 2] for s in self.in_stages])]


def build_camera_encoder(depth: int = 50, out_channels: int = 256, num_levels: int = 4,
                         in_stages: Sequence[int] | None = None, pretrained: str | Path | None = None,
                         base_channels: int = 64, frozen_bn: bool | None = None,
                         norm_eval: bool = False, frozen_stages: int = -1,
                         backbone: str = "resnet") -> CameraEncoder:
    """Camera encoder from plain arguments.

    Args:
        depth: ResNet depth (paper: 101).
        out_channels: FPN channels (paper: 256).
        num_levels: number of output maps.
        in_stages: ResNet stages feeding the FPN (2..5 = C2..C5, i.e. layer1..layer4). Default:
            the last ``min(num_levels, 3)`` of (3, 4, 5), so ``num_levels=4`` is FUTR3D's
            C3-C5 plus one extra stride-64 level.
        pretrained: local torchvision-layout checkpoint file (option ``camera_pretrained``).
        frozen_bn: freeze BN statistics and affine; ``None`` = True iff ``pretrained`` is given.
        backbone: ``"resnet"`` (``depth``, ``base_channels``) or ``"efficientnet_lite0"``
            (t2s.models.efficientnet: the same C2..C5 strides into the same FPN; ``pretrained``
            None / ``""`` = the installed weights wheel's ImageNet checkpoint, ``"none"`` = no
            weights; BN frozen iff weights are loaded).
    """
    if backbone not in ("resnet", "efficientnet_lite0"):
        raise ValueError(f"camera backbone {backbone!r} is not one of ['resnet', "
                         f"'efficientnet_lite0'] (model.camera_backbone)")
    if in_stages is None:
        in_stages = (3, 4, 5)[-min(num_levels, 3):]
    in_stages = tuple(in_stages)
    if not in_stages or any(s not in (2, 3, 4, 5) for s in in_stages) or list(in_stages) != sorted(set(in_stages)):
        raise ValueError(f"in_stages must be increasing stages among 2..5, got {in_stages}")
    if num_levels < len(in_stages):
        raise ValueError(f"num_levels ({num_levels}) must be >= len(in_stages) ({len(in_stages)})")
    if backbone == "efficientnet_lite0":
        trunk = build_efficientnet_lite0(pretrained, frozen_bn=frozen_bn, norm_eval=norm_eval,
                                         frozen_stages=frozen_stages)
        return CameraEncoder(trunk, in_stages, out_channels, num_levels)
    if pretrained is not None and str(pretrained).strip().lower() in ("", "none"):
        pretrained = None
    if frozen_bn is None:
        frozen_bn = pretrained is not None
    backbone = ResNet(depth, base_channels=base_channels, norm_eval=norm_eval,
                      frozen_bn=frozen_bn, frozen_stages=frozen_stages)
    if pretrained is not None:
        backbone.load_pretrained(pretrained)
    return CameraEncoder(backbone, in_stages, out_channels, num_levels)
