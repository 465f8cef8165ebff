"""LRPS (Eq. 1-7), the other samplers, SPMA (Eq. 8-17) and the other fusions, on tiny tensors."""
from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import pytest
import torch

from t2s.models.decoder import CrossStage
from t2s.models.deform_attn import ms_deform_attn
from t2s.models.config import ModelConfig
from t2s.models.fusion import FUSIONS, build_fusion, check_fusion
from t2s.models.samplers import SAMPLERS, SamplerContext, build_sampler, project_to_image

MODS = ("camera", "lidar", "radar")
SUBSETS = [s for r in (1, 2, 3) for s in itertools.combinations(MODS, r)]
PC_RANGE = torch.tensor([0.0, -25.6, -3.0, 51.2, 25.6, 2.0])
SAMPLER_SPECS = ["lrps", "lrps:no_modulation", "lrps:shared_projection",
                 "lrps:fixed_temperature", "lrps:modulation_after_softmax", "mafs", "detr3d"]
#: (fusion name, its options: SPMA's are the model fields gate, topk, topk_mode, text_ca, ...)
FUSION_SPECS = [("spma", {}), ("spma", {"gate": "uniform"}), ("spma", {"gate": "per_query"}),
                ("spma", {"text_ca": False}), ("spma", {"topk": 1}), ("spma", {"topk": 0}),
                ("spma", {"topk_mode": "literal"}), ("spma", {"text_ca_residual": False}),
                ("sum", {}), ("concat_mlp", {}), ("cross_attention", {}), ("gmu", {}), ("se", {})]
LEVELS = {"camera": 2, "lidar": 2, "radar": 1}


def fusion(name, mods=MODS, **options):
    return build_fusion(name, mods, 16, 4, 32, 0.0, **options)


def camera_matrix(h, w, batch):
    """A pinhole looking along LiDAR +x (u = w/2 - (w/2) y/x, v = h/2 - (h/2) z/x)."""
    p = torch.tensor([[w / 2, -w / 2, 0, 0], [h / 2, 0, -h / 2, 0], [1.0, 0, 0, 0], [0, 0, 0, 1]])
    return p[None].repeat(batch, 1, 1)


def make_ctx(mods, dim=16, b=2, seed=0, text_global=None):
    g = torch.Generator().manual_seed(seed)
    shapes = {"camera": [(8, 12), (4, 6)], "lidar": [(10, 10), (5, 5)], "radar": [(12, 12)]}
    feats = {m: [torch.randn(b, dim, h, w, generator=g) for h, w in shapes[m]] for m in mods}
    tg = torch.randn(b, dim, generator=g) if text_global is None else text_global
    return SamplerContext(feats=feats, pc_range=PC_RANGE, text_global=tg,
                          lidar2img=camera_matrix(32, 48, b), image_hw=(32, 48))


