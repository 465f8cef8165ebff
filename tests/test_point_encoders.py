"""Scatter pillarisation against naive loops; LiDAR and radar BEV encoders."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from t2s.models.point_encoders import (PAPER_POINT_RANGE, LidarEncoder, PillarFeatureNet, RadarEncoder,
                                       grid_size, scatter_max, voxelize)

torch.set_num_threads(1)
RANGE = (0.0, -4.0, -3.0, 8.0, 4.0, 2.0)
PILLAR = (1.0, 1.0, 5.0)


def _cloud(n: int, seed: int, feats: int = 4) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-1.0, -5.0, -3.5] + [0.0] * (feats - 3))
    span = torch.tensor([10.0, 10.0, 6.0] + [1.0] * (feats - 3))
    return torch.rand(n, feats, generator=g) * span + lo  # some points outside RANGE


def _naive_cells(clouds, point_range, voxel_size):
    """Loop over points: {(b, iz, iy, ix): [point rows]} of the points inside the range."""
    cells: dict[tuple, list] = {}
    for b, pts in enumerate(clouds):
        for p in pts.tolist():
            if not all(point_range[i] <= p[i] < point_range[i + 3] for i in range(3)):
                continue
            ix, iy, iz = (math.floor((p[i] - point_range[i]) / voxel_size[i]) for i in range(3))
            cells.setdefault((b, iz, iy, ix), []).append(p)
    return cells


def test_voxelize_matches_naive_loop():
    clouds = [_cloud(300, 0), _cloud(200, 1)]
    v = voxelize(clouds, RANGE, (1.0, 1.0, 2.5))
    cells = _naive_cells(clouds, RANGE, (1.0, 1.0, 2.5))
    got = {tuple(c): int(n) for c, n in zip(v.coords.tolist(), v.counts.tolist())}
    assert got == {k: len(p) for k, p in cells.items()}
    assert v.coords.tolist() == sorted(v.coords.tolist())  # sorted by (b, iz, iy, ix)
    assert int(v.keep.sum()) == sum(len(p) for p in cells.values()) == v.features.shape[0]
    # each kept point sits in its cell, and per-cell maxima equal the loop's maxima
    for i in range(v.features.shape[0]):
        assert tuple(v.coords[v.point_voxel[i]].tolist())[0] == int(v.batch[i])
    mx = scatter_max(v.features, v.point_voxel, v.num_voxels)
    for j, c in enumerate(v.coords.tolist()):
        ref = torch.tensor(cells[tuple(c)]).max(0).values
        assert torch.allclose(mx[j], ref)


def test_pfn_inputs_and_output_match_naive_loop():
    clouds = [_cloud(150, 2), _cloud(150, 3)]
    v = voxelize(clouds, RANGE, PILLAR)
    torch.manual_seed(0)
    pfn = PillarFeatureNet(4, (32, 64), feature_scale=(1.0, 1.0, 1.0, 0.5))
    for n in pfn.norms:  # non-trivial eval-mode statistics
        n.running_mean.uniform_(-0.5, 0.5)
        n.running_var.uniform_(0.5, 2.0)
    pfn.eval()
    inputs, out = pfn.point_inputs(v), pfn(v)
    assert inputs.shape == (v.features.shape[0], 4 + 3 + 2)
    cells = _naive_cells(clouds, RANGE, PILLAR)

    def layer(i, x):
        lin, bn = pfn.linears[i], pfn.norms[i]
        return torch.relu((x @ lin.weight.T - bn.running_mean) / torch.sqrt(bn.running_var + bn.eps)
                          * bn.weight + bn.bias)

    with torch.no_grad():
        for j, (b, iz, iy, ix) in enumerate(v.coords.tolist()):
            p = torch.tensor(cells[(b, iz, iy, ix)])
            cx, cy = RANGE[0] + (ix + 0.5) * PILLAR[0], RANGE[1] + (iy + 0.5) * PILLAR[1]
            x = torch.cat([p * torch.tensor([1.0, 1.0, 1.0, 0.5]), p[:, :3] - p[:, :3].mean(0),
                           p[:, :1] - cx, p[:, 1:2] - cy], 1)
            rows = (v.point_voxel == j).nonzero().squeeze(1)
            assert torch.allclose(inputs[rows], x, atol=1e-5)  # same order: input order kept
            h = layer(0, x)
            h = torch.cat([h, h.max(0).values.expand_as(h)], 1)
            assert torch.allclose(out[j], layer(1, h).max(0).values, atol=1e-5)


def test_points_outside_range_and_nonfinite_dropped():
    pts = torch.tensor([
        [0.0, 0.0, 0.0, 1.0],      # x = x_min: inside
        [-0.01, 0.0, 0.0, 1.0],    # x < x_min
        [8.0, 0.0, 0.0, 1.0],      # x = x_max: outside (half-open)
        [7.99, 3.99, 1.99, 1.0],   # inside, last cell
        [1.0, 4.0, 0.0, 1.0],      # y = y_max
        [1.0, -4.01, 0.0, 1.0],    # y < y_min
        [1.0, 0.0, 2.0, 1.0],      # z = z_max
        [1.0, 0.0, -3.01, 1.0],    # z < z_min
        [float("nan"), 0.0, 0.0, 1.0],
        [1.0, 0.0, 0.0, float("inf")],
    ])
    v = voxelize([pts], RANGE, PILLAR)
    assert v.keep.tolist() == [True, False, False, True] + [False] * 6
    assert v.coords.tolist() == [[0, 0, 4, 0], [0, 0, 7, 7]]


def test_cap_keeps_first_points_in_input_order():
    clouds = [_cloud(400, 4)]
    cells = _naive_cells(clouds, RANGE, PILLAR)
    assert max(len(p) for p in cells.values()) > 3  # the cap bites somewhere
    v = voxelize(clouds, RANGE, PILLAR, max_points=3)
    got = {tuple(c): int(n) for c, n in zip(v.coords.tolist(), v.counts.tolist())}
    assert got == {k: min(3, len(p)) for k, p in cells.items()}
    for j, c in enumerate(v.coords.tolist()):
        rows = (v.point_voxel == j).nonzero().squeeze(1)
        assert torch.equal(v.features[rows], torch.tensor(cells[tuple(c)][:3]))
    assert int(v.keep.sum()) == v.features.shape[0]
    with pytest.raises(ValueError, match="max_points"):
        voxelize(clouds, RANGE, PILLAR, max_points=0)


def test_batch_separation_and_single_equals_batched():
    a, b = _cloud(200, 5), _cloud(200, 6)
    v = voxelize([a, a], RANGE, PILLAR)
    half = v.num_voxels // 2
    assert torch.equal(v.coords[:half, 1:], v.coords[half:, 1:])
    assert v.coords[:half, 0].eq(0).all() and v.coords[half:, 0].eq(1).all()
    torch.manual_seed(0)
    enc = LidarEncoder(RANGE, (0.5, 0.5), pfn_channels=(16,), bev_channels=(16, 32), bev_blocks=(1, 1),
                       bev_strides=(1, 2), out_channels=16, num_levels=3).eval()
    both = enc([a, b])
    alone = enc([b])
    assert all(torch.allclose(x[1:], y, atol=1e-5) for x, y in zip(both, alone))
    assert not torch.allclose(both[0][0], both[0][1])


def test_permutation_invariance():
    pts = _cloud(500, 7)
    perm = torch.randperm(500, generator=torch.Generator().manual_seed(1))
    v1, v2 = voxelize([pts], RANGE, PILLAR), voxelize([pts[perm]], RANGE, PILLAR)
    assert torch.equal(v1.coords, v2.coords) and torch.equal(v1.counts, v2.counts)
    torch.manual_seed(0)
    radar = RadarEncoder(RANGE, (0.5, 0.5), in_features=7, out_channels=8).eval()
    r = _cloud(500, 8, feats=7)
    assert torch.allclose(radar([r])[0], radar([r[perm]])[0], atol=1e-5)
    torch.manual_seed(0)
    pfn = PillarFeatureNet(4, (8,)).eval()
    assert torch.allclose(pfn(v1), pfn(v2), atol=1e-5)


def test_bev_orientation_x_to_ix_y_to_iy():
    torch.manual_seed(0)
    enc = LidarEncoder(PAPER_POINT_RANGE, (0.4, 0.4), pfn_channels=(8,), bev_channels=(8,), bev_blocks=(1,),
                       bev_strides=(1,), out_channels=8, num_levels=1).eval()
    assert (enc.nx, enc.ny) == (128, 128)

    def cell(x, y):
        canvas = enc.bev_canvas([torch.tensor([[x, y, 0.0, 100.0], [x + 0.01, y + 0.01, 0.5, 50.0]])])
        nz = canvas[0].abs().sum(0).nonzero().tolist()
        assert len(nz) == 1
        return tuple(nz[0])  # (iy, ix)

    assert cell(10.1, -3.1) == (math.floor((-3.1 + 25.6) / 0.4), math.floor(10.1 / 0.4))
    (iy0, ix0), (iy1, ix1), (iy2, ix2) = cell(5.1, 0.1), cell(20.1, 0.1), cell(5.1, 12.1)
    assert ix1 > ix0 and iy1 == iy0  # +x -> larger ix
    assert iy2 > iy0 and ix2 == ix0  # +y -> larger iy
    radar = RadarEncoder().eval()
    assert (radar.nx, radar.ny) == (256, 256)  # 0.2 m pillars over the paper range
    bev = radar([torch.tensor([[0.3, 25.5, 0.0, 5.0, 1.0, 1.0, 0.0]])])[0]
    assert bev.shape == (1, 64, 256, 256)
    assert bev[0].abs().sum(0).nonzero().tolist() == [[255, 1]]


def test_lidar_encoder_shapes_and_gradients():
    enc = LidarEncoder(PAPER_POINT_RANGE, (0.8, 0.8), pfn_channels=(16,), bev_channels=(16, 32, 64),
                       bev_blocks=(1, 1, 1), bev_strides=(1, 2, 2), out_channels=32, num_levels=4)
    pts = [torch.rand(300, 4) * torch.tensor([51.2, 51.2, 5.0, 255.0]) + torch.tensor([0.0, -25.6, -3.0, 0.0]),
           torch.zeros(0, 4)]  # an empty cloud is fine
    out = enc(pts)
    assert enc.strides == [1, 2, 4, 8]
    assert [tuple(o.shape) for o in out] == [(2, 32, 64, 64), (2, 32, 32, 32), (2, 32, 16, 16), (2, 32, 8, 8)]
    sum(o.sum() for o in out).backward()
    assert all(p.grad is not None for p in enc.parameters())
    with pytest.raises(ValueError, match="num_levels"):
        LidarEncoder(bev_channels=(8, 8), bev_blocks=(1, 1), bev_strides=(1, 2), num_levels=1)
    with pytest.raises(ValueError, match="features"):
        enc([torch.zeros(5, 7)])


def test_radar_encoder_defaults_and_small_inputs():
    enc = RadarEncoder(out_channels=None, num_levels=2)
    assert enc.pfn.out_channels == 64
    assert enc.pfn.linears[0].in_features == 7 + 3 + 2 and enc.pfn.linears[0].out_features == 16
    assert enc.pfn.linears[1].in_features == 32 and enc.pfn.linears[1].out_features == 64
    enc.train()
    one = [torch.tensor([[10.0, 1.0, 0.0, 3.0, -2.0, 0.5, 0.0]])]  # a single point, training mode
    out = enc(one)
    assert [tuple(o.shape) for o in out] == [(1, 64, 256, 256), (1, 64, 128, 128)]
    assert torch.isfinite(out[0]).all()
    empty = enc([torch.zeros(0, 7), torch.zeros(0, 7)])
    assert empty[0].shape == (2, 64, 256, 256) and torch.isfinite(empty[0]).all()
    cheap = RadarEncoder(pillar_size=(0.8, 0.8), out_channels=16, proj_kernel=1)
    assert cheap.proj[0].kernel_size == (1, 1) and cheap(one)[0].shape == (1, 16, 64, 64)
    with pytest.raises(ValueError, match="proj_kernel"):
        RadarEncoder(out_channels=16, proj_kernel=2)


def test_grid_size_checks():
    assert grid_size(PAPER_POINT_RANGE, (0.16, 0.16, 5.0)) == (320, 320, 1)
    assert grid_size(PAPER_POINT_RANGE, (0.05, 0.05, 0.1)) == (1024, 1024, 50)
    with pytest.raises(ValueError, match="whole number"):
        grid_size(PAPER_POINT_RANGE, (0.3, 0.3, 5.0))


def test_real_vod_lidar_frame(vod_example):
    from t2s.data.kitti import read_points

    path = vod_example / "lidar" / "training" / "velodyne" / "00549.bin"
    pts = read_points(path, 4)
    r = np.asarray(PAPER_POINT_RANGE)
    inside = np.all((pts[:, :3] >= r[:3]) & (pts[:, :3] < r[3:]), axis=1)
    v = voxelize([torch.from_numpy(pts)], PAPER_POINT_RANGE, (0.16, 0.16, 5.0))
    assert int(v.keep.sum()) == int(inside.sum()) > 1000
    cells = np.unique(np.floor((pts[inside, :2] - r[:2]) / 0.16).astype(np.int64), axis=0)
    assert v.num_voxels == len(cells)
