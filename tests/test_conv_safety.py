"""The native crash on the real frames (t2s.models.conv): oneDNN's strided 1x1 weight-gradient
kernel writes outside its workspace for channels-last inputs with few channels. Every system
keeps clear of it, the way round gives the strided convolution's numbers, computed indices
are checked, and every preset trains on the real frames with every sensor set that includes
the camera (in a subprocess, so a crash is a failed test with its exit code)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from torch import nn

from t2s.config import CONFIG_DIR, load_config, update_config
from t2s.models import build
from t2s.models.backbones import build_camera_encoder
from t2s.models.conv import PointwiseConv2d, check_index, unsafe_strided_pointwise

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}


@pytest.mark.parametrize("hw", [(9, 13), (16, 16), (1, 7)])
def test_pointwise_conv_equals_the_strided_convolution(hw):
    """Same output, input gradient and weight gradient as ``nn.Conv2d(.., 1, stride=2)`` (the
    reference run on contiguous NCHW input, which takes no strided channels-last kernel)."""
    torch.manual_seed(0)
    ref = nn.Conv2d(5, 7, 1, stride=2, bias=True)
    ours = PointwiseConv2d(5, 7, 2, bias=True)
    ours.load_state_dict(ref.state_dict())
    x = torch.randn(2, 5, *hw)
    xr, xo = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    yr, yo = ref(xr), ours(xo.contiguous(memory_format=torch.channels_last))
    assert yr.shape == yo.shape == (2, 7, (hw[0] + 1) // 2, (hw[1] + 1) // 2)
    torch.testing.assert_close(yo, yr)
    g = torch.randn_like(yr)
    yr.backward(g), yo.backward(g)
    torch.testing.assert_close(xo.grad, xr.grad)
    torch.testing.assert_close(ours.weight.grad, ref.weight.grad)
    torch.testing.assert_close(ours.bias.grad, ref.bias.grad)


def test_resnet_downsample_is_safe_and_keeps_torchvision_names():
    enc = build_camera_encoder(depth=18, out_channels=16, num_levels=2, base_channels=8)
    assert unsafe_strided_pointwise(enc) == []
    assert isinstance(enc.backbone.layer2[0].downsample[0], PointwiseConv2d)
    assert "layer2.0.downsample.0.weight" in enc.backbone.state_dict()


def test_unsafe_strided_pointwise_finds_a_plain_strided_1x1():
    m = nn.Sequential(nn.Conv2d(3, 4, 1, stride=2), nn.Conv2d(4, 4, 3, stride=2),
                      nn.Conv2d(4, 4, 1), PointwiseConv2d(4, 4, 2))
    assert unsafe_strided_pointwise(m) == ["0"]


def _system_configs():
    """Every preset and every system of configs/baselines/, at tiny's sizes."""
    out = [("tiny", load_config("tiny")), ("lite", load_config("lite")),
           ("paper", load_config("paper", ["model.text_encoder=small"]))]
    for path in sorted((CONFIG_DIR / "baselines").glob("*.yaml")):
        if path.stem.endswith("_paper"):
            continue
        cfg = load_config("tiny")
        update_config(cfg, {"model": yaml.safe_load(path.read_text())["model"]},
                      source=str(path.name))
        out.append((path.stem, cfg.validate()))
    return out


@pytest.mark.parametrize("name,cfg", _system_configs(), ids=lambda v: v if isinstance(v, str) else "")
def test_no_system_builds_a_strided_1x1_convolution(name, cfg):
    model, _, _ = build(cfg)
    assert unsafe_strided_pointwise(model) == [], name


def test_check_index_names_the_place():
    check_index(torch.tensor([0, 3, 9]), 10, "here")
    check_index(torch.empty(0, dtype=torch.long), 0, "here")
    with pytest.raises(IndexError, match=r"bev_pool.*\[0, 10\).*max 10"):
        check_index(torch.tensor([0, 10]), 10, "bev_pool")
    with pytest.raises(IndexError, match="min -1"):
        check_index(torch.tensor([-1, 2]), 10, "x")


CAMERA_SETS = ["C", "C+R1", "C+L", "C+L+R1"]      # the real example root has R1 only


@pytest.mark.slow
@pytest.mark.parametrize("preset,steps", [("tiny", 20), ("lite", 3)])
def test_presets_train_on_the_real_frames_with_every_camera_set(vod_example, tmp_path,
                                                                preset, steps):
    """The issue's crash: tiny at half scale on the 1936 x 1216 frames died in backward with
    C+L, C+L+R1 and C+R1 (benchmarks/realframes.py repeats each set). (The paper preset's ResNet-101 has no strided
    1x1 with fewer than 64 channels, and one of its steps costs about two minutes here: it is
    covered by test_no_system_builds_a_strided_1x1_convolution.)"""
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "realframes.py"), str(vod_example),
         str(tmp_path), preset, str(steps), *CAMERA_SETS],
        capture_output=True, text=True, env=ENV, timeout=600)
    assert proc.returncode == 0, f"rc {proc.returncode}: {proc.stdout[-1000:]} {proc.stderr[-2000:]}"
    assert [line.split(":")[0] for line in proc.stdout.splitlines() if "steps in" in line] == \
        [f"{preset} {s}" for s in CAMERA_SETS]
