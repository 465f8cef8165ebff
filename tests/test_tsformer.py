"""The assembled TSFormer: config strings, every sensor subset, gradients, modality dropout,
the text-free control and the paper preset on a reduced input."""
from __future__ import annotations

import time

import pytest
import torch

from t2s.models.config import ModelConfig, model_preset
from t2s.models.tsformer import build_model

SUBSETS = ["C", "L", "R5", "C+L", "C+R5", "L+R5", "C+L+R5"]


def tiny_cfg(sensors="C+L+R5", **kw) -> ModelConfig:
    base = dict(sensors=sensors, dim=32, num_heads=4, num_layers=2, num_queries=10, ffn_dim=64,
                dropout=0.0, num_points=2, text_encoder="small",
                text_options={"width": 32, "layers": 1, "heads": 2, "dropout": 0.0},
                camera_depth=18, camera_base_channels=8, camera_levels=2,
                lidar_pillar=(1.6, 1.6), lidar_bev_channels=(16, 32), lidar_bev_blocks=(1, 1),
                lidar_levels=2, radar_pillar=(1.6, 1.6), radar_levels=1, heatmap_size=(8, 8))
    base.update(kw)
    return ModelConfig(**base).validate()


def camera_matrix(h, w, b):
    p = torch.tensor([[w / 2, -w / 2, 0, 0], [h / 2, 0, -h / 2, 0], [1.0, 0, 0, 0], [0, 0, 0, 1]])
    return p[None].repeat(b, 1, 1)


def make_batch(b=2, h=32, w=48, n_lidar=400, n_radar=40, seed=0,
               prompts=("the red car on the left", "a moving cyclist about 20 m ahead")):
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([0.0, -25.6, -3.0])
    span = torch.tensor([51.2, 51.2, 5.0])
    lidar = [torch.cat([torch.rand(n_lidar, 3, generator=g) * span + lo,
                        torch.rand(n_lidar, 1, generator=g) * 255], 1) for _ in range(b)]
    radar = [torch.cat([torch.rand(n_radar, 3, generator=g) * span + lo,
                        torch.randn(n_radar, 3, generator=g), -torch.randint(0, 5, (n_radar, 1),
                                                                            generator=g).float()],
                       1) for _ in range(b)]
    targets = [{"boxes": torch.tensor([[12.0, 3.0, -1.0, 4.0, 1.8, 1.5, 0.3]]),
                "labels": torch.tensor([0])} for _ in range(b)]
    return {"images": torch.randn(b, 3, h, w, generator=g), "lidar2img": camera_matrix(h, w, b),
            "image_hw": (h, w), "lidar": lidar, "radar": radar, "prompts": list(prompts)[:b],
            "targets": targets, "frame_ids": [f"{i:05d}" for i in range(b)]}


def check_output(out, cfg, b=2):
    ld, nq = cfg.num_layers, cfg.num_queries
    assert out["logits"].shape == (ld, b, nq)
    assert out["boxes"].shape == (ld, b, nq, 8)
    assert out["class_logits"].shape == (ld, b, nq, cfg.num_classes)
    assert out["ref_points"].shape == (ld, b, nq, 3)
    for k in ("logits", "boxes", "class_logits", "ref_points"):
        assert torch.isfinite(out[k]).all(), k
    assert ((out["ref_points"] >= 0) & (out["ref_points"] <= 1)).all()


# -- config ------------------------------------------------------------------------------------
def test_config_round_trip_and_clear_errors():
    cfg = tiny_cfg(sampler="lrps:fixed_temperature", fusion="spma", gate="per_query")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.modalities == ("camera", "lidar", "radar") and cfg.radar_scans == 5
    for kw, msg in [({"sampler": "lprs"}, "model.sampler: unknown sampler 'lprs'"),
                    ({"sampler": "lrps:no_mod"}, "unknown option"),
                    ({"fusion": "spam"}, "model.fusion: unknown fusion 'spam'"),
                    ({"gate": "global"}, "model.gate = 'global'"),
                    ({"topk_mode": "hard"}, "model.topk_mode"),
                    ({"layout": "twice"}, "model.layout"),
                    ({"text_encoder": "bert"}, "model.text_encoder"),
                    ({"query_init": "random"}, "model.query_init"),
                    ({"sensors": "C+X"}, "model.sensors: unknown sensor token 'X'"),
                    ({"num_heads": 5}, "divisible"),
                    ({"sensors": "C", "query_init": "heatmap"}, "needs a BEV modality")]:
        with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            tiny_cfg(**kw)
    with pytest.raises(ValueError, match="unknown model config key"):
        ModelConfig.from_dict({"num_querys": 3})
    assert model_preset("paper").num_queries == 900
    with pytest.raises(ValueError, match="unknown model preset"):
        model_preset("huge")


