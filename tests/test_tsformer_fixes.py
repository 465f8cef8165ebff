"""The TSFormer fixes: the GIoU term no longer turns the yaw (``train.loss.giou_yaw``), the
box head starts at a unit (sin, cos) (``model.box_init``), the sampled features of each
modality are normalised before the fusion (``model.modality_norm``), LRPS's optional routed
start (``lrps:routed_init``), Eq. 10 as written (``topk_mode=literal``), and stored runs that
predate the options keep meaning what they meant (t2s.config.LEGACY_DEFAULTS)."""
from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from t2s.config import Config, config_from_dict, load_config
from t2s.models import build
from t2s.models.box_coder import encode_boxes
from t2s.models.decoder import CrossStage
from t2s.models.fusion import SPMA
from t2s.models.heads import LayerHeads
from t2s.models.iou3d import giou3d
from t2s.models.losses import GroundingCriterion, giou_boxes
from t2s.models.samplers import LRPS, SamplerContext
from t2s.models.text import TextFeatures

CAR = torch.tensor([[10.0, 2.0, -1.0, 4.75, 1.85, 1.6, 0.3]])


def _giou_grad(yaw_mode: str, code: torch.Tensor) -> torch.Tensor:
    code = code.clone().requires_grad_(True)
    (1 - giou3d(giou_boxes(code, CAR, yaw_mode), CAR, aligned=True)).sum().backward()
    return code.grad[0]


def test_giou_gradient_reaches_the_angle_only_when_free():
    """A car predicted at the right place and size but with (sin, cos) near the origin: the
    free GIoU's gradient on (sin, cos) is huge (1 / |(sin, cos)|); detached or at the
    target's yaw it is exactly zero, and the size and centre still get their gradient."""
    code = encode_boxes(CAR.clone())
    code[0, 3:6] += 0.2                                             # sizes off: a gradient
    code[0, 6:] = torch.tensor([0.0005, 0.0008])                   # |(sin, cos)| ~ 0.001
    free = _giou_grad("free", code)
    assert free[6:].abs().max() > 10.0                             # far above L1's 0.25
    for mode in ("detach", "target"):
        g = _giou_grad(mode, code)
        assert torch.equal(g[6:], torch.zeros(2))
        assert g[3:6].abs().max() > 1e-3


def test_giou_boxes_yaw_modes():
    code = encode_boxes(torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 1.0]]))
    tgt = torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, -0.5]])
    assert giou_boxes(code, tgt, "free")[0, 6].item() == pytest.approx(1.0, abs=1e-6)
    assert giou_boxes(code, tgt, "detach")[0, 6].item() == pytest.approx(1.0, abs=1e-6)
    assert giou_boxes(code, tgt, "target")[0, 6].item() == pytest.approx(-0.5)
    with pytest.raises(ValueError, match="giou_yaw"):
        GroundingCriterion(giou_yaw="sometimes")


def test_the_criterion_reads_giou_yaw_from_the_config():
    _, crit, _ = build(load_config("tiny"))
    assert crit.giou_yaw == "detach"
    _, crit, _ = build(load_config("tiny", ["train.loss.giou_yaw=free"]))
    assert crit.giou_yaw == "free"


def test_the_box_head_starts_at_unit_cos():
    torch.manual_seed(0)
    q = torch.randn(2, 5, 16)
    _, box, _ = LayerHeads(16, 3, box_init="unit_cos")(q)
    assert torch.equal(box[..., 6], torch.zeros(2, 5)) and torch.equal(box[..., 7], torch.ones(2, 5))
    _, box, _ = LayerHeads(16, 3, box_init="zero")(q)
    assert torch.equal(box, torch.zeros(2, 5, 8))


class _FixedSampler(nn.Module):
    def __init__(self, outs):
        super().__init__()
        self.outs = outs

    def forward(self, query, ref, ctx):
        return self.outs, {}


class _Inputs(nn.Module):
    """A 'fusion' that hands back what it got (to read what CrossStage passes on)."""
    seen = None
    modalities = ("camera", "lidar", "radar")

    def forward(self, outs, text, query):
        _Inputs.seen = outs
        return sum(outs.values()), {"gates": None}


def test_modality_norm_makes_the_modalities_commensurate_and_keeps_zero_rows():
    torch.manual_seed(0)
    cam = 300.0 * torch.randn(2, 4, 8)
    cam[1, 2] = 0.0                                          # a query outside the image
    outs = {"camera": cam, "lidar": 4.0 * torch.randn(2, 4, 8), "radar": 0.5 * torch.randn(2, 4, 8)}
    stage = CrossStage(8, 0.0, _FixedSampler(outs), _Inputs(), ("camera", "lidar", "radar"), "layer")
    stage(torch.zeros(2, 4, 8), torch.zeros(2, 4, 8), None, SamplerContext({}, torch.zeros(6)), None)
    seen = _Inputs.seen
    mags = {m: float(o.detach().abs().mean()) for m, o in seen.items()}
    assert max(mags.values()) / min(mags.values()) < 1.5, mags
    assert torch.equal(seen["camera"][1, 2], torch.zeros(8))
    rest = seen["camera"].clone()
    rest[1, 2] = 1.0
    assert torch.allclose(rest.pow(2).mean(-1)[torch.arange(2) != 1], torch.ones(1, 4), atol=1e-3)
    plain = CrossStage(8, 0.0, _FixedSampler(outs), _Inputs(), ("camera", "lidar", "radar"), "none")
    plain(torch.zeros(2, 4, 8), torch.zeros(2, 4, 8), None, SamplerContext({}, torch.zeros(6)), None)
    assert _Inputs.seen["camera"] is cam
    with pytest.raises(ValueError, match="modality_norm"):
        CrossStage(8, 0.0, _FixedSampler(outs), _Inputs(), ("camera",), "batch")