def make_text(dim=16, b=2, lt=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    pad = torch.zeros(b, lt, dtype=torch.bool)
    pad[1, 3:] = True
    return SimpleNamespace(tokens=torch.randn(b, lt, dim, generator=g), pad_mask=pad,
                           global_=torch.randn(b, dim, generator=g))


def test_registries_and_spec_errors():
    assert SAMPLERS.names() == ["detr3d", "lrps", "mafs"]
    assert FUSIONS.names() == ["concat_mlp", "cross_attention", "gmu", "se", "spma", "sum"]
    assert SAMPLERS.parse("lrps:shared_projection,fixed_temperature") == \
        ("lrps", {"shared_projection": True, "fixed_temperature": True})
    with pytest.raises(ValueError, match="unknown sampler 'lrpz'"):
        SAMPLERS.parse("lrpz")
    with pytest.raises(ValueError, match="unknown option"):
        SAMPLERS.parse("lrps:no_modulaton")
    with pytest.raises(ValueError, match="are not flags"):
        SAMPLERS.parse("lrps:no_modulation=off")
    with pytest.raises(ValueError, match="gate must be one of"):
        fusion("spma", gate="perquery")
    with pytest.raises(ValueError, match="topk must be"):
        fusion("spma", topk="two")
    with pytest.raises(TypeError):
        fusion("sum", gate="uniform")
    assert check_fusion("spma") == "spma" and fusion("spma").topk == 2


def test_fusion_options_have_one_home_and_one_name():
    """SPMA is built with the model fields of its options' names; the earlier spelling inside
    the fusion string is a one-line error giving the fields to write instead."""
    assert FUSIONS.entry("spma").options == ("gate", "topk", "topk_mode", "text_ca",
                                              "text_ca_residual")
    fields = {f for f in ModelConfig.__dataclass_fields__}
    assert set(FUSIONS.entry("spma").options) <= fields
    assert set(SAMPLERS.entry("lrps").options) <= fields
    cfg = ModelConfig(gate="uniform", topk=0, text_ca_residual=False)
    f = fusion("spma", **FUSIONS.options_of("spma", cfg))
    assert (f.gate, f.topk, f.text_ca_residual) == ("uniform", 0, False)
    for spec, new in [("spma:gate=uniform,topk=off", "model.fusion=spma model.gate=uniform "
                                                     "model.topk=0"),
                      ("spma:ca_residual=off", "model.fusion=spma model.text_ca_residual=false"),
                      ("spma:text_ca", "model.fusion=spma model.text_ca=true")]:
        with pytest.raises(ValueError) as e:
            check_fusion(spec)
        assert str(e.value).endswith("write " + new) and "\n" not in str(e.value)
        with pytest.raises(ValueError, match="model.fusion: fusion .* write " + new):
            ModelConfig(fusion=spec).validate()
    with pytest.raises(ValueError, match="'gate' is not an option of sum"):
        check_fusion("sum:gate=uniform")


# -- LRPS: Eq. 1-7 by hand ------------------------------------------------------------------
def tiny_lrps(**flags):
    """dim 2, one head, one level, two points, hand-set weights."""
    torch.manual_seed(0)
    s = build_sampler("lrps" + (":" + ",".join(flags) if flags else ""), ("lidar",), dim=2,
                      heads=1, points=2, levels={"lidar": 1}, text_hidden=2)
    br = s.branches["lidar"]
    with torch.no_grad():
        for lin in (br.value_proj, br.out_proj):
            lin.weight.copy_(torch.eye(2))
            lin.bias.zero_()
        br.offsets.weight.zero_()
        br.offsets.bias.copy_(torch.tensor([0.0, 0.0, 1.0, 0.0]))   # point 1: one pixel to +x
        br.weights.weight.zero_()
        br.weights.bias.copy_(torch.tensor([1.0, 2.0]))              # A = [1, 2]
        if "no_modulation" not in flags:
            phi = s.phi["shared" if "shared_projection" in flags else "lidar"]
            phi[0].weight.copy_(torch.eye(2))
            phi[0].bias.zero_()
            phi[2].weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 2.0]]))
            phi[2].bias.copy_(torch.tensor([0.5, 0.0]))
            s.tau.fill_(0.5)
    value = torch.tensor([[[1.0, 2.0], [3.0, 4.0]], [[10.0, 20.0], [30.0, 40.0]]])  # (C, H, W)
    ctx = SamplerContext(feats={"lidar": [value[None]]}, pc_range=PC_RANGE,
                         text_global=torch.tensor([[1.0, -1.0]]))
    query = torch.tensor([[[2.0, 3.0]]])                 # (B=1, Nq=1, C=2)
    ref = torch.tensor([[[0.25, 0.25, 0.5]]])            # centre of BEV pixel (row 0, col 0)
    return s, query, ref, ctx, value


def test_lrps_gate_and_modulated_softmax_by_hand():
    s, query, ref, ctx, value = tiny_lrps()
    outs, info = s(query, ref, ctx)
    # Eq. 1: t_m = W2 relu(W1 t) + b2 = [[1,0],[0,2]] @ [1, 0] + [0.5, 0] = [1.5, 0]
    # Eq. 2: D = 2 * 1.5 + 3 * 0 = 3;  Eq. 3: G = sigmoid(0.5 * 3)
    g = 1.0 / (1.0 + math.exp(-1.5))
    assert info["lidar"]["gate"].item() == pytest.approx(g, abs=1e-6)
    # Eq. 5: softmax([1, 2] * G)
    e0, e1 = math.exp(1.0 * g), math.exp(2.0 * g)
    w = [e0 / (e0 + e1), e1 / (e0 + e1)]
    assert info["lidar"]["weights"].flatten().tolist() == pytest.approx(w, abs=1e-6)
    # Eq. 6: S = R + Delta / (W, H) = (0.25, 0.25) and (0.25 + 1/2, 0.25)
    locs = info["lidar"]["locations"].flatten()
    assert locs.tolist() == pytest.approx([0.25, 0.25, 0.75, 0.25])
    # Eq. 7: pixel centres read exactly: w0 * v[:, 0, 0] + w1 * v[:, 0, 1]
    expect = w[0] * value[:, 0, 0] + w[1] * value[:, 0, 1]
    torch.testing.assert_close(outs["lidar"][0, 0], expect)


