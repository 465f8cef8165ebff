"""Point-cloud encoders (LiDAR, 4D radar) built on scatter-based pillarisation, pure PyTorch.

Pipeline of both encoders: points -> :func:`voxelize` (grid cell of every point by integer
arithmetic, one stable sort of the linear cell ids, cell index of every point by a cumulative
sum over cell starts, per-cell sums/maxima with ``index_add_`` / ``scatter_reduce``; no Python
loop over points) -> :class:`PillarFeatureNet` (a PointNet per pillar, max over its points)
-> :class:`PillarScatter` (dense BEV canvas) -> 2D CNN.  The encoders never build the canvas:
the first convolution after it is computed from the pillars (:func:`sparse_conv2d`, equal to
the dense convolution of the canvas), the CNNs run in channels-last memory and the maps leave
in contiguous NCHW.

BEV convention (docs/interfaces.md): maps index ``[b, c, iy, ix]``, ``ix`` along LiDAR +x
from ``x_min``, ``iy`` along LiDAR +y from ``y_min``; so a reference point normalised to the
point range is directly the (x, y) sampling location in [0, 1] of deformable attention.

Choice (documented departure from the paper): the paper voxelises LiDAR at 0.05 x 0.05 x 0.1 m
and encodes it with the SECOND sparse 3D backbone (FUTR3D's ``SparseEncoder``). Sparse 3D
convolution needs compiled ops (spconv / MinkowskiEngine), which this project does not use,
so the LiDAR branch is a dense pillar BEV network (PointPillars-style PFN + 2D CNN + FPN). It
gives the decoder the same thing SECOND + neck gives it: multi-level BEV maps over the point
range. The radar branch follows the paper (RadarFeatureNet PFN [32, 64] + PointPillarsScatter
at 0.2 m).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from .backbones import FPN
from .conv import check_index, pointwise_conv

__all__ = ["PAPER_POINT_RANGE", "Voxels", "voxelize", "grid_size", "scatter_mean", "scatter_max",
           "PillarFeatureNet", "PillarScatter", "sparse_conv2d", "BEVBackbone", "LidarEncoder", "RadarEncoder",
           "build_lidar_encoder", "build_radar_encoder"]

#: The paper's point range ``[x_min, y_min, z_min, x_max, y_max, z_max]`` (LiDAR frame, metres).
PAPER_POINT_RANGE = (0.0, -25.6, -3.0, 51.2, 25.6, 2.0)


def grid_size(point_range: Sequence[float], voxel_size: Sequence[float]) -> tuple[int, int, int]:
    """Cells ``(nx, ny, nz)`` of the grid; the range must be a whole number of cells."""
    if len(point_range) != 6 or len(voxel_size) != 3:
        raise ValueError(f"point_range needs 6 values and voxel_size 3, got {point_range}, {voxel_size}")
    out = []
    for a, lo, hi in zip("xyz", point_range[:3], point_range[3:]):
        v = voxel_size["xyz".index(a)]
        if not (hi > lo and v > 0):
            raise ValueError(f"bad {a} range/voxel size: [{lo}, {hi}] / {v}")
        n = (hi - lo) / v
        if abs(n - round(n)) > 1e-4:
            raise ValueError(f"{a} range [{lo}, {hi}] is not a whole number of {v} m cells ({n:.4f})")
        out.append(int(round(n)))
    return tuple(out)  # type: ignore[return-value]


@dataclass
class Voxels:
    """Result of :func:`voxelize` (P occupied cells, N' kept points).

    features: (N', F) the kept points' input features, grouped by cell (cells in ``coords``
        order, input order within a cell).
    batch: (N',) long, sample index of each kept point.
    point_voxel: (N',) long, index in 0..P-1 of the cell of each kept point.
    coords: (P, 4) long ``[b, iz, iy, ix]`` of each cell, sorted by (b, iz, iy, ix).
    counts: (P,) long, kept points per cell.
    keep: (N,) bool over the input points (inside the range, finite, within the cap).
    batch_size, grid (nx, ny, nz), point_range, voxel_size: the set-up.
    """

    features: torch.Tensor
    batch: torch.Tensor
    point_voxel: torch.Tensor
    coords: torch.Tensor
    counts: torch.Tensor
    keep: torch.Tensor
    batch_size: int
    grid: tuple[int, int, int]
    point_range: tuple[float, ...]
    voxel_size: tuple[float, ...]

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])


def _concat_batch(points: Sequence[torch.Tensor] | torch.Tensor, batch: torch.Tensor | None,
                  batch_size: int | None) -> tuple[torch.Tensor, torch.Tensor, int]:
    if isinstance(points, torch.Tensor):
        if points.dim() != 2:
            raise ValueError(f"points must be (N, F), got {tuple(points.shape)}")
        if batch is None:
            batch = torch.zeros(points.shape[0], dtype=torch.long, device=points.device)
        if batch_size is None:
            batch_size = int(batch.max()) + 1 if batch.numel() else 1
        return points, batch.long(), batch_size
    pts = list(points)
    if not pts:
        raise ValueError("voxelize: empty list of point clouds")
    for i, p in enumerate(pts):
        if p.dim() != 2 or p.shape[1] != pts[0].shape[1]:
            raise ValueError(f"point cloud {i} has shape {tuple(p.shape)}; expected (N, {pts[0].shape[1]})")
    b = torch.cat([torch.full((p.shape[0],), i, dtype=torch.long, device=p.device) for i, p in enumerate(pts)])
    return torch.cat(pts), b, len(pts)


def voxelize(points: Sequence[torch.Tensor] | torch.Tensor, point_range: Sequence[float],
             voxel_size: Sequence[float], batch: torch.Tensor | None = None,
             batch_size: int | None = None, max_points: int | None = None) -> Voxels:
    """Assign points to grid cells with tensor ops only.

    Args:
        points: list of B clouds ``(N_b, F)`` (columns 0-2 = x, y, z), or one ``(N, F)`` tensor
            with ``batch`` (N,) sample indices.
        point_range: ``[x_min, y_min, z_min, x_max, y_max, z_max]``; the range is half-open
            (a point at exactly ``x_max`` is outside) and points outside it are dropped, as are
            non-finite points.
        voxel_size: ``(vx, vy, vz)``; a pillar is a cell with ``vz = z_max - z_min``.
        max_points: optional cap per cell: the first ``max_points`` points of each cell in
            input order are kept (like hard voxelisation); without a cap (default) the result
            does not depend on the order of the points.
    """
    pts, b, B = _concat_batch(points, batch, batch_size)
    nx, ny, nz = grid_size(point_range, voxel_size)
    lo = torch.tensor(point_range[:3], dtype=pts.dtype, device=pts.device)
    hi = torch.tensor(point_range[3:], dtype=pts.dtype, device=pts.device)
    size = torch.tensor(voxel_size, dtype=pts.dtype, device=pts.device)
    xyz = pts[:, :3]
    idx = torch.floor((xyz - lo) / size).long()  # (N, 3) [ix, iy, iz]
    ngrid = torch.tensor([nx, ny, nz], device=pts.device)
    keep = (torch.isfinite(pts).all(1) & (xyz >= lo).all(1) & (xyz < hi).all(1)
            & (idx >= 0).all(1) & (idx < ngrid).all(1) & (b >= 0) & (b < B))
    kept = keep.nonzero().squeeze(1)  # (N',) positions in the input
    idx, bk = idx[kept], b[kept]
    key = ((bk * nz + idx[:, 2]) * ny + idx[:, 1]) * nx + idx[:, 0]  # (N',) linear cell id
    order = torch.sort(key, stable=True).indices  # grouped by cell, input order kept within a cell
    kept, key = kept[order], key[order]
    first = torch.ones_like(key, dtype=torch.bool)
    first[1:] = key[1:] != key[:-1]  # (N',) first point of each cell
    if max_points is not None:
        if max_points < 1:
            raise ValueError(f"max_points must be >= 1, got {max_points}")
        pos = torch.arange(len(key), device=key.device)
        start = torch.cummax(torch.where(first, pos, torch.zeros_like(pos)), 0).values
        within = pos - start < max_points  # rank of the point inside its cell
        keep[kept[~within]] = False
        kept, key, first = kept[within], key[within], first[within]
    inverse = torch.cumsum(first.long(), 0) - 1  # (N',) cell index 0..P-1
    ukey = key[first]  # (P,) sorted cell ids
    counts = torch.bincount(inverse, minlength=len(ukey))
    coords = torch.stack([ukey // (nz * ny * nx), (ukey // (ny * nx)) % nz, (ukey // nx) % ny, ukey % nx], 1)
    return Voxels(features=pts[kept], batch=b[kept], point_voxel=inverse, coords=coords, counts=counts,
                  keep=keep, batch_size=B, grid=(nx, ny, nz), point_range=tuple(float(v) for v in point_range),
                  voxel_size=tuple(float(v) for v in voxel_size))


def scatter_mean(values: torch.Tensor, index: torch.Tensor, num: int) -> torch.Tensor:
    """Mean of ``values (N, C)`` per group ``index (N,)`` -> ``(num, C)`` (0 for empty groups)."""
    s = values.new_zeros(num, values.shape[1]).index_add_(0, index, values)
    n = values.new_zeros(num).index_add_(0, index, torch.ones_like(index, dtype=values.dtype))
    return s / n.clamp(min=1).unsqueeze(1)


def scatter_max(values: torch.Tensor, index: torch.Tensor, num: int,
                counts: torch.Tensor | None = None) -> torch.Tensor:
    """Maximum of ``values (N, C)`` per group -> ``(num, C)`` (0 for empty groups).

    The gradient of a group's maximum is shared equally by the values equal to it (as
    ``scatter_reduce(..., "amax")`` does). With ``counts`` (``(num,)`` group sizes, every one
    >= 1, and ``index`` sorted, i.e. groups stored one after the other, as :func:`voxelize`
    leaves them) the maxima are segment reductions over contiguous rows: the same numbers and
    gradients, several times faster on CPU.
    """
    if counts is not None and len(counts) == num and num and bool((counts > 0).all()):
        return _SegmentMax.apply(values, index, counts)
    out = values.new_zeros(num, values.shape[1])
    return out.scatter_reduce(0, index.unsqueeze(1).expand_as(values), values, reduce="amax", include_self=False)


class _SegmentMax(torch.autograd.Function):
    """Maxima of consecutive row segments; backward shares each gradient among the ties."""

    @staticmethod
    def forward(ctx, values, index, counts):
        out = torch.segment_reduce(values, "max", lengths=counts, axis=0, unsafe=True)
        ctx.save_for_backward(values, index, counts, out)
        return out

    @staticmethod
    def backward(ctx, grad):
        values, index, counts, out = ctx.saved_tensors
        hit = (values == out.index_select(0, index)).to(grad.dtype)      # (N, C) ties, 0/1
        ties = grad.new_zeros(grad.shape).index_add_(0, index, hit)      # exact counts
        return hit.mul_((grad / ties).index_select(0, index)), None, None


def rows_linear(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``F.linear(x, weight)`` (no bias) for many rows of few features: ``x (N, Cin)``,
    ``weight (Cout, Cin)`` -> ``(N, Cout)``.

    The same product; only the layout of the transposed weight differs.  Made contiguous,
    it has autograd form the weight's gradient as ``x.t() @ grad`` where ``F.linear`` forms
    ``grad.t() @ x``: both are one long reduction over the N rows, but the second, with its
    output only Cin = 9 wide, took 116 ms against 18 ms on the LiDAR's 80,000 x 9 point
    inputs (batch 4, one thread, torch 2.13 CPU; benchmarks/RESULTS.md, issue 13).
    """
    return x @ weight.t().contiguous()


class _PointBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over points that falls back to running statistics for < 2 points in training
    (a radar frame can hold a single point in range)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x.shape[0] < 2:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                                False, 0.0, self.eps)
        return super().forward(x)


class PillarFeatureNet(nn.Module):
    """PointNet per pillar (PointPillars / FUTR3D's RadarFeatureNet layout).

    Each point's input is its raw features (times ``feature_scale``), its offset to the mean of
    its pillar's points (x, y, z) and its offset to the pillar centre (x, y). Layers are
    Linear (no bias) -> BatchNorm -> ReLU; every layer but the last outputs ``c/2`` channels and
    concatenates them with their per-pillar maximum (giving ``c``); the last layer outputs ``c``
    and its maximum over the pillar is the pillar feature.

    ``forward(voxels) -> (P, channels[-1])``.
    """

    def __init__(self, in_features: int, channels: Sequence[int] = (64,),
                 feature_scale: Sequence[float] | None = None,
                 with_cluster_offset: bool = True, with_centre_offset: bool = True):
        super().__init__()
        if not channels:
            raise ValueError("PillarFeatureNet needs at least one layer")
        self.in_features = in_features
        self.with_cluster_offset, self.with_centre_offset = with_cluster_offset, with_centre_offset
        scale = torch.ones(in_features) if feature_scale is None else torch.as_tensor(feature_scale, dtype=torch.float32)
        if scale.shape != (in_features,):
            raise ValueError(f"feature_scale needs {in_features} values, got {tuple(scale.shape)}")
        self.register_buffer("feature_scale", scale, persistent=False)
        cin = in_features + 3 * with_cluster_offset + 2 * with_centre_offset
        self.linears, self.norms = nn.ModuleList(), nn.ModuleList()
        for i, c in enumerate(channels):
            cout = c if i == len(channels) - 1 else c // 2
            self.linears.append(nn.Linear(cin, cout, bias=False))
            self.norms.append(_PointBatchNorm(cout, eps=1e-3, momentum=0.01))
            cin = c
        self.out_channels = channels[-1]

    def point_inputs(self, v: Voxels) -> torch.Tensor:
        """Augmented per-point inputs ``(N', F + 3 + 2)``."""
        f = v.features
        if f.shape[1] != self.in_features:
            raise ValueError(f"points have {f.shape[1]} features; this encoder expects {self.in_features}")
        parts = [f * self.feature_scale.to(f.dtype)]
        xyz = f[:, :3]
        if self.with_cluster_offset:
            parts.append(xyz - scatter_mean(xyz, v.point_voxel, v.num_voxels)[v.point_voxel])
        if self.with_centre_offset:
            c = v.coords[v.point_voxel]  # (N', 4) [b, iz, iy, ix]
            cx = (c[:, 3].to(f.dtype) + 0.5) * v.voxel_size[0] + v.point_range[0]
            cy = (c[:, 2].to(f.dtype) + 0.5) * v.voxel_size[1] + v.point_range[1]
            parts.append(torch.stack([xyz[:, 0] - cx, xyz[:, 1] - cy], 1))
        return torch.cat(parts, 1)

    def forward(self, v: Voxels) -> torch.Tensor:
        x = self.point_inputs(v)  # (N', Cin)
        for i, (lin, norm) in enumerate(zip(self.linears, self.norms)):
            x = F.relu(norm(rows_linear(x, lin.weight)))  # (N', c or c/2)
            m = scatter_max(x, v.point_voxel, v.num_voxels, v.counts)  # (P, .)
            if i < len(self.linears) - 1:
                x = torch.cat([x, m[v.point_voxel]], 1)
        return m  # (P, channels[-1])


class PillarScatter(nn.Module):
    """PointPillarsScatter: pillar features ``(P, C)`` at ``coords [b, 0, iy, ix]`` -> dense
    ``(B, C, ny, nx)`` canvas (zeros where no pillar)."""

    def __init__(self, nx: int, ny: int):
        super().__init__()
        self.nx, self.ny = nx, ny

    def forward(self, feats: torch.Tensor, coords: torch.Tensor, batch_size: int) -> torch.Tensor:
        _check_pillars(coords)
        flat = (coords[:, 0] * self.ny + coords[:, 2]) * self.nx + coords[:, 3]  # (P,)
        # one row of C values per cell (channels-last memory): pillars are copied as whole rows
        # and the convolutions that follow read this layout without a conversion
        canvas = feats.new_zeros(batch_size * self.ny * self.nx, feats.shape[1])
        canvas.index_copy_(0, flat, feats)
        return canvas.view(batch_size, self.ny, self.nx, -1).permute(0, 3, 1, 2)  # (B, C, ny, nx)


def _check_pillars(coords: torch.Tensor) -> None:
    if coords.numel() and int(coords[:, 1].max()) > 0:
        raise ValueError("PillarScatter takes pillars (one z cell); got voxels with iz > 0")


def sparse_conv2d(feats: torch.Tensor, coords: torch.Tensor, batch_size: int, ny: int, nx: int,
                  weight: torch.Tensor, bias: torch.Tensor | None = None, stride: int = 1,
                  padding: int | None = None, channels_last: bool = True) -> torch.Tensor:
    """``conv2d(PillarScatter(feats, coords), weight, bias, stride, padding)`` without the canvas.

    ``feats (P, Cin)`` of the pillars at ``coords (P, 4) [b, 0, iy, ix]`` (distinct cells) on a
    ``ny x nx`` grid; ``weight (Cout, Cin, k, k)``; zero padding ``padding`` (default ``k // 2``).
    Every empty cell of the canvas is zero, so each output cell is the sum over the pillars
    in its window of ``weight[:, :, dy, dx] @ feats[p]``: that sum is formed by scattering each
    pillar's ``k * k`` products into the output (``index_add_``), which costs ``P * k * k``
    products instead of one per output cell and tap. Returns the dense ``(B, Cout, Ho, Wo)``
    output, equal to the dense convolution up to float rounding, in channels-last memory (for
    convolutions that follow) or, ``channels_last=False``, contiguous NCHW (the reached cells'
    sums are formed as rows, then written into the channel planes: no transposing copy of
    the whole map).
    """
    _check_pillars(coords)
    cout, cin, kh, kw = weight.shape
    if feats.shape[1] != cin:
        raise ValueError(f"pillar features have {feats.shape[1]} channels, the kernel {cin}")
    pad = kh // 2 if padding is None else int(padding)
    ho, wo = (ny + 2 * pad - kh) // stride + 1, (nx + 2 * pad - kw) // stride + 1
    b, iy, ix = coords[:, 0], coords[:, 2], coords[:, 3]
    cells = batch_size * ho * wo                   # one past the last cell: "no target"
    if stride == 1:
        # every pillar reaches its k x k window: all products in one matmul, the few that
        # fall off the map sent to the extra row `cells` (dropped)
        dy = torch.arange(kh, device=b.device).repeat_interleave(kw)
        dx = torch.arange(kw, device=b.device).repeat(kh)
        ty, tx = iy[:, None] + (pad - dy), ix[:, None] + (pad - dx)              # (P, k*k)
        ok = (ty >= 0) & (tx >= 0) & (ty < ho) & (tx < wo)
        targets = [torch.where(ok, (b[:, None] * ho + ty) * wo + tx, cells).reshape(-1)]
        products = [(feats @ weight.permute(1, 2, 3, 0).reshape(cin, kh * kw * cout))
                    .reshape(-1, cout)]
    else:  # about (k / stride)^2 taps per pillar: each tap's pillars gathered
        targets, products = [], []
        for dy in range(kh):
            for dx in range(kw):
                # output row oy reads input row oy * stride + dy - pad
                ty, tx = iy + (pad - dy), ix + (pad - dx)
                ok = (ty >= 0) & (tx >= 0) & (ty < ho * stride) & (tx < wo * stride)
                ok &= (ty % stride == 0) & (tx % stride == 0)
                sel = ok.nonzero().squeeze(1)
                if len(sel):
                    targets.append((b[sel] * ho + ty[sel] // stride) * wo + tx[sel] // stride)
                    # index_select, not feats[sel]: its backward is an index_add_ where
                    # indexing's is an accumulating index_put_, 1.5x slower here (9 taps)
                    products.append(feats.index_select(0, sel) @ weight[:, :, dy, dx].t())
    for tgt in targets:
        check_index(tgt, cells + 1, "sparse_conv2d (output cells of the pillars)")
    if channels_last:
        out = feats.new_zeros(cells + 1, cout)
        for tgt, prod in zip(targets, products):
            out.index_add_(0, tgt, prod)
        out = out[:cells].view(batch_size, ho, wo, cout).permute(0, 3, 1, 2)
    else:
        out = feats.new_zeros(batch_size, cout, ho * wo)
        if targets:
            reached, row = torch.unique(torch.cat(targets), return_inverse=True)
            sums = feats.new_zeros(len(reached), cout).index_add_(0, row, torch.cat(products))
            if int(reached[-1]) == cells:           # the "no target" row
                reached, sums = reached[:-1], sums[:-1]
            out[reached // (ho * wo), :, reached % (ho * wo)] = sums
        out = out.view(batch_size, cout, ho, wo)
    return out if bias is None else out + bias.view(1, -1, 1, 1)


def _conv_bn_relu(cin: int, cout: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    conv = (pointwise_conv(cin, cout, stride, bias=False) if kernel == 1 else   # t2s.models.conv
            nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False))
    return nn.Sequential(conv,
                         nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01), nn.ReLU(inplace=True))


class BEVBackbone(nn.Module):
    """SECOND/PointPillars-style 2D BEV CNN: stages of [3x3 conv (stride s) + (n-1) 3x3 convs],
    each conv followed by BN and ReLU. ``forward (B, Cin, ny, nx) -> list of stage outputs``."""

    def __init__(self, in_channels: int, channels: Sequence[int] = (64, 128, 256),
                 blocks: Sequence[int] = (3, 5, 5), strides: Sequence[int] = (2, 2, 2)):
        super().__init__()
        if not (len(channels) == len(blocks) == len(strides)) or not channels:
            raise ValueError(f"BEV channels/blocks/strides must have one equal, non-zero length: "
                             f"{channels}, {blocks}, {strides}")
        self.stages = nn.ModuleList()
        cin = in_channels
        for c, n, s in zip(channels, blocks, strides):
            if n < 1:
                raise ValueError(f"every BEV stage needs >= 1 conv, got {blocks}")
            self.stages.append(nn.Sequential(_conv_bn_relu(cin, c, s), *[_conv_bn_relu(c, c) for _ in range(n - 1)]))
            cin = c
        self.channels = list(channels)
        self.strides = [int(torch.tensor(list(strides[:i + 1])).prod()) for i in range(len(strides))]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs

    def forward_pillars(self, feats: torch.Tensor, coords: torch.Tensor, batch_size: int,
                        ny: int, nx: int) -> list[torch.Tensor]:
        """``forward(PillarScatter(ny=ny, nx=nx)(feats, coords, batch_size))``, with the first
        convolution computed from the pillars (:func:`sparse_conv2d`; no dense canvas)."""
        first = self.stages[0][0]                       # conv, BN, ReLU
        conv = first[0]
        x = sparse_conv2d(feats, coords, batch_size, ny, nx, conv.weight, conv.bias,
                          conv.stride[0], conv.padding[0])
        x = self.stages[0][1:](first[1:](x))
        outs = [x]
        for stage in self.stages[1:]:
            x = stage(x)
            outs.append(x)
        return outs


class LidarEncoder(nn.Module):
    """LiDAR branch: pillars -> PFN -> BEV canvas -> BEV CNN -> FPN.

    ``forward(points: list of B tensors (N_b, 4) [x y z reflectance], LiDAR frame)`` ->
    list of ``num_levels`` maps ``(B, out_channels, ny / s_l, nx / s_l)`` (``strides`` gives
    ``s_l`` in pillars). Reflectance is multiplied by ``reflectance_scale`` (VoD stores 1..255).
    Replaces the paper's SECOND sparse backbone (see the module docstring).
    """

    def __init__(self, point_range: Sequence[float] = PAPER_POINT_RANGE,
                 pillar_size: Sequence[float] = (0.16, 0.16), pfn_channels: Sequence[int] = (64,),
                 bev_channels: Sequence[int] = (64, 128, 256), bev_blocks: Sequence[int] = (3, 5, 5),
                 bev_strides: Sequence[int] = (2, 2, 2), out_channels: int = 256, num_levels: int = 4,
                 max_points_per_pillar: int | None = None, reflectance_scale: float = 1.0 / 255.0):
        super().__init__()
        self.point_range = tuple(float(v) for v in point_range)
        self.voxel_size = (float(pillar_size[0]), float(pillar_size[1]), self.point_range[5] - self.point_range[2])
        self.nx, self.ny, _ = grid_size(self.point_range, self.voxel_size)
        self.max_points = max_points_per_pillar
        self.pfn = PillarFeatureNet(4, pfn_channels, feature_scale=(1.0, 1.0, 1.0, reflectance_scale))
        self.scatter = PillarScatter(self.nx, self.ny)
        self.bev = BEVBackbone(self.pfn.out_channels, bev_channels, bev_blocks, bev_strides)
        if num_levels < len(bev_channels):
            raise ValueError(f"LiDAR num_levels ({num_levels}) must be >= the number of BEV stages "
                             f"({len(bev_channels)}); shorten bev_channels/bev_blocks/bev_strides")
        self.neck = FPN(self.bev.channels, out_channels, num_levels)
        self.out_channels, self.num_levels = out_channels, num_levels
        self.strides = self.bev.strides + [self.bev.strides[-1] * 2 ** (i + 1)
                                           for i in range(num_levels - len(bev_channels))]

    def bev_canvas(self, points: Sequence[torch.Tensor]) -> torch.Tensor:
        """The scattered pillar features ``(B, pfn_channels[-1], ny, nx)``."""
        dev = self.pfn.linears[0].weight.device
        v = voxelize([p.to(dev, torch.float32) for p in points], self.point_range, self.voxel_size,
                     max_points=self.max_points)
        return self.scatter(self.pfn(v), v.coords, v.batch_size)

    def forward(self, points: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """``neck(bev(bev_canvas(points)))``; the canvas is never built (first BEV convolution
        from the pillars, :meth:`BEVBackbone.forward_pillars`)."""
        dev = self.pfn.linears[0].weight.device
        v = voxelize([p.to(dev, torch.float32) for p in points], self.point_range, self.voxel_size,
                     max_points=self.max_points)
        outs = self.neck(self.bev.forward_pillars(self.pfn(v), v.coords, v.batch_size,
                                                  self.ny, self.nx))
        return [o.contiguous() for o in outs]  # the CNN runs channels-last; maps leave NCHW


class RadarEncoder(nn.Module):
    """Radar branch (paper / FUTR3D): RadarFeatureNet PFN ([32, 64], max per pillar) on the 7
    radar features ``[x y z RCS v_r v_r_comp time]`` plus pillar offsets -> PointPillarsScatter
    BEV at ``pillar_size`` (paper 0.2 m) -> optional ``proj_kernel`` x ``proj_kernel`` conv + BN +
    ReLU to ``out_channels`` (``None`` keeps the PFN channels; kernel 3 spreads the sparse radar
    pillars a little, 1 is ~9x cheaper) -> ``num_levels`` maps (extra levels by stride-2 convs).

    ``forward(points: list of B tensors (M_b, 7), xyz in the LiDAR frame)`` ->
    list of ``(B, C, ny / 2^l, nx / 2^l)``.
    """

    def __init__(self, point_range: Sequence[float] = PAPER_POINT_RANGE,
                 pillar_size: Sequence[float] = (0.2, 0.2), in_features: int = 7,
                 pfn_channels: Sequence[int] = (32, 64), out_channels: int | None = None,
                 num_levels: int = 1, max_points_per_pillar: int | None = None,
                 feature_scale: Sequence[float] | None = None, proj_kernel: int = 3):
        super().__init__()
        self.point_range = tuple(float(v) for v in point_range)
        self.voxel_size = (float(pillar_size[0]), float(pillar_size[1]), self.point_range[5] - self.point_range[2])
        self.nx, self.ny, _ = grid_size(self.point_range, self.voxel_size)
        self.max_points = max_points_per_pillar
        if proj_kernel not in (1, 3, 5):
            raise ValueError(f"radar proj_kernel must be 1, 3 or 5, got {proj_kernel}")
        self.pfn = PillarFeatureNet(in_features, pfn_channels, feature_scale=feature_scale)
        self.scatter = PillarScatter(self.nx, self.ny)
        c = self.pfn.out_channels
        self.proj = None if out_channels is None else _conv_bn_relu(c, out_channels, kernel=proj_kernel)
        c = c if out_channels is None else out_channels
        if num_levels < 1:
            raise ValueError(f"radar num_levels must be >= 1, got {num_levels}")
        self.extra = nn.ModuleList(_conv_bn_relu(c, c, 2) for _ in range(num_levels - 1))
        self.out_channels, self.num_levels = c, num_levels
        self.strides = [2 ** i for i in range(num_levels)]

    def forward(self, points: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        dev = self.pfn.linears[0].weight.device
        v = voxelize([p.to(dev, torch.float32) for p in points], self.point_range, self.voxel_size,
                     max_points=self.max_points)
        if self.proj is not None:  # proj(PillarScatter(...)), its convolution from the pillars
            conv = self.proj[0]
            x = self.proj[1:](sparse_conv2d(self.pfn(v), v.coords, v.batch_size, self.ny, self.nx,
                                            conv.weight, conv.bias, channels_last=False))
        else:
            x = self.scatter(self.pfn(v), v.coords, v.batch_size)  # (B, 64, ny, nx)
        outs = [x]
        for conv in self.extra:
            outs.append(conv(outs[-1]))
        return [o.contiguous() for o in outs]  # channels-last inside; maps leave NCHW


def build_lidar_encoder(**kw) -> LidarEncoder:
    """``LidarEncoder(**kw)``; see its arguments."""
    return LidarEncoder(**kw)


def build_radar_encoder(**kw) -> RadarEncoder:
    """``RadarEncoder(**kw)``; see its arguments."""
    return RadarEncoder(**kw)
