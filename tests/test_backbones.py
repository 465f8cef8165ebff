"""Camera encoder: torchvision-layout ResNet, checkpoint loading, FPN, freezing."""
from __future__ import annotations

import pytest
import torch

from t2s.models.backbones import FPN, ResNet, build_camera_encoder

torch.set_num_threads(1)

# torchvision's resnet18 layout, written out: (conv name, weight shape) and (BN name, channels).
R18_CONVS = [
    ("conv1", (64, 3, 7, 7)),
    ("layer1.0.conv1", (64, 64, 3, 3)), ("layer1.0.conv2", (64, 64, 3, 3)),
    ("layer1.1.conv1", (64, 64, 3, 3)), ("layer1.1.conv2", (64, 64, 3, 3)),
    ("layer2.0.conv1", (128, 64, 3, 3)), ("layer2.0.conv2", (128, 128, 3, 3)),
    ("layer2.0.downsample.0", (128, 64, 1, 1)),
    ("layer2.1.conv1", (128, 128, 3, 3)), ("layer2.1.conv2", (128, 128, 3, 3)),
    ("layer3.0.conv1", (256, 128, 3, 3)), ("layer3.0.conv2", (256, 256, 3, 3)),
    ("layer3.0.downsample.0", (256, 128, 1, 1)),
    ("layer3.1.conv1", (256, 256, 3, 3)), ("layer3.1.conv2", (256, 256, 3, 3)),
    ("layer4.0.conv1", (512, 256, 3, 3)), ("layer4.0.conv2", (512, 512, 3, 3)),
    ("layer4.0.downsample.0", (512, 256, 1, 1)),
    ("layer4.1.conv1", (512, 512, 3, 3)), ("layer4.1.conv2", (512, 512, 3, 3)),
]
R18_BNS = [
    ("bn1", 64),
    ("layer1.0.bn1", 64), ("layer1.0.bn2", 64), ("layer1.1.bn1", 64), ("layer1.1.bn2", 64),
    ("layer2.0.bn1", 128), ("layer2.0.bn2", 128), ("layer2.0.downsample.1", 128),
    ("layer2.1.bn1", 128), ("layer2.1.bn2", 128),
    ("layer3.0.bn1", 256), ("layer3.0.bn2", 256), ("layer3.0.downsample.1", 256),
    ("layer3.1.bn1", 256), ("layer3.1.bn2", 256),
    ("layer4.0.bn1", 512), ("layer4.0.bn2", 512), ("layer4.0.downsample.1", 512),
    ("layer4.1.bn1", 512), ("layer4.1.bn2", 512),
]


def _expected_r18() -> dict[str, tuple]:
    exp = {f"{n}.weight": s for n, s in R18_CONVS}
    for n, c in R18_BNS:
        exp.update({f"{n}.weight": (c,), f"{n}.bias": (c,), f"{n}.running_mean": (c,),
                    f"{n}.running_var": (c,), f"{n}.num_batches_tracked": ()})
    return exp


def test_resnet18_keys_and_shapes_match_torchvision_layout():
    sd = ResNet(18).state_dict()
    assert {k: tuple(v.shape) for k, v in sd.items()} == _expected_r18()


@pytest.mark.parametrize("depth,params", [(18, 11_176_512), (34, 21_284_672), (50, 23_508_032),
                                          (101, 42_500_160)])
def test_parameter_counts_equal_torchvision_without_fc(depth, params):
    # torchvision's published totals minus the 1000-way fc (512*1000+1000 or 2048*1000+1000)
    assert sum(p.numel() for p in ResNet(depth).parameters()) == params


def test_bottleneck_layout_stride_on_3x3():
    m = ResNet(50)
    shapes = {k: tuple(v.shape) for k, v in m.state_dict().items()}
    assert shapes["layer2.0.conv1.weight"] == (128, 256, 1, 1)
    assert shapes["layer2.0.conv2.weight"] == (128, 128, 3, 3)
    assert shapes["layer2.0.conv3.weight"] == (512, 128, 1, 1)
    assert shapes["layer2.0.downsample.0.weight"] == (512, 256, 1, 1)
    assert shapes["layer1.0.downsample.0.weight"] == (256, 64, 1, 1)
    assert m.layer2[0].conv1.stride == (1, 1) and m.layer2[0].conv2.stride == (2, 2)
    assert m.stage_channels == [256, 512, 1024, 2048]


def test_bad_depth():
    with pytest.raises(ValueError, match="depth"):
        ResNet(42)


def _randomised(m: ResNet) -> ResNet:
    with torch.no_grad():
        for k, t in m.state_dict().items():
            if t.is_floating_point():
                t.copy_(torch.rand_like(t) + 0.5 if "running_var" in k else torch.randn_like(t) * 0.05)
    return m