def test_lrps_variants_by_hand():
    g = 1.0 / (1.0 + math.exp(-1.5))
    s, query, ref, ctx, _ = tiny_lrps(modulation_after_softmax=True)
    _, info = s(query, ref, ctx)
    sm = [math.exp(1) / (math.exp(1) + math.exp(2)), math.exp(2) / (math.exp(1) + math.exp(2))]
    assert info["lidar"]["weights"].flatten().tolist() == pytest.approx([g * v for v in sm], abs=1e-6)
    s, query, ref, ctx, _ = tiny_lrps(fixed_temperature=True)
    assert not s.tau.requires_grad and "tau" not in dict(s.named_parameters())
    s, query, ref, ctx, _ = tiny_lrps(shared_projection=True)
    assert list(s.phi) == ["shared"]
    s, query, ref, ctx, _ = tiny_lrps(no_modulation=True)
    _, info = s(query, ref, ctx)
    assert info["lidar"]["gate"] is None
    assert info["lidar"]["weights"].flatten().tolist() == pytest.approx(sm, abs=1e-6)


def test_lrps_without_modulation_is_plain_deformable_attention():
    mods = ("camera", "lidar", "radar")
    torch.manual_seed(3)
    plain = build_sampler("lrps:no_modulation", mods, 16, 4, 3, LEVELS)
    full = build_sampler("lrps", mods, 16, 4, 3, LEVELS)
    mafs = build_sampler("mafs", mods, 16, 4, 3, LEVELS)
    for m in mods:   # random (not zero) weight heads so the softmax is not uniform
        torch.nn.init.normal_(plain.branches[m].weights.weight, std=0.5)
        torch.nn.init.normal_(plain.branches[m].offsets.weight, std=0.5)
    full.load_state_dict(plain.state_dict(), strict=False)
    mafs.branches["lidar"].load_state_dict(plain.branches["lidar"].state_dict())
    ctx = make_ctx(mods)
    query, ref = torch.randn(2, 7, 16), torch.rand(2, 7, 3)
    outs, _ = plain(query, ref, ctx)
    # by hand: value = Wv x, S = R + Delta / (W, H), A~ = softmax(A), out = Wo MSDA(...)
    for m in ("lidar", "radar"):
        br = plain.branches[m]
        flat, shapes = ctx.flat(m)
        value = br.value_proj(flat).view(2, -1, 4, 4)
        delta = br.offsets(query).view(2, 7, 4, len(shapes), 3, 2)
        norm = torch.tensor([[w, h] for h, w in shapes], dtype=torch.float32)
        loc = ref[:, :, None, None, None, :2] + delta / norm[None, None, None, :, None, :]
        attn = br.weights(query).view(2, 7, 4, -1).softmax(-1).view(2, 7, 4, len(shapes), 3)
        expect = br.out_proj(ms_deform_attn(value, shapes, loc, attn))
        torch.testing.assert_close(outs[m], expect)
    # MAFS's LiDAR branch is the same plain deformable attention
    torch.testing.assert_close(mafs(query, ref, ctx)[0]["lidar"], outs["lidar"])
    # with modulation the outputs differ (the text reaches the sampling weights)
    assert not torch.allclose(full(query, ref, ctx)[0]["lidar"], outs["lidar"])


