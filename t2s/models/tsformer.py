"""TSFormer: encoders per modality, a text encoder, queries, the grounding decoder and heads.

``build_model(cfg: ModelConfig) -> TSFormer``; ``model(batch, drop=())`` returns the output
dict of docs/interfaces.md::

    logits (Ld, B, Nq), boxes (Ld, B, Nq, 8), class_logits (Ld, B, Nq, Ncls),
    ref_points (Ld, B, Nq, 3), extras {...}

``extras``: ``gates`` (B, M) fusion weights over ``model.modalities`` (0 for a dropped
modality; ``None`` for fusions without weights), ``gates_per_query`` (B, Nq, M) or None,
``sampling`` {modality: {"locations" (B, Nq, Hh, L, P, 2), "weights", "gate" (B, Nq) = G_m or
None, "visible" (B, Nq)}} of the last decoder layer (detached, for visualisation),
``modalities`` (the present ones), and with ``query_init="heatmap"``: ``heatmap`` (B, 1, H, W)
logits and ``heatmap_loss`` (a scalar, only when the batch carries ``targets``) for the
criterion to add.

Queries (``query_init="learned"``, the paper): learned content embeddings plus the projected
global text embedding ("injecting global text embeddings to initialize object queries",
LRPS figure caption), learned reference points.  ``"heatmap"``: a text-conditioned BEV
heatmap (FiLM of the BEV features by the global text vector) whose top-``Nq`` local maxima
give the reference points and whose features at those cells are added to the query content
(REFERENCE.md section 9); it is trained by a Gaussian focal loss on the referred objects'
centres.

``drop`` removes modalities at inference (modality dropout): their encoders do not run and
the fusion renormalises over the rest.  With ``text_encoder="none"`` every prompt is replaced
by the empty string before encoding, so the prompt cannot reach the model.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..sensors import MODALITIES
from .config import ModelConfig
from .decoder import CrossStage, DecoderLayer, GroundingDecoder
from .encoders import build_encoders
from .fusion import FUSIONS, build_fusion
from .heads import GroundingHeads, inverse_sigmoid, prior_bias
from .samplers import SAMPLERS, SamplerContext, build_sampler
from .text import build_text_encoder


class HeatmapQueryInit(nn.Module):
    """Reference points from the top-k peaks of a text-conditioned BEV heatmap."""

    def __init__(self, dim: int, bev_modalities, size, num_queries: int, pc_range,
                 sigma: float = 1.0):
        super().__init__()
        self.bev_modalities = tuple(bev_modalities)
        self.size, self.num_queries, self.sigma = tuple(int(s) for s in size), num_queries, sigma
        self.proj = nn.ModuleDict({m: nn.Conv2d(dim, dim, 1) for m in self.bev_modalities})
        self.film = nn.Linear(dim, 2 * dim)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.head = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(dim, 1, 1))
        nn.init.constant_(self.head[-1].bias, prior_bias(0.01))
        self.content = nn.Linear(dim, dim)
        self.z = nn.Parameter(torch.zeros(1))           # shared normalised height of the refs
        self.register_buffer("pc_range", torch.as_tensor(pc_range, dtype=torch.float32),
                             persistent=False)

    def forward(self, feats: dict, text_global: torch.Tensor):
        # proj (1x1 conv) and the resize are both linear and the resize weights of every cell
        # sum to 1, so resizing first gives proj(resize(x)) = resize(proj(x)) on fewer cells
        maps = [self.proj[m](F.interpolate(feats[m][0], size=self.size, mode="bilinear",
                                           align_corners=False, antialias=True))
                for m in self.bev_modalities if m in feats]
        if not maps:
            raise ValueError("heatmap query init needs a present BEV modality (lidar or radar)")
        x = torch.stack(maps).mean(0)                                    # (B, C, H, W)
        gamma, beta = self.film(text_global).chunk(2, -1)                # (B, C) each
        x = x * (1 + gamma[..., None, None]) + beta[..., None, None]
        logit = self.head(x)                                             # (B, 1, H, W)
        heat = logit.detach().sigmoid()
        peaks = heat * (heat == F.max_pool2d(heat, 3, 1, 1)).to(heat)
        b, _, h, w = heat.shape
        idx = peaks.flatten(1).topk(self.num_queries, dim=1).indices    # (B, Nq)
        iy, ix = torch.div(idx, w, rounding_mode="floor"), idx % w
        ref = torch.stack([(ix.to(x) + 0.5) / w, (iy.to(x) + 0.5) / h,
                           torch.sigmoid(self.z).expand(b, self.num_queries)], -1)  # (B, Nq, 3)
        cell = x.flatten(2).gather(2, idx[:, None, :].expand(-1, x.shape[1], -1))   # (B, C, Nq)
        return self.content(cell.transpose(1, 2)), ref, logit

    def loss(self, logit: torch.Tensor, targets) -> torch.Tensor:
        """Gaussian focal loss (CenterNet form) of the heatmap against the referred centres."""
        b, _, h, w = logit.shape
        lo, hi = self.pc_range[:2].to(logit), self.pc_range[3:5].to(logit)
        ys = torch.arange(h, device=logit.device, dtype=logit.dtype) + 0.5
        xs = torch.arange(w, device=logit.device, dtype=logit.dtype) + 0.5
        target = torch.zeros_like(logit)
        for i, t in enumerate(targets):
            boxes = torch.as_tensor(t["boxes"], dtype=logit.dtype, device=logit.device).reshape(-1, 7)
            if not len(boxes):
                continue
            cxy = (boxes[:, :2] - lo) / (hi - lo) * logit.new_tensor([w, h])  # (K, 2) cells
            cxy = cxy.floor() + 0.5                                          # peak 1 at a cell
            d2 = (xs[None, None, :] - cxy[:, 0, None, None]) ** 2 + \
                 (ys[None, :, None] - cxy[:, 1, None, None]) ** 2             # (K, H, W)
            g = torch.exp(-d2 / (2 * self.sigma ** 2)).amax(0)
            target[i, 0] = g
        p = logit.sigmoid().clamp(1e-4, 1 - 1e-4)
        pos = (target >= 1 - 1e-6).to(logit)
        pos_loss = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
        neg_loss = -(torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * (1 - pos)).sum()
        return (pos_loss + neg_loss) / pos.sum().clamp(min=1.0)


class TSFormer(nn.Module):
    """See the module docstring.  Parts are built by :func:`build_model` and passed in."""

    def __init__(self, encoders: dict, text_encoder: nn.Module, decoder: GroundingDecoder,
                 dim: int, num_queries: int, pc_range, modalities, text_free: bool = False,
                 heatmap: HeatmapQueryInit | None = None):
        super().__init__()
        self.modalities = tuple(modalities)
        self.encoders = nn.ModuleDict(encoders)
        self.text_encoder = text_encoder
        self.text_free = text_free
        self.decoder = decoder
        self.heatmap = heatmap
        self.query_embed = nn.Embedding(num_queries, dim)
        self.text_inject = nn.Linear(dim, dim)           # global text -> every initial query
        if heatmap is None:
            self.ref_embed = nn.Parameter(inverse_sigmoid(torch.rand(num_queries, 3)))
        self.register_buffer("pc_range", torch.as_tensor(pc_range, dtype=torch.float32),
                             persistent=False)

    def encode(self, batch: dict, present) -> dict:
        """{modality: list of (B, C, H_l, W_l)} for the present modalities."""
        feats, dev = {}, self.pc_range.device
        for m in present:
            key = {"camera": "images", "lidar": "lidar", "radar": "radar"}[m]
            data = batch.get(key)
            if data is None:
                raise ValueError(f"the model uses {m} but batch[{key!r}] is None "
                                 f"(drop it with drop=({m!r},) or build without it)")
            if m == "camera":
                feats[m] = self.encoders[m](data.to(dev))
            else:
                feats[m] = self.encoders[m]([p.to(dev) for p in data])
        return feats

    def forward(self, batch: dict, drop=()) -> dict:
        drop = set(drop or ())
        unknown = drop - set(MODALITIES)
        if unknown:
            raise ValueError(f"drop: unknown modalities {sorted(unknown)}; use {MODALITIES}")
        present = tuple(m for m in self.modalities if m not in drop)
        if not present:
            raise ValueError(f"drop={sorted(drop)} removes every modality of {self.modalities}")
        prompts = list(batch["prompts"])
        b = len(prompts)
        text = self.text_encoder([""] * b if self.text_free else prompts)
        feats = self.encode(batch, present)
        lidar2img = batch.get("lidar2img")
        image_hw = batch.get("image_hw")
        if "camera" in present:
            if image_hw is None:
                image_hw = tuple(batch["images"].shape[-2:])
            image_hw = tuple(int(v) for v in image_hw)
            lidar2img = torch.as_tensor(lidar2img, dtype=torch.float32, device=self.pc_range.device)
        ctx = SamplerContext(feats=feats, pc_range=self.pc_range, text_global=text.global_,
                             lidar2img=lidar2img, image_hw=image_hw)

        query = self.query_embed.weight[None].expand(b, -1, -1) + \
            self.text_inject(text.global_)[:, None, :]                       # (B, Nq, C)
        extras = {"modalities": present}
        if self.heatmap is not None:
            content, ref, heat = self.heatmap(feats, text.global_)
            query = query + content
            extras["heatmap"] = heat
            if batch.get("targets") is not None:
                extras["heatmap_loss"] = self.heatmap.loss(heat, batch["targets"])
        else:
            ref = self.ref_embed.sigmoid()[None].expand(b, -1, -1)           # (B, Nq, 3)

        out = self.decoder(query, ref, ctx, text)
        sampling = out.pop("sampling") or {}
        extras["sampling"] = {m: {k: (v.detach() if torch.is_tensor(v) else v)
                                  for k, v in info.items()} for m, info in sampling.items()}
        extras["gates"] = out.pop("gates")
        extras["gates_per_query"] = out.pop("gates_per_query")
        out.pop("query")
        out["extras"] = extras
        return out


def build_decoder(cfg: ModelConfig) -> GroundingDecoder:
    """Decoder layers (sampler and fusion of each from the registries, with their options
    read from the config fields of the same names) and the heads."""
    mods, levels = cfg.modalities, cfg.levels()

    def sampler(spec):
        return build_sampler(spec, mods, cfg.dim, cfg.num_heads, cfg.num_points, levels,
                             **SAMPLERS.options_of(SAMPLERS.parse(spec)[0], cfg))

    def fusion(name):
        return build_fusion(name, mods, cfg.dim, cfg.num_heads, cfg.ffn_dim, cfg.dropout,
                            **FUSIONS.options_of(name, cfg))

    if cfg.layout == "per_layer":
        pre, specs = None, (cfg.sampler, cfg.fusion)
    else:
        pre = CrossStage(cfg.dim, cfg.dropout, sampler(cfg.sampler), fusion(cfg.fusion))
        specs = ("lrps:no_modulation", "sum")
    layers = [DecoderLayer(cfg.dim, cfg.num_heads, cfg.ffn_dim, cfg.dropout,
                           sampler(specs[0]), fusion(specs[1])) for _ in range(cfg.num_layers)]
    heads = GroundingHeads(cfg.dim, cfg.num_layers, cfg.num_classes)
    return GroundingDecoder(layers, heads, cfg.dim, cfg.point_range, pre=pre)


def build_model(cfg: ModelConfig, text_encoder: nn.Module | None = None) -> TSFormer:
    """TSFormer from a validated :class:`ModelConfig` (``text_encoder`` overrides the built one)."""
    cfg.validate()
    if text_encoder is None:
        opts = {} if cfg.text_encoder == "none" else dict(cfg.text_options)  # "none" takes none
        text_encoder = build_text_encoder(cfg.text_encoder, cfg.dim, **opts)
    heatmap = None
    if cfg.query_init == "heatmap":
        heatmap = HeatmapQueryInit(cfg.dim, [m for m in cfg.modalities if m != "camera"],
                                   cfg.heatmap_size, cfg.num_queries, cfg.point_range,
                                   cfg.heatmap_sigma)
    return TSFormer(build_encoders(cfg), text_encoder, build_decoder(cfg), cfg.dim,
                    cfg.num_queries, cfg.point_range, cfg.modalities,
                    text_free=cfg.text_encoder == "none", heatmap=heatmap)