def test_top_level_config_carries_model_config():
    from t2s.config import Config
    c = Config()
    assert isinstance(c.model, ModelConfig)
    c.override(["model.sampler=lrps:no_modulation", "model.topk=1", "model.sensors=L+R5"])
    assert c.model.validate().sampler == "lrps:no_modulation"
    assert ModelConfig.from_dict(Config.from_dict(c.to_dict()).model.to_dict()) == c.model


# -- shapes, every subset ----------------------------------------------------------------------
@pytest.mark.parametrize("sensors", SUBSETS)
def test_every_sensor_subset(sensors):
    torch.manual_seed(0)
    batch = make_batch()
    variants = [{}, {"layout": "once", "sampler": "mafs", "fusion": "concat_mlp"}]
    if sensors != "C":
        variants.append({"query_init": "heatmap", "sampler": "detr3d", "fusion": "gmu"})
    for kw in variants:
        cfg = tiny_cfg(sensors, **kw)
        model = build_model(cfg)
        out = model(batch)
        check_output(out, cfg)
        ex = out["extras"]
        assert set(ex["sampling"]) == set(cfg.modalities)
        if cfg.fusion == "spma":
            assert ex["gates"].shape == (2, len(cfg.modalities))
        if cfg.query_init == "heatmap":
            assert ex["heatmap"].shape == (2, 1, 8, 8) and ex["heatmap_loss"].dim() == 0


def test_missing_sensor_data_is_a_clear_error():
    model = build_model(tiny_cfg("C+L"))
    batch = make_batch()
    batch["images"] = None
    with pytest.raises(ValueError, match=r"uses camera but batch\['images'\] is None"):
        model(batch)
    assert model(batch, drop=("camera",))["logits"].shape == (2, 2, 10)