def test_camera_projection_and_visibility():
    # reference points at x = 10 m ahead (visible), one behind the sensor, one far to the side
    pts = torch.tensor([[[10.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [10.0, 25.0, 0.0]]])
    ref = (pts - PC_RANGE[:3]) / (PC_RANGE[3:] - PC_RANGE[:3])
    uv, vis = project_to_image(ref, PC_RANGE, camera_matrix(32, 48, 1), (32, 48))
    assert uv[0, 0].tolist() == pytest.approx([0.5, 0.5], abs=1e-5)
    assert vis.tolist() == [[True, False, False]]
    # camera outputs of invisible queries are zero (LRPS and MAFS)
    ctx = make_ctx(("camera",), b=1)
    for spec in ("lrps", "mafs", "detr3d"):
        s = build_sampler(spec, ("camera",), 16, 4, 3, LEVELS)
        out = s(torch.randn(1, 3, 16), ref, ctx)[0]["camera"]
        assert out[0, 1].abs().max() == 0 and out[0, 2].abs().max() == 0
        assert out[0, 0].abs().max() > 0


def test_radar_only_returns_radar_output():
    ctx = make_ctx(("radar",))
    for spec in ("lrps", "mafs", "detr3d"):
        s = build_sampler(spec, ("radar",), 16, 4, 3, LEVELS)
        outs, info = s(torch.randn(2, 5, 16), torch.rand(2, 5, 3), ctx)
        assert list(outs) == ["radar"] and outs["radar"].shape == (2, 5, 16)


# -- SPMA: Eq. 8-17 ------------------------------------------------------------------------
def spma_outs(mods=MODS, b=2, nq=4, dim=16, seed=2):
    g = torch.Generator().manual_seed(seed)
    return {m: torch.randn(b, nq, dim, generator=g) for m in mods}


def test_spma_uniform_gate_is_the_mean():
    outs, text = spma_outs(), make_text()
    for ca in ("off", "on"):
        f = fusion("spma", gate="uniform", text_ca=ca == "on").eval()
        out, info = f(outs, text, torch.randn(2, 4, 16))
        mean = torch.stack(list(outs.values())).mean(0)
        if ca == "on":
            ca_out = f.cross_attn(mean, text.tokens, text.tokens, key_padding_mask=text.pad_mask)[0]
            mean = mean + ca_out
        y = f.norm_y(mean)
        torch.testing.assert_close(out, f.norm_out(y + f.ffn(y)))
        torch.testing.assert_close(info["gates"], torch.full((2, 3), 1 / 3))


def test_spma_gate_by_hand_eq8_to_12():
    outs, text = spma_outs(), make_text()
    f = fusion("spma", topk=0, text_ca=False).eval()
    out, info = f(outs, text, torch.randn(2, 4, 16))
    valid = (~text.pad_mask).float()
    mean = (text.tokens * valid[..., None]).sum(1) / valid.sum(1, keepdim=True)   # Eq. 8 (valid)
    z = f.eta_g(f.phi_g(mean))                                                     # Eq. 9
    alpha = z.softmax(-1)                                                          # Eq. 11
    torch.testing.assert_close(info["gates"], alpha)
    fs = sum(alpha[:, i, None, None] * outs[m] for i, m in enumerate(MODS))        # Eq. 12
    y = f.norm_y(fs)                                                               # Eq. 16
    torch.testing.assert_close(out, f.norm_out(y + f.ffn(y)))                      # Eq. 17


@pytest.mark.parametrize("k", [1, 2])
def test_topk_keeps_exactly_k(k):
    f_ex = fusion("spma", topk=k)
    f_lit = fusion("spma", topk=k, topk_mode="literal")
    z = torch.randn(50, 3, generator=torch.Generator().manual_seed(5))
    present = torch.ones(3, dtype=torch.bool)
    keep = torch.zeros_like(z, dtype=torch.bool).scatter_(1, z.topk(k, 1).indices, True)
    a = f_ex.arbitrate(z, present)
    assert ((a > 0).sum(1) == k).all() and ((a > 0) == keep).all()
    torch.testing.assert_close(a.sum(1), torch.ones(50))
    # literal: z' = z * m, masked logits are 0 and still in the softmax
    a_lit = f_lit.arbitrate(z, present)
    torch.testing.assert_close(a_lit, (z * keep).softmax(1))
    assert ((z * keep == 0) == ~keep).all()            # exactly 3 - K logits were zeroed
    # with a modality absent K is capped and the absent one gets exactly 0
    present = torch.tensor([True, False, True])
    for f in (f_ex, f_lit):
        a = f.arbitrate(z, present)
        assert (a[:, 1] == 0).all()
        torch.testing.assert_close(a.sum(1), torch.ones(50))
    assert ((f_ex.arbitrate(z, present) > 0).sum(1) == min(k, 2)).all()


def test_fusions_renormalise_when_a_modality_is_dropped():
    outs, text, q = spma_outs(), make_text(), torch.randn(2, 4, 16)
    part = {m: outs[m] for m in ("lidar", "radar")}
    f = fusion("sum")
    torch.testing.assert_close(f(part, text, q)[0], 1.5 * (outs["lidar"] + outs["radar"]))
    torch.testing.assert_close(f(outs, text, q)[0], sum(outs.values()))
    for spec in [("spma", {}), ("spma", {"topk": 0}), ("spma", {"gate": "per_query"}),
                 ("spma", {"topk_mode": "literal"}), ("cross_attention", {}), ("gmu", {})]:
        f = fusion(spec[0], **spec[1]).eval()
        out, info = f(part, text, q)
        assert torch.isfinite(out).all()
        assert (info["gates"][:, 0] == 0).all(), spec
        torch.testing.assert_close(info["gates"].sum(1), torch.ones(2), msg=spec)
    # every fusion runs on the subset, and the dropped modality's absence changes the output
    for spec in FUSION_SPECS:
        f = fusion(spec[0], **spec[1]).eval()
        a = f(part, text, q)[0]
        assert a.shape == (2, 4, 16) and torch.isfinite(a).all()
        full, info = f(outs, text, q)
        if info["gates"] is None or (info["gates"][:, 0] > 0).all():   # Top-K may skip it
            assert not torch.allclose(a, full), spec
        with pytest.raises(ValueError, match="at least one"):
            f({}, text, q)


# -- every sampler x fusion x sensor subset --------------------------------------------------
def test_shapes_every_sampler_fusion_subset():
    text = make_text()
    torch.manual_seed(0)
    for mods in SUBSETS:
        ctx = make_ctx(mods)
        for s_spec in SAMPLER_SPECS:
            sampler = build_sampler(s_spec, mods, 16, 4, 2, LEVELS)
            for f_spec in FUSION_SPECS:
                stage = CrossStage(16, 0.0, sampler, fusion(f_spec[0], mods, **f_spec[1]))
                ctx.cache.clear()
                q, info, finfo = stage(torch.randn(2, 5, 16), torch.zeros(2, 5, 16),
                                       torch.rand(2, 5, 3), ctx, text)
                assert q.shape == (2, 5, 16) and torch.isfinite(q).all(), (mods, s_spec, f_spec)
                assert set(info) == set(mods)
                for m in mods:
                    loc = info[m]["locations"]
                    assert loc.shape[:2] == (2, 5) and loc.shape[-1] == 2
                if finfo["gates"] is not None:
                    assert finfo["gates"].shape == (2, len(mods))


def test_gradients_reach_sampler_and_fusion_parameters():
    """Every parameter gets a non-zero gradient once the zero-initialised attention-weight
    layers are non-zero.  (At initialisation A_m = 0, so d/dG_m of A_m * G_m is 0 and phi_m,
    tau_m get no gradient until the first update moves A_m: inherent to Eq. 5 with the usual
    zero init of the weight head.)"""
    mods, text = MODS, make_text()
    for s_spec, f_spec in [("lrps", ("spma", {"topk": 0})), ("lrps:shared_projection", ("gmu", {})),
                           ("mafs", ("spma", {"gate": "per_query", "topk": 0})),
                           ("detr3d", ("concat_mlp", {})),
                           ("lrps:modulation_after_softmax", ("cross_attention", {})),
                           ("lrps", ("se", {}))]:
        torch.manual_seed(1)
        ctx = make_ctx(mods)
        stage = CrossStage(16, 0.0, build_sampler(s_spec, mods, 16, 4, 2, LEVELS),
                           fusion(f_spec[0], mods, **f_spec[1]))
        with torch.no_grad():
            for p in stage.parameters():
                p.add_(0.1 * torch.randn_like(p))
        query = torch.randn(2, 5, 16)
        ref = torch.rand(2, 5, 3)
        ref[:, :, 0] = 0.3              # in front of the camera: visible
        ref[:, :, 1] = 0.5
        out = stage(query, torch.zeros_like(query), ref, ctx, text)[0]
        (out * torch.randn_like(out)).sum().backward()
        dead = [n for n, p in stage.named_parameters()
                if p.requires_grad and (p.grad is None or p.grad.abs().max() == 0)]
        assert not dead, (s_spec, f_spec, dead)
