"""``ModelConfig``: every knob of TSFormer and its ablations, as plain typed fields;
``LossConfig``: the options of its criterion (``train.loss`` of a run's config).

Ablations are strings and flags here, never copies of the model.  Each swappable part is
chosen by name from its registry (t2s.models.registry) and reads its options from the fields
of the same names, so every option has one home and one name:

* ``sampler``: ``lrps`` | ``lrps:no_modulation`` | ``lrps:shared_projection`` |
  ``lrps:fixed_temperature`` | ``lrps:modulation_after_softmax`` (flags combine with ``,``) |
  ``mafs`` | ``detr3d``  (t2s.models.samplers); LRPS reads ``text_hidden``.
* ``fusion``: ``spma`` | ``sum`` | ``concat_mlp`` | ``cross_attention`` | ``gmu`` | ``se``
  (t2s.models.fusion), a name only; SPMA reads ``gate`` (sample | uniform | per_query),
  ``topk`` (0 = off, else K), ``topk_mode`` (exclude | literal | straight_through),
  ``text_ca`` and ``text_ca_residual``; ``topk_warmup_steps`` (dense softmax for the first N
  training steps) is read by the trainer.
* ``text_encoder``: ``minilm`` | ``clip`` | ``small`` | ``none`` (``none`` is the text-free
  row), options in ``text_options`` (t2s.models.text).
* ``camera_backbone``: ``resnet`` | ``efficientnet_lite0`` (t2s.models.encoders).
* ``layout``: ``per_layer`` | ``once`` (t2s.models.decoder).
* ``query_init``: ``learned`` (paper: learned queries + the global text embedding) |
  ``heatmap`` (reference points at the top-k peaks of a text-conditioned BEV heatmap).
* ``class_rule``: ``head`` (auxiliary class head) | ``prompt`` (the class named by the prompt,
  applied by post-processing).
* ``head``: ``detr`` (TSFormer's grounding decoder) | ``centerpoint`` (a BEV centre-heatmap
  head on the LiDAR / radar maps, t2s.models.heads_bev) | ``bevfusion`` (camera lifted to BEV
  by depth, fused with radar, t2s.models.bevfusion) | ``bevformer`` (BEV queries with spatial
  cross-attention into the image, t2s.models.bevformer) | ``mono3dvg`` (Mono3DVG-TR,
  t2s.models.mono3dvg) | ``tsp3d`` (TSP3D, t2s.models.tsp3d); registry ``HEADS``
  (t2s.models.heads), one :class:`t2s.models.heads.HeadSpec` each.
* ``text_fpn``: ``none`` (TSFormer) | ``cross_attention`` (the paper's text injection for
  language-agnostic baselines: a cross-attention on every FPN level of every present
  modality) | ``gated_graph`` (T-RadarNet's Gated Graph Fusion, t2s.models.tradarnet) |
  ``dynamic_gated_graph`` (TPCNet's two-stage LiDAR-radar-text fusion, t2s.models.tpcnet),
  registry ``TEXT_FPNS`` (t2s.models.text_fpn).
* ``text_queries``: the global text enters the initial queries (the content term and, with
  ``query_init="heatmap"``, the FiLM of the heatmap), as LRPS's figure draws it; off for the
  baselines, whose text comes through ``text_fpn`` only.

Baseline presets (configs/baselines/): FUTR3D = ``sampler=mafs``, ``fusion=sum``,
``text_fpn=cross_attention``, ``text_queries=false``; CenterPoint = ``head=centerpoint``,
``text_fpn=cross_attention`` on ``sensors=R5``; T-RadarNet = the same with
``text_fpn=gated_graph``; TPCNet = ``head=centerpoint``, ``text_fpn=dynamic_gated_graph`` on
``L+R5`` or ``L``; BEVFusion, BEVFormer, Mono3DVG-TR and TSP3D = ``head=bevfusion`` / ``bevformer`` /
``mono3dvg`` / ``tsp3d``.

Presets: :func:`model_preset` ``"paper"`` (the paper's implementation details) and ``"lite"``
(sized for steps per minute on 2 CPU cores).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..sensors import parse_sensors
from .encoders import CAMERA_BACKBONES
from .fusion import GATES, TOPK_MODES, check_fusion
from .heads import HEADS
from .samplers import SAMPLERS
from .text import TEXT_ENCODERS, check_text_options
from .text_fpn import TEXT_FPNS

PAPER_POINT_RANGE = (0.0, -25.6, -3.0, 51.2, 25.6, 2.0)
LAYOUTS = ("per_layer", "once")
QUERY_INITS = ("learned", "heatmap")
CLASS_RULES = ("head", "prompt")
CLS_LOSSES = ("bce", "focal")
GIOU_ENCLOSING = ("min_rect", "aligned")
GIOU_YAW = ("detach", "target", "free")
MODALITY_NORMS = ("layer", "none")
BOX_INITS = ("unit_cos", "zero")


@dataclass
class ModelConfig:
    """TSFormer configuration (defaults = the paper's implementation details)."""

    sensors: str = "C+L+R5"             # t2s.sensors string: the modalities the model is built for
    dim: int = 256                      # embedding dimension C
    num_heads: int = 8
    num_layers: int = 6                 # decoder layers L_d
    num_queries: int = 900
    ffn_dim: int = 1024
    dropout: float = 0.1
    num_points: int = 4                 # deformable sampling points P per head and level
    sampler: str = "lrps"
    fusion: str = "spma"
    gate: str = "sample"                # SPMA gate: sample | uniform | per_query
    topk: int = 2                       # SPMA Top-K (paper best: 2); 0 = off
    topk_mode: str = "exclude"          # exclude (masked logits -inf) | literal (z * m) |
    #   straight_through (exclude's weights, the dense softmax's gradient)
    topk_warmup_steps: int = 0          # SPMA uses the dense softmax for the first N training
    #   steps (the trainer sets it: t2s.models.fusion.set_topk_warmup); 0 = Top-K throughout
    text_ca: bool = True                # SPMA text cross-attention (Eq. 13-15)
    text_ca_residual: bool = True       # SPMA F_c = F_s + MHA(...) (False: the letter of Eq. 15)
    text_hidden: int = 128              # hidden width of LRPS's phi_m
    layout: str = "per_layer"           # per_layer | once
    text_encoder: str = "clip"          # minilm | clip | small | none
    text_options: dict = field(default_factory=dict)   # options of the text encoder; per-encoder
    #   sections ({small: {dropout: 0.0}, clip: {clip_checkpoint: PATH}}) apply to that one only
    camera_depth: int = 101             # ResNet depth (18/34/50/101)
    camera_levels: int = 4              # FPN levels sampled by the camera branch
    camera_base_channels: int = 64      # ResNet width (64 = standard, torchvision-compatible)
    camera_pretrained: str = ""         # local checkpoint file; "" = none (resnet) / the installed
    #   wheel's ImageNet weights (efficientnet_lite0); "none" = none
    camera_backbone: str = "resnet"     # resnet (camera_depth, base_channels) | efficientnet_lite0
    camera_frozen_stages: int = -1      # pretrained camera layers not trained: -1 none, 0 the
    #   stem, k the stem and the blocks up to stride 2^(k+1) (1: through C2, ResNet's layer1);
    #   only when weights are loaded (a camera trained from scratch freezes nothing)
    depth_bins: tuple = (1.0, 60.0, 0.5)   # model.head=bevfusion: lift-splat depth bins
    #   (start, stop, step) m, depths start + k step < stop (BEVFusion's 118 bins; lite's
    #   configs/baselines/bevfusion.yaml: 1-53 m in 2 m steps, t2s.models.bevfusion)
    point_range: tuple = PAPER_POINT_RANGE
    lidar_pillar: tuple = (0.16, 0.16)  # LiDAR pillar size (m): 320 x 320 BEV on the paper range
    lidar_bev_channels: tuple = (64, 128, 256)
    lidar_bev_blocks: tuple = (3, 5, 5)
    lidar_levels: int = 4
    lidar_max_points_per_pillar: int = 0   # 0 = no cap
    radar_pillar: tuple = (0.2, 0.2)    # radar pillar size (m), paper 0.2
    radar_levels: int = 1
    query_init: str = "learned"         # learned | heatmap
    heatmap_size: tuple = (64, 64)      # (ny, nx) grid of the query heatmap (and of the
    #   centerpoint head's output)
    heatmap_sigma: float = 1.0          # Gaussian radius (cells) of the heatmap targets
    class_rule: str = "head"            # head | prompt
    num_classes: int = 13               # len(t2s.data.kitti.VOD_CLASSES)
    head: str = "detr"                  # detr (grounding decoder) | centerpoint (BEV heatmap)
    #   | bevfusion | bevformer | mono3dvg | tsp3d (the baselines, t2s.models.<name>)
    text_fpn: str = "none"              # none | cross_attention | gated_graph |
    #   dynamic_gated_graph: text into
    #   every FPN level of every present modality (the baselines)
    text_queries: bool = True           # global text into the initial queries (TSFormer)
    modality_norm: str = "layer"        # layer: a LayerNorm per modality on the sampled
    #   features O_m before every fusion, so a dense modality's magnitude cannot swamp the
    #   others (t2s.models.decoder.CrossStage) | none: O_m as sampled (runs before this option)
    box_init: str = "unit_cos"          # unit_cos: the box head starts at (sin, cos) = (0, 1),
    #   yaw 0 with a defined gradient | zero: every code 0 (t2s.models.heads)

    # -- round trip ----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else (dict(v) if isinstance(v, dict) else v)
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(d) - names)
        if bad:
            raise ValueError(f"unknown model config key(s) {bad}; valid keys: {sorted(names)}")
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name in d:
                v = d[f.name]
                kw[f.name] = tuple(v) if isinstance(v, list) else v
        cfg = cls(**kw)
        cfg.validate()
        return cfg

    # -- derived -------------------------------------------------------------------------------
    @property
    def modalities(self) -> tuple[str, ...]:
        return parse_sensors(self.sensors)[0]

    @property
    def radar_scans(self) -> int:
        return parse_sensors(self.sensors)[1]

    def levels(self) -> dict:
        return {"camera": self.camera_levels, "lidar": self.lidar_levels,
                "radar": self.radar_levels}

    # -- validation ----------------------------------------------------------------------------
    def validate(self) -> "ModelConfig":
        """Raise ValueError naming the field and the valid choices; returns self."""
        def choice(name, options):
            v = getattr(self, name)
            if v not in options:
                raise ValueError(f"model.{name} = {v!r} is not one of {list(options)}")

        try:
            mods = self.modalities
        except ValueError as e:
            raise ValueError(f"model.sensors: {e}") from None
        for name in ("dim", "num_heads", "num_layers", "num_queries", "ffn_dim", "num_points",
                     "text_hidden", "camera_levels", "lidar_levels", "radar_levels", "num_classes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"model.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.dim % self.num_heads or self.dim % 2:
            raise ValueError(f"model.dim ({self.dim}) must be even and divisible by "
                             f"model.num_heads ({self.num_heads})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"model.dropout must be in [0, 1), got {self.dropout}")
        try:
            SAMPLERS.parse(self.sampler)
        except ValueError as e:
            raise ValueError(f"model.sampler: {e}") from None
        choice("gate", GATES)
        choice("topk_mode", TOPK_MODES)
        if self.topk < 0:
            raise ValueError(f"model.topk must be 0 (off) or a positive K, got {self.topk}")
        if self.topk_warmup_steps < 0:
            raise ValueError(f"model.topk_warmup_steps must be >= 0, got {self.topk_warmup_steps}")
        try:
            check_fusion(self.fusion)
        except ValueError as e:
            raise ValueError(f"model.fusion: {e}") from None
        choice("layout", LAYOUTS)
        choice("text_encoder", list(TEXT_ENCODERS))
        check_text_options(self.text_encoder, self.text_options)  # names model.text_options
        choice("query_init", QUERY_INITS)
        choice("class_rule", CLASS_RULES)
        choice("head", HEADS.names())
        choice("text_fpn", TEXT_FPNS.names())
        choice("modality_norm", MODALITY_NORMS)
        choice("box_init", BOX_INITS)
        HEADS.get(self.head).check(self)
        if self.camera_depth not in (18, 34, 50, 101, 152):
            raise ValueError(f"model.camera_depth must be one of 18/34/50/101/152, "
                             f"got {self.camera_depth}")
        choice("camera_backbone", list(CAMERA_BACKBONES))
        if not -1 <= int(self.camera_frozen_stages) <= 4:
            raise ValueError(f"model.camera_frozen_stages must be in -1..4, got "
                             f"{self.camera_frozen_stages}")
        db = tuple(float(v) for v in self.depth_bins)
        if len(db) != 3 or not 0 < db[0] < db[1] or db[2] <= 0:
            raise ValueError(f"model.depth_bins must be [start stop step] (m) with "
                             f"0 < start < stop and step > 0, got {self.depth_bins}")
        pr = tuple(float(v) for v in self.point_range)
        if len(pr) != 6 or not all(pr[i + 3] > pr[i] for i in range(3)):
            raise ValueError(f"model.point_range must be [x_min y_min z_min x_max y_max z_max] "
                             f"with max > min, got {self.point_range}")
        for name in ("lidar_pillar", "radar_pillar"):
            v = getattr(self, name)
            if len(v) != 2 or min(v) <= 0:
                raise ValueError(f"model.{name} must be two positive sizes (m), got {v}")
        if len(self.lidar_bev_channels) != len(self.lidar_bev_blocks):
            raise ValueError("model.lidar_bev_channels and model.lidar_bev_blocks need one length")
        if self.lidar_levels < len(self.lidar_bev_channels):
            raise ValueError(f"model.lidar_levels ({self.lidar_levels}) must be >= the number of "
                             f"LiDAR BEV stages ({len(self.lidar_bev_channels)})")
        query_heatmap = self.query_init == "heatmap" and self.head == "detr"
        if query_heatmap and not {"lidar", "radar"} & set(mods):
            raise ValueError("model.query_init = 'heatmap' needs a BEV modality (lidar or "
                             f"radar) in model.sensors, got {self.sensors!r}; use "
                             "model.query_init=learned for a camera-only model")
        if query_heatmap or self.head != "detr":   # the heatmap's top num_queries peaks
            if len(self.heatmap_size) != 2 or min(self.heatmap_size) < 1 or \
                    self.heatmap_size[0] * self.heatmap_size[1] < self.num_queries:
                raise ValueError(f"model.heatmap_size {self.heatmap_size} must hold at least "
                                 f"num_queries ({self.num_queries}) cells")
        return self


@dataclass
class LossConfig:
    """Options of the grounding criterion (:class:`t2s.models.losses.GroundingCriterion`,
    Eq. 24-27), the ``train.loss`` section of a run's config; defaults = the paper's."""

    w_cls: float = 1.0                  # referring-score term (and its matching cost)
    w_l1: float = 0.25                  # L1 on the box code
    w_iou: float = 1.0                  # 1 - GIoU3D
    lambda_aux: float = 1.0             # weight of the intermediate layers (Eq. 26-27)
    w_class: float = 1.0                # auxiliary class head on matched queries; 0 = off
    cls_loss: str = "bce"               # bce (the paper's cross-entropy) | focal
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    giou_enclosing: str = "min_rect"    # min_rect (smallest enclosing BEV rectangle) | aligned
    giou_yaw: str = "detach"            # the yaw of the predicted box in the GIoU term: detach
    #   (the L1 alone trains the angle) | target (the GIoU of the matched target's yaw) |
    #   free (the GIoU's gradient reaches (sin, cos): runs before this option)

    def validate(self) -> "LossConfig":
        """Raise ValueError naming ``train.loss.<field>``; returns self."""
        for name in ("w_cls", "w_l1", "w_iou", "lambda_aux", "w_class", "focal_gamma"):
            if float(getattr(self, name)) < 0:
                raise ValueError(f"train.loss.{name} must be >= 0, got {getattr(self, name)!r}")
        for name, options in (("cls_loss", CLS_LOSSES), ("giou_enclosing", GIOU_ENCLOSING),
                              ("giou_yaw", GIOU_YAW)):
            if getattr(self, name) not in options:
                raise ValueError(f"train.loss.{name} = {getattr(self, name)!r} is not one of "
                                 f"{list(options)}")
        return self


def model_preset(name: str, **overrides) -> ModelConfig:
    """``"paper"``: the paper's settings; ``"lite"``: a CPU-sized model on the same code path.

    The lite camera is the ImageNet-pretrained EfficientNet-Lite0 (t2s.models.efficientnet;
    ``camera_backbone="resnet"`` gives back the from-scratch ResNet-18 at width 16), meant for
    ``data.image_scale`` 0.5 (configs/lite.yaml): a pedestrian 1.75 m tall at 30 m is
    1495.5 px (VoD's focal length, P2) x 1.75 / 30 = 87 px at full resolution, 44 px at scale
    0.5, 5.5 cells of the finest camera level (stride 8); at 0.25 it would be 2.7 cells.
    """
    if name == "paper":
        cfg = ModelConfig()
    elif name == "lite":
        cfg = ModelConfig(dim=64, num_heads=4, num_layers=3, num_queries=30, ffn_dim=128,
                          dropout=0.0, text_encoder="small", camera_backbone="efficientnet_lite0",
                          camera_frozen_stages=1, topk_mode="straight_through",
                          camera_depth=18,
                          camera_base_channels=16, camera_levels=3, lidar_pillar=(0.32, 0.32),
                          lidar_bev_channels=(32, 64, 64), lidar_bev_blocks=(1, 2, 2),
                          lidar_levels=3, radar_pillar=(0.4, 0.4), radar_levels=1,
                          query_init="heatmap", heatmap_size=(32, 32))
    else:
        raise ValueError(f"unknown model preset {name!r}; choose 'paper' or 'lite'")
    cfg = dataclasses.replace(cfg, **overrides)
    return cfg.validate()
