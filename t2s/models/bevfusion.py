"""BEVFusion (Liu, Tang, Amini, Yang, Mao, Rus and Han, "BEVFusion: Multi-Task Multi-Sensor
Fusion with Unified Bird's-Eye View Representation", ICRA 2023; MIT HAN lab release) as a
grounding baseline (``model.head = "bevfusion"``, ``model.text_fpn = cross_attention``;
presets configs/baselines/bevfusion.yaml and bevfusion_paper.yaml, the paper's "BEVFusion,
C + R5, CLIP" row).

Path::

    prompts -> text encoder -> tokens                                        (B, Lt, C)
    image -> camera encoder (FPN) -> maps; radar (LiDAR) points -> BEV encoder -> maps
      -> text FPN cross-attention (t2s.models.text_fpn), every level of every sensor
    camera: levels upsampled to level 0 and summed                          (B, C, Hf, Wf)
      -> lift:  depthnet 1x1 conv -> D depth logits + C context
                alpha = softmax_D(logits)                                   (B, D, Hf, Wf)
                frustum features  f[d, i, j] = alpha[d, i, j] * c[:, i, j]  (B, D, Hf, Wf, C)
      -> splat: frustum point of (d, i, j) = the LiDAR point X with
                lidar2img @ [X; 1] = [u z_d, v z_d, z_d, 1]  (u, v) the cell centre's pixel
                BEV pool: f summed into the BEV cell of X (one height bin)  (B, C, ny, nx)
      -> downsample x2: conv 3x3 / conv 3x3 stride 2 / conv 3x3, each BN + ReLU (B, C, fy, fx)
    radar / LiDAR: levels upsampled to level 0, summed, resized to (fy, fx)  (B, C, fy, fx)
      -> ConvFuser: concat over the sensors -> conv 3x3 -> BN -> ReLU          (B, C, fy, fx)
      -> resized to the head grid ``heatmap_size`` -> CenterHead, top-K peaks (t2s.models.heads_bev)

The BEV pool grid ``(ny, nx)`` is the level-0 grid of the radar map (of the LiDAR map for a
model without radar): paper 256 x 256 (0.2 m), lite 128 x 128 (0.4 m), so the fused grid is
0.4 m / 0.8 m; the head grid is TSFormer's query heatmap (paper 0.8 m, lite 1.6 m).

Output: CenterPoint's layout (docs/interfaces.md, t2s.models.heads_bev): one "layer",
``logits (1, B, K)``, ``boxes (1, B, K, 8)``, ``class_logits (1, B, K, Ncls)``,
``ref_points (1, B, K, 3)``; ``extras`` ``heatmap`` (B, 1, H, W), ``dense``, ``modalities``,
``gates`` None, ``sampling`` {}.  Training: :class:`t2s.models.heads_bev.CenterPointCriterion`.

Modality dropout: with ``drop`` (inference) or ``batch["dropped"]`` (training-time, per
sample) a sensor's BEV map enters the ConvFuser as zeros (the fuser's input channels are
fixed by the sensors the model was built for); dropping every sensor is a ValueError.  A
model trained without ``train.modality_dropout`` has never seen a zero map there.

Depth bins (``model.depth_bins``, start / stop / step in metres, depths ``start + k step <
stop`` along the camera's optical axis): paper BEVFusion's 1-60 m in 0.5 m steps (118 bins);
lite 1-53 m in 2 m steps (26 bins: 1.25 head cells of 1.6 m a bin, about 4.5x less lift
memory than 118 bins; the point range ends at x = 51.2 m).

==============================================  ==========================================
follows BEVFusion (paper and release)           deviates / unsure (why)
==============================================  ==========================================
camera to BEV by lift-splat (its LSSTransform): BEV pooling in plain PyTorch (index_add
1x1 depthnet to D + C channels, softmax over     over chunks of depth bins) instead of the
the depth bins, outer product with the context, CUDA ``bev_pool`` kernel: the same sums,
frustum points through the calibration into     no precomputed intervals
the LiDAR frame, summed per BEV cell; one
height bin (zbound -10..10 m): z collapsed
frustum at ``linspace(0, W - 1, Wf)`` pixels    frustum at the feature cells' centres
from the camera2lidar / intrinsics / image-aug  ``((j + 0.5) W / Wf, (i + 0.5) H / Hf)``
matrices, six cameras                           (the samplers' convention), from the
                                                inverse of the batch's ``lidar2img`` (which
                                                carries resize and flip); one camera (VoD)
dbound 1-60 m, step 0.5 m (118 bins)            paper the same; lite 1-53 m, step 2 m (CPU)
vtransform on the neck's first (stride 8)       the shared FPN's levels upsampled to level
output; GeneralizedLSSFPN merges the levels     0 and summed first (every level and its text
into it                                         cross-attention reach the lift); lite level
                                                0 stride 8, tiny 16
vtransform ``downsample: 2`` (conv, stride-2    the same; pooled on the radar map's grid
conv, conv, BN + ReLU), camera BEV pooled at    (paper 0.2 m, lite 0.4 m), fused at twice
0.3 / 0.4 m and fused at the LiDAR BEV's 0.6 /  its cell
0.8 m
ConvFuser: concat, conv 3x3 (no bias), BN,      the same; camera, LiDAR and radar maps all
ReLU; camera 80 + LiDAR 256 channels -> 256     ``model.dim`` wide (the shared encoders)
DepthLSSTransform (camera+LiDAR configs): the   not built: the plain LSSTransform (its
projected LiDAR depth is an input of the        camera-only config); radar depth there would
depthnet                                        tie the camera branch to the radar, which
                                                can be dropped
BEV decoder SECOND + SECONDFPN, TransFusion     none (as the project's CenterPoint row):
head in the main configs; CenterHead configs    the fused map resized to ``heatmap_size`` and
(det/centerhead) in the release                 the CenterPoint head and criterion of
                                                t2s.models.heads_bev, K = ``num_queries``
                                                peaks (the paper's fairness rule)
Swin-T camera, sparse-voxel LiDAR               TSFormer's encoders (fairness rule)
text: none (a detector)                         the paper's rule: ``text_fpn`` cross-
                                                attention on every FPN level of camera and
                                                radar, before the lift and the fusion
sensors always present                          a dropped sensor's BEV is zeros in the
                                                ConvFuser (our choice, written above)
==============================================  ==========================================

Pure PyTorch; nothing compiled.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .conv import check_index
from .encoders import build_encoders, present_modalities
from .fusion import sample_keep
from .heads import HEADS, HeadSpec
from .heads_bev import CenterHead, centerpoint_criterion, peak_outputs, text_attended_maps
from .text_fpn import build_text_fpn

__all__ = ["LiftSplat", "ConvFuser", "BEVFusionGrounder", "frustum_pixels", "frustum_points",
           "bev_cells", "bev_pool", "merge_levels", "build_bevfusion", "Z_BOUND",
           "BEV_DOWNSAMPLE"]

Z_BOUND = (-10.0, 10.0)       # BEVFusion's zbound: one height bin of 20 m (z collapsed)
BEV_DOWNSAMPLE = 2            # BEVFusion's vtransform ``downsample``
POOL_CHUNK = 1 << 24          # at most this many frustum-feature numbers exist at once
BEV_SENSORS = ("radar", "lidar")   # whose level-0 grid is the pool grid, in this preference


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> list:
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True)]


def merge_levels(maps, size=None) -> torch.Tensor:
    """``[(B, C, H_l, W_l)]`` -> (B, C, H_0, W_0): the levels upsampled (bilinear) to level 0
    and summed; then resized to ``size`` (antialiased bilinear) when given and different."""
    x = maps[0]
    for y in maps[1:]:
        x = x + F.interpolate(y, size=x.shape[-2:], mode="bilinear", align_corners=False)
    if size is not None and tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False,
                          antialias=True)
    return x


# ---- the splat's geometry -----------------------------------------------------------------
def frustum_pixels(image_hw, feat_hw, device=None, dtype=torch.float32) -> torch.Tensor:
    """(Hf, Wf, 2) pixel ``(u, v)`` of each feature cell's centre in an ``image_hw`` image:
    ``((j + 0.5) W / Wf, (i + 0.5) H / Hf)`` (the samplers' cell convention)."""
    h, w = float(image_hw[0]), float(image_hw[1])
    hf, wf = int(feat_hw[0]), int(feat_hw[1])
    u = (torch.arange(wf, device=device, dtype=dtype) + 0.5) * (w / wf)            # (Wf,)
    v = (torch.arange(hf, device=device, dtype=dtype) + 0.5) * (h / hf)            # (Hf,)
    return torch.stack(torch.meshgrid(u, v, indexing="xy"), -1)                   # (Hf, Wf, 2)


def frustum_points(lidar2img: torch.Tensor, image_hw, feat_hw,
                   depths: torch.Tensor) -> torch.Tensor:
    """LiDAR-frame frustum points (B, D, Hf, Wf, 3) of ``lidar2img`` (B, 4, 4) and ``depths``
    (D,): for the cell centre pixel (u, v) and depth z the point X with
    ``lidar2img @ [X; 1] = [u z, v z, z, 1]``, i.e. ``inv(lidar2img) @ [u z, v z, z, 1]`` --
    the inverse of :func:`t2s.models.samplers.project_to_image` at that depth."""
    uv = frustum_pixels(image_hw, feat_hw, lidar2img.device)                     # (Hf, Wf, 2)
    z = depths.to(uv)[:, None, None, None]                                        # (D, 1, 1, 1)
    hom = torch.cat([uv[None] * z, z.expand(-1, *uv.shape[:2], 1),
                     torch.ones_like(z).expand(-1, *uv.shape[:2], 1)], -1)        # (D, Hf, Wf, 4)
    inv = torch.linalg.inv(lidar2img.double()).to(uv)                             # (B, 4, 4)
    return torch.einsum("bij,dhwj->bdhwi", inv[:, :3], hom)          # (B, D, Hf, Wf, 3)


def bev_cells(points: torch.Tensor, pc_range, grid, z_bound=Z_BOUND) -> torch.Tensor:
    """Flat BEV cell ``iy * nx + ix`` (long, same leading shape) of LiDAR points (..., 3) on the
    ``grid (ny, nx)`` over the point range's x / y; ``ny * nx`` (the dump cell) outside it or
    outside ``z_bound`` (BEVFusion's single height bin)."""
    ny, nx = int(grid[0]), int(grid[1])
    pr = torch.as_tensor(pc_range, dtype=points.dtype, device=points.device)
    size = points.new_tensor([nx, ny])
    cell = (pr[3:5] - pr[:2]) / size                                              # (2,) m
    ixy = torch.floor((points[..., :2] - pr[:2]) / cell)                          # (..., 2)
    z = points[..., 2]
    inside = ((ixy >= 0) & (ixy < size)).all(-1) & (z >= z_bound[0]) & (z < z_bound[1])
    flat = ixy[..., 1] * nx + ixy[..., 0]
    return torch.where(inside, flat, torch.full_like(flat, ny * nx)).long()


def bev_pool(depth: torch.Tensor, context: torch.Tensor, cells: torch.Tensor, grid,
             chunk: int = POOL_CHUNK) -> torch.Tensor:
    """BEVFusion's BEV pooling without its kernel: ``out[b, :, cell] = sum over the frustum
    points (d, i, j) of cell of depth[b, d, i, j] * context[b, :, i, j]``.

    depth (B, D, Hf, Wf), context (B, C, Hf, Wf), cells (B, D, Hf, Wf) from :func:`bev_cells`
    -> (B, C, ny, nx).  The frustum features (B, D', HfWf, C) are made for ``D'`` depth bins
    at a time (at most ``chunk`` numbers) and index-added into one row per cell (plus a dump
    row per sample for the points outside the grid)."""
    b, d, h, w = depth.shape
    c = context.shape[1]
    ny, nx = int(grid[0]), int(grid[1])
    n = ny * nx + 1                                               # cells + the dump cell
    ctx = context.flatten(2).transpose(1, 2)                      # (B, HW, C)
    prob = depth.flatten(2)                                       # (B, D, HW)
    offset = torch.arange(b, device=cells.device)[:, None, None] * n
    rows = cells.flatten(2) + offset                              # (B, D, HW) rows of `out`
    check_index(rows, b * n, "bev_pool (BEV cells of the frustum points)")
    out = ctx.new_zeros(b * n, c)
    step = max(1, chunk // max(1, b * h * w * c))
    for d0 in range(0, d, step):
        feats = prob[:, d0:d0 + step, :, None] * ctx[:, None]     # (B, D', HW, C) frustum
        out.index_add_(0, rows[:, d0:d0 + step].reshape(-1), feats.reshape(-1, c))
    out = out.view(b, n, c)[:, :-1]                               # (B, ny * nx, C)
    return out.transpose(1, 2).reshape(b, c, ny, nx)


class LiftSplat(nn.Module):
    """BEVFusion's LSSTransform: ``forward(x (B, C, Hf, Wf), lidar2img (B, 4, 4), image_hw)``
    -> (B, C, fy, fx) camera BEV on :attr:`out_grid` (module docstring).

    ``depth_bins`` (start, stop, step) m; ``grid`` (ny, nx) the pool grid over the x / y of
    ``pc_range``; ``downsample`` 1 or 2 (BEVFusion: 2)."""

    def __init__(self, dim: int, depth_bins, pc_range, grid, z_bound=Z_BOUND,
                 downsample: int = BEV_DOWNSAMPLE):
        super().__init__()
        start, stop, step = (float(v) for v in depth_bins)
        depths = torch.arange(start, stop, step, dtype=torch.float64).float()      # (D,)
        if len(depths) < 1 or start <= 0:
            raise ValueError(f"depth bins {tuple(depth_bins)}: need 0 < start < stop, step > 0")
        if downsample not in (1, 2):
            raise ValueError(f"LiftSplat downsample must be 1 or 2, got {downsample}")
        self.register_buffer("depths", depths, persistent=False)
        self.register_buffer("pc_range", torch.as_tensor(pc_range, dtype=torch.float32),
                             persistent=False)
        self.dim, self.num_depths = int(dim), len(depths)
        self.grid = (int(grid[0]), int(grid[1]))
        self.z_bound = tuple(float(v) for v in z_bound)
        self.depthnet = nn.Conv2d(dim, self.num_depths + dim, 1)
        self.downsample = (nn.Sequential(*_conv_bn_relu(dim, dim), *_conv_bn_relu(dim, dim, 2),
                                         *_conv_bn_relu(dim, dim))
                           if downsample == 2 else nn.Identity())
        self.out_grid = tuple(math.ceil(g / downsample) for g in self.grid)       # (fy, fx)

    def lift(self, x: torch.Tensor):
        """(B, C, Hf, Wf) -> depth distribution (B, D, Hf, Wf) (softmax over the bins) and
        context (B, C, Hf, Wf)."""
        y = self.depthnet(x)
        return y[:, :self.num_depths].softmax(1), y[:, self.num_depths:]

    def splat(self, depth: torch.Tensor, context: torch.Tensor, lidar2img: torch.Tensor,
              image_hw) -> torch.Tensor:
        """depth (B, D, Hf, Wf), context (B, C, Hf, Wf) -> pooled BEV (B, C, ny, nx)."""
        with torch.no_grad():                                     # the geometry is not learned
            pts = frustum_points(lidar2img.to(context), image_hw, depth.shape[-2:],
                                 self.depths)                     # (B, D, Hf, Wf, 3)
            cells = bev_cells(pts, self.pc_range, self.grid, self.z_bound)
        return bev_pool(depth, context, cells, self.grid)

    def forward(self, x: torch.Tensor, lidar2img: torch.Tensor, image_hw) -> torch.Tensor:
        return self.downsample(self.splat(*self.lift(x), lidar2img, image_hw))


class ConvFuser(nn.Module):
    """BEVFusion's ConvFuser: ``forward([(B, C_m, H, W)])`` -> ReLU(BN(conv3x3(concat))) (B,
    out, H, W)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.layers = nn.Sequential(*_conv_bn_relu(in_channels, out_channels))

    def forward(self, maps) -> torch.Tensor:
        return self.layers(torch.cat(list(maps), 1))


class BEVFusionGrounder(nn.Module):
    """See the module docstring; parts built by :func:`build_bevfusion` and passed in.
    ``forward(batch, drop=())`` as TSFormer's (docs/interfaces.md)."""

    sample_drops = True   # honours batch["dropped"] (training-time modality dropout)

    def __init__(self, encoders: dict, text_encoder: nn.Module, lift: LiftSplat,
                 fuser: ConvFuser, head: CenterHead, num_queries: int, pc_range, modalities,
                 grid=(64, 64), text_fpn: nn.Module | None = None, text_free: bool = False):
        super().__init__()
        mods = tuple(modalities)
        if "camera" not in mods or not set(BEV_SENSORS) & set(mods):
            raise ValueError(f"BEVFusion fuses the camera with a BEV sensor (lidar, radar), "
                             f"got {mods}")
        self.modalities = mods
        self.encoders = nn.ModuleDict(encoders)
        self.text_encoder = text_encoder
        self.text_fpn = text_fpn
        self.text_free = text_free
        self.lift, self.fuser, self.head = lift, fuser, head
        self.num_queries = int(num_queries)
        self.grid = tuple(int(v) for v in grid)                   # (ny, nx) of the head
        self.register_buffer("pc_range", torch.as_tensor(pc_range, dtype=torch.float32),
                             persistent=False)

    def sensor_bev(self, m: str, maps: list, batch: dict) -> torch.Tensor:
        """One present sensor's maps -> its BEV (B, C, fy, fx) on the fused grid."""
        if m != "camera":
            return merge_levels(maps, self.lift.out_grid)
        lidar2img = batch.get("lidar2img")
        if lidar2img is None:
            raise ValueError("BEVFusion's camera lift needs batch['lidar2img'] (drop the camera "
                             "with drop=('camera',) to run without it)")
        image_hw = batch.get("image_hw")
        if image_hw is None:
            image_hw = tuple(batch["images"].shape[-2:])
        lidar2img = torch.as_tensor(lidar2img, dtype=torch.float32, device=self.pc_range.device)
        return self.lift(merge_levels(maps), lidar2img, tuple(int(v) for v in image_hw))

    def fuse(self, bev: dict, keep) -> torch.Tensor:
        """{present sensor: (B, C, fy, fx)} -> ConvFuser over every built sensor, a dropped one
        (absent, or ``keep`` (B, M) False for that sample) as zeros -> (B, C, fy, fx)."""
        some = next(iter(bev.values()))
        maps = []
        for i, m in enumerate(self.modalities):
            x = bev.get(m)
            if x is None:
                x = torch.zeros_like(some)
            elif keep is not None:
                x = x * keep[:, i, None, None, None].to(x)
            maps.append(x)
        return self.fuser(maps)

    def forward(self, batch: dict, drop=()) -> dict:
        present = present_modalities(self.modalities, drop)
        feats = text_attended_maps(self, batch, present)
        keep = sample_keep(self.modalities, present, batch.get("dropped"), self.pc_range.device)
        bev = {m: self.sensor_bev(m, feats[m], batch) for m in present}
        fused = merge_levels([self.fuse(bev, keep)], self.grid)   # (B, C, H, W) head grid
        return peak_outputs(self.head(fused), self.num_queries, self.pc_range, present)


# ---- from the config --------------------------------------------------------------------------
def check_bevfusion(cfg) -> None:
    """``model.head = bevfusion`` needs the camera and a BEV sensor."""
    mods = cfg.modalities
    if "camera" not in mods or not set(BEV_SENSORS) & set(mods):
        raise ValueError(f"model.head = 'bevfusion' fuses the camera with a BEV sensor (lidar, "
                         f"radar), got model.sensors = {cfg.sensors!r}; use e.g. "
                         f"model.sensors=C+R5")


def pool_grid(encoders: dict) -> tuple:
    """(ny, nx) of the level-0 map of the radar encoder (else the LiDAR encoder)."""
    enc = next(encoders[m] for m in BEV_SENSORS if m in encoders)
    s = int(enc.strides[0])
    return math.ceil(enc.ny / s), math.ceil(enc.nx / s)


def build_bevfusion(cfg, text_encoder: nn.Module) -> BEVFusionGrounder:
    """BEVFusion from a validated :class:`t2s.models.config.ModelConfig`: the encoders of
    ``model.sensors``, ``text_fpn``, the lift (``depth_bins``) on the radar map's grid, the
    ConvFuser, the CenterPoint head (``num_classes``) on ``heatmap_size``, ``num_queries``
    peaks."""
    encoders = build_encoders(cfg)
    lift = LiftSplat(cfg.dim, cfg.depth_bins, cfg.point_range, pool_grid(encoders))
    fuser = ConvFuser(len(cfg.modalities) * cfg.dim, cfg.dim)
    return BEVFusionGrounder(encoders, text_encoder, lift, fuser,
                             CenterHead(cfg.dim, cfg.num_classes), cfg.num_queries,
                             cfg.point_range, cfg.modalities, grid=cfg.heatmap_size,
                             text_fpn=build_text_fpn(cfg), text_free=cfg.text_encoder == "none")


HEADS.register("bevfusion")(HeadSpec(model=build_bevfusion, criterion=centerpoint_criterion,
                                     check=check_bevfusion))