# -- gradients ---------------------------------------------------------------------------------
@pytest.mark.parametrize("query_init", ["learned", "heatmap"])
def test_gradients_reach_every_learnable_parameter(query_init):
    """Exceptions by design: none among the trainable parameters of this model.  (Frozen ones,
    e.g. a frozen MiniLM or a pretrained ResNet's frozen BN, have requires_grad False and are
    skipped; zero-initialised layers -- LRPS weight heads, the last box layer -- block the
    gradient to what lies before them at the very first step, so the parameters are perturbed
    first.)  Top-K is off so no modality is routed around."""
    torch.manual_seed(0)
    cfg = tiny_cfg(topk=0, query_init=query_init)
    model = build_model(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    out = model(make_batch())
    g = torch.Generator().manual_seed(1)
    loss = sum((out[k] * torch.randn(out[k].shape, generator=g)).sum()
               for k in ("logits", "boxes", "class_logits"))
    if query_init == "heatmap":
        loss = loss + out["extras"]["heatmap_loss"]
    loss.backward()
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    assert len(trainable) > 100
    dead = [n for n, p in trainable if p.grad is None or p.grad.abs().max() == 0]
    assert not dead, dead


# -- modality dropout at inference ---------------------------------------------------------
@pytest.mark.parametrize("fusion", [{"fusion": "spma", "topk": 0}, {"fusion": "sum"},
                                    {"fusion": "cross_attention"}])
def test_modality_dropout_at_inference(fusion):
    torch.manual_seed(0)
    model = build_model(tiny_cfg(**fusion)).eval()
    batch = make_batch()
    with torch.no_grad():
        full = model(batch)
        for drop in (("camera",), ("radar",), ("camera", "lidar")):
            out = model(batch, drop=drop)
            check_output(out, tiny_cfg())
            kept = [m for m in ("camera", "lidar", "radar") if m not in drop]
            assert out["extras"]["modalities"] == tuple(kept)
            assert set(out["extras"]["sampling"]) == set(kept)
            gates = out["extras"]["gates"]
            if gates is not None:
                for i, m in enumerate(("camera", "lidar", "radar")):
                    assert (gates[:, i] == 0).all() == (m in drop)
                torch.testing.assert_close(gates.sum(1), torch.ones(2))
            assert not torch.allclose(out["logits"], full["logits"])
    with pytest.raises(ValueError, match="removes every modality"):
        model(batch, drop=("camera", "lidar", "radar"))
    with pytest.raises(ValueError, match="unknown modalities"):
        model(batch, drop=("sonar",))


# -- text-free control -----------------------------------------------------------------------
def test_text_free_output_ignores_the_prompt_while_the_others_do_not():
    a = make_batch(prompts=("the red car on the left", "a cyclist"))
    b = dict(a, prompts=["a parked truck far away", "the pedestrian crossing"])
    for text_encoder, sampler, fusion in [("none", "lrps", {}), ("small", "lrps", {}),
                                          ("small", "mafs", {}), ("small", "lrps", {"fusion": "sum"}),
                                          ("small", "lrps:no_modulation", {"text_ca": False})]:
        torch.manual_seed(0)
        model = build_model(tiny_cfg(text_encoder=text_encoder, sampler=sampler,
                                     **fusion)).eval()
        with torch.no_grad():
            oa, ob = model(a), model(b)
        same = all(torch.equal(oa[k], ob[k]) for k in ("logits", "boxes", "class_logits"))
        assert same == (text_encoder == "none"), (text_encoder, sampler, fusion)


# -- the paper preset --------------------------------------------------------------------------
def test_paper_preset_forward_on_reduced_input():
    """ResNet-101 FPN, 900 queries, 6 layers, 256 dims, 8 heads, FFN 1024, LRPS + SPMA, full
    BEV grids (0.16 m LiDAR pillars, 0.2 m radar); reduced input: one 64 x 96 image, 3000 LiDAR
    and 100 radar points.  The small text encoder stands in for CLIP (no weights here)."""
    torch.manual_seed(0)
    cfg = model_preset("paper", text_encoder="small")
    assert (cfg.camera_depth, cfg.num_queries, cfg.num_layers, cfg.dim, cfg.num_heads,
            cfg.ffn_dim, cfg.sampler, cfg.fusion, cfg.topk) == \
        (101, 900, 6, 256, 8, 1024, "lrps", "spma", 2)
    t0 = time.perf_counter()
    model = build_model(cfg).eval()
    assert sum(p.numel() for p in model.encoders["camera"].backbone.parameters()) > 40e6
    with torch.no_grad():
        out = model(make_batch(b=1, h=64, w=96, n_lidar=3000, n_radar=100))
    check_output(out, cfg, b=1)
    assert time.perf_counter() - t0 < 60


# -- heatmap query initialisation ------------------------------------------------------------
def test_heatmap_peaks_give_reference_points_and_the_loss_prefers_the_target():
    from t2s.models.tsformer import HeatmapQueryInit
    pc = (0.0, -25.6, -3.0, 51.2, 25.6, 2.0)
    init = HeatmapQueryInit(8, ("lidar",), (8, 8), 2, pc, sigma=1.0)
    fixed = torch.full((1, 1, 8, 8), -5.0)
    fixed[0, 0, 2, 5] = 3.0          # strongest peak: row 2, column 5
    fixed[0, 0, 2, 6] = 2.5          # its neighbour: suppressed by the 3 x 3 peak rule
    fixed[0, 0, 6, 1] = 1.0          # second peak
    init.head = torch.nn.Sequential(torch.nn.Identity())
    init.head.forward = lambda x: fixed.expand(x.shape[0], -1, -1, -1)
    content, ref, logit = init({"lidar": [torch.randn(1, 8, 16, 16)]}, torch.zeros(1, 8))
    assert content.shape == (1, 2, 8)
    assert ref[0, :, :2].tolist() == [[5.5 / 8, 2.5 / 8], [1.5 / 8, 6.5 / 8]]
    # a referred box whose centre lies in cell (row 2, column 5): x = 5.5/8 of 51.2 m, ...
    box = torch.tensor([[5.5 / 8 * 51.2, 2.5 / 8 * 51.2 - 25.6, 0.0, 4.0, 2.0, 1.5, 0.0]])
    targets = [{"boxes": box}]
    good = torch.full((1, 1, 8, 8), -6.0)
    good[0, 0, 2, 5] = 4.0
    flat = torch.zeros((1, 1, 8, 8))
    wrong = torch.full((1, 1, 8, 8), -6.0)
    wrong[0, 0, 6, 1] = 4.0
    lg, lf, lw = (init.loss(x, targets).item() for x in (good, flat, wrong))
    assert lg < lf and lg < lw
    assert init.loss(good, [{"boxes": torch.zeros(0, 7)}]).item() > 0   # no target: all negative


def test_layouts_build_the_stated_stages():
    from t2s.models.fusion import SPMA, SumFusion
    from t2s.models.samplers import LRPS
    per = build_model(tiny_cfg(layout="per_layer")).decoder
    assert per.pre is None and all(isinstance(l.cross.sampler, LRPS) and l.cross.sampler.modulate
                                   and isinstance(l.cross.fusion, SPMA) for l in per.layers)
    once = build_model(tiny_cfg(layout="once")).decoder
    assert isinstance(once.pre.sampler, LRPS) and once.pre.sampler.modulate
    assert isinstance(once.pre.fusion, SPMA)
    assert all(not l.cross.sampler.modulate and isinstance(l.cross.fusion, SumFusion)
               for l in once.layers)