def test_every_decoder_layer_of_the_model_has_one_norm_per_modality():
    model, _, _ = build(load_config("tiny", ["model.sensors=C+L+R5"]))
    stages = [m for m in model.modules() if isinstance(m, CrossStage)]
    assert stages and all(sorted(s.modality_norm) == ["camera", "lidar", "radar"] for s in stages)
    model, _, _ = build(load_config("tiny", ["model.modality_norm=none"]))
    assert all(m.modality_norm is None for m in model.modules() if isinstance(m, CrossStage))
    with pytest.raises(Exception, match="modality_norm"):
        load_config("tiny", ["model.modality_norm=batch"])


def test_eq10_literal_masking_is_z_times_the_mask():
    """The paper's z' = z * m_topk: a masked logit becomes 0 and stays in the softmax."""
    spma = SPMA(("camera", "lidar", "radar"), 8, 2, 16, 0.0, topk=2, topk_mode="literal")
    z = torch.tensor([[2.0, -1.0, -3.0]])                       # Top-2: camera, lidar
    got = spma.arbitrate(z, torch.tensor([True, True, True]))
    e = [math.exp(2.0), math.exp(-1.0), math.exp(0.0)]           # radar's logit -> 0
    assert got[0].tolist() == pytest.approx([v / sum(e) for v in e])
    spma.topk_mode = "exclude"
    got = spma.arbitrate(z, torch.tensor([True, True, True]))
    e = [math.exp(2.0), math.exp(-1.0)]
    assert got[0].tolist() == pytest.approx([e[0] / sum(e), e[1] / sum(e), 0.0])


def _lrps_text_grads(routed: bool) -> float:
    torch.manual_seed(0)
    lrps = LRPS(("lidar",), 16, 2, 2, {"lidar": 1}, text_hidden=8, routed_init=routed)
    ctx = SamplerContext({"lidar": [torch.randn(1, 16, 6, 6)]}, torch.tensor([0, -5, -3, 10, 5, 2.0]),
                         text_global=torch.randn(1, 16))
    outs, _ = lrps(torch.randn(1, 3, 16), torch.rand(1, 3, 3), ctx)
    outs["lidar"].pow(2).sum().backward()
    return sum(float(p.grad.abs().sum()) for p in [*lrps.phi.parameters(), lrps.tau])


def test_lrps_modulation_is_inert_at_the_start_unless_routed_init():
    """Eq. 5 literally: A_m starts at zero, so A_m * G_m gives phi_m and tau_m no gradient at
    step 0; ``lrps:routed_init`` starts A_m's bias off zero and the text routes at once."""
    assert _lrps_text_grads(False) == 0.0
    assert _lrps_text_grads(True) > 0.0
    model, _, _ = build(load_config("tiny", ["model.sampler=lrps:routed_init"]))
    assert any(isinstance(m, LRPS) for m in model.modules())


def test_stored_configs_without_the_options_keep_their_old_meaning():
    new = load_config("tiny").to_dict()
    old = load_config("tiny").to_dict()
    del old["model"]["modality_norm"], old["model"]["box_init"], old["train"]["loss"]["giou_yaw"]
    cfg = config_from_dict(old)
    assert (cfg.model.modality_norm, cfg.model.box_init, cfg.train.loss.giou_yaw) == \
        ("none", "zero", "free")
    cfg = config_from_dict(new)
    assert (cfg.model.modality_norm, cfg.model.box_init, cfg.train.loss.giou_yaw) == \
        ("layer", "unit_cos", "detach")
    assert "giou_yaw" not in old["train"]["loss"]                 # the caller's dict untouched
    assert Config.from_dict(old).model.modality_norm == "layer"   # presets: the new defaults


def test_an_old_model_loads_into_the_old_architecture(tmp_path):
    """A state dict of the earlier decoder (no modality norms) loads strictly into the model
    its stored config builds."""
    old_cfg = load_config("tiny", ["model.modality_norm=none", "model.box_init=zero",
                                   "train.loss.giou_yaw=free"])
    model, _, _ = build(old_cfg)
    stored = old_cfg.to_dict()
    del stored["model"]["modality_norm"], stored["model"]["box_init"]
    again, _, _ = build(config_from_dict(stored))
    again.load_state_dict(model.state_dict(), strict=True)