def test_checkpoint_round_trip_through_load_pretrained(tmp_path):
    src = _randomised(ResNet(18))
    sd = dict(src.state_dict())
    sd["fc.weight"], sd["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)  # ignored
    path = tmp_path / "resnet18.pth"
    torch.save(sd, path)
    dst = ResNet(18)
    dst.load_pretrained(path)
    for k, v in src.state_dict().items():
        assert torch.equal(dst.state_dict()[k], v), k
    x = torch.randn(1, 3, 64, 64)
    out_a, out_b = src.eval()(x), dst.eval()(x)
    assert all(torch.equal(a, b) for a, b in zip(out_a, out_b))


def test_old_style_and_wrapped_checkpoints_load(tmp_path):
    src = _randomised(ResNet(18))
    # old torchvision files have no num_batches_tracked; training checkpoints wrap + prefix
    sd = {f"module.{k}": v for k, v in src.state_dict().items() if not k.endswith("num_batches_tracked")}
    path = tmp_path / "ckpt.pth"
    torch.save({"state_dict": sd, "epoch": 3}, path)
    dst = ResNet(18)
    dst.load_pretrained(path)
    assert torch.equal(dst.layer3[1].bn2.running_var, src.layer3[1].bn2.running_var)


def test_load_pretrained_errors_name_option_and_file(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match="camera_pretrained.*nope.pth"):
        build_camera_encoder(18, 32, 4, pretrained=missing)
    path = tmp_path / "r18.pth"
    torch.save(ResNet(18).state_dict(), path)
    with pytest.raises(ValueError, match=r"camera_pretrained: .*r18.pth.*ResNet-50.*missing"):
        ResNet(50).load_pretrained(path)
    sd = ResNet(18).state_dict()
    sd["layer5.0.conv1.weight"] = torch.zeros(1)
    torch.save(sd, path)
    with pytest.raises(ValueError, match="unexpected"):
        ResNet(18).load_pretrained(path)
    sd = ResNet(18).state_dict()
    sd["conv1.weight"] = torch.zeros(64, 3, 3, 3)
    torch.save(sd, path)
    with pytest.raises(ValueError, match="shape mismatch"):
        ResNet(18).load_pretrained(path)
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pth"):
        ResNet(18).load_pretrained(tmp_path / "junk.pth")


def test_build_with_pretrained_loads_and_freezes_bn(tmp_path):
    src = _randomised(ResNet(18))
    path = tmp_path / "r18.pth"
    torch.save(src.state_dict(), path)
    enc = build_camera_encoder(18, 32, 4, pretrained=path)
    assert torch.equal(enc.backbone.layer4[1].conv2.weight, src.layer4[1].conv2.weight)
    assert enc.backbone.frozen_bn and not enc.backbone.bn1.weight.requires_grad
    assert not build_camera_encoder(18, 32, 4).backbone.frozen_bn  # from scratch: ordinary BN


@pytest.mark.parametrize("hw", [(64, 96), (70, 100)])
def test_camera_encoder_level_shapes(hw):
    enc = build_camera_encoder(18, 32, 4, base_channels=16)
    assert enc.strides == [8, 16, 32, 64]
    feats = enc(torch.randn(2, 3, *hw))
    H, W = hw
    exp, h, w = [], H, W
    for _ in range(3):  # stem conv, maxpool, layer2: each stride-2 step rounds up
        h, w = -(-h // 2), -(-w // 2)
    for _ in range(4):  # C3, C4, C5, extra level
        exp.append((h, w))
        h, w = -(-h // 2), -(-w // 2)
    assert [tuple(f.shape) for f in feats] == [(2, 32, a, b) for a, b in exp]


def test_camera_encoder_stage_choice_and_errors():
    enc = build_camera_encoder(34, 16, 2, base_channels=8)
    assert enc.in_stages == (4, 5) and enc.strides == [16, 32]
    assert [tuple(f.shape[-2:]) for f in enc(torch.randn(1, 3, 64, 64))] == [(4, 4), (2, 2)]
    with pytest.raises(ValueError, match="num_levels"):
        build_camera_encoder(18, 16, 2, in_stages=(3, 4, 5))
    with pytest.raises(ValueError, match="images"):
        enc(torch.randn(1, 64, 64))


def test_fpn_top_down_flow():
    fpn = FPN([8, 16, 32], 8, num_outs=4)
    feats = [torch.randn(1, 8, 16, 16), torch.randn(1, 16, 8, 8), torch.randn(1, 32, 4, 4)]
    out = fpn(feats)
    assert [tuple(o.shape) for o in out] == [(1, 8, 16, 16), (1, 8, 8, 8), (1, 8, 4, 4), (1, 8, 2, 2)]
    # coarse input reaches the finest output (top-down); fine input never reaches coarser ones
    alt = fpn([feats[0], feats[1], feats[2] + 1.0])
    assert not torch.allclose(alt[0], out[0])
    alt = fpn([feats[0] + 1.0, feats[1], feats[2]])
    assert torch.equal(alt[1], out[1]) and torch.equal(alt[2], out[2]) and torch.equal(alt[3], out[3])


def test_frozen_stages_and_norm_eval():
    m = ResNet(18, base_channels=8, frozen_stages=2)
    frozen = [n for n, p in m.named_parameters() if not p.requires_grad]
    assert frozen and all(n.startswith(("conv1", "bn1", "layer1", "layer2")) for n in frozen)
    assert all(p.requires_grad for n, p in m.named_parameters() if n.startswith(("layer3", "layer4")))
    m.train()
    before_l1 = m.layer1[0].bn1.running_mean.clone()
    before_l3 = m.layer3[0].bn1.running_mean.clone()
    m(torch.randn(2, 3, 32, 32))
    assert torch.equal(m.layer1[0].bn1.running_mean, before_l1)  # frozen stage: stats kept
    assert not torch.equal(m.layer3[0].bn1.running_mean, before_l3)  # trained stage: updated

    m = ResNet(18, base_channels=8, frozen_bn=True).train()
    stats = {k: v.clone() for k, v in m.state_dict().items() if "running" in k}
    m(torch.randn(2, 3, 32, 32))
    assert all(torch.equal(m.state_dict()[k], v) for k, v in stats.items())
    assert not any(p.requires_grad for n, p in m.named_parameters() if ".bn" in n or n.startswith("bn1"))
    assert m.layer1[0].conv1.weight.requires_grad


def test_gradients_reach_backbone_and_neck():
    enc = build_camera_encoder(18, 8, 3, base_channels=8)
    sum(f.sum() for f in enc(torch.randn(2, 3, 32, 32))).backward()
    no_grad = [n for n, p in enc.named_parameters() if p.grad is None]
    assert no_grad == []
