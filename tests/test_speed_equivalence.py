"""The training speed-ups compute what the code before them computed.

Each rewritten computation is compared with a frozen copy of the code it replaced (the
``old_*`` functions below, as they were in revision 7de488b), on tiny shapes: outputs and
gradients to the stated tolerance (float64: 1e-10; float32: 1e-5 relative), plus
``torch.autograd.gradcheck`` of the rewritten deformable attention in float64.
"""
from __future__ import annotations

import copy

import pytest

import torch
import torch.nn.functional as F

from t2s.models.point_encoders import (LidarEncoder, RadarEncoder, scatter_max, sparse_conv2d,
                                      voxelize)
from t2s.models.deform_attn import flatten_maps, ms_deform_attn, ms_deform_attn_maps, tap
from t2s.models.samplers import DeformBranch, SamplerContext, anchor_2d, build_sampler

F64 = dict(rtol=1e-10, atol=1e-10)
F32 = dict(rtol=1e-5, atol=1e-5)


# -- frozen reference code (7de488b) ----------------------------------------------------------
def old_deform_branch(br: DeformBranch, query, anchor, maps, visible=None, gate=None,
                      gate_mode=None):
    """DeformBranch.forward of 7de488b: project every map position, then sample."""
    flat, shapes = flatten_maps(maps)
    b, nq, _ = query.shape
    hh, nl, npt = br.heads, br.levels, br.points
    value = br.value_proj(flat).view(b, flat.shape[1], hh, br.dim // hh)
    delta = br.offsets(query).view(b, nq, hh, nl, npt, 2)
    raw = br.weights(query).view(b, nq, hh, nl * npt)
    if gate is not None and gate_mode == "before":
        raw = raw * gate[:, :, None, None]
    attn = raw.softmax(-1)
    if gate is not None and gate_mode == "after":
        attn = attn * gate[:, :, None, None]
    attn = attn.view(b, nq, hh, nl, npt)
    omega = torch.tensor([[w, h] for h, w in shapes], dtype=query.dtype)
    loc = anchor[:, :, None, None, None, :] + delta / omega[None, None, None, :, None, :]
    out = br.out_proj(ms_deform_attn(value, shapes, loc, attn))
    if visible is not None:
        out = out * visible.unsqueeze(-1).to(out)
    return out, loc, attn


def old_pillar_scatter(feats, coords, batch_size, ny, nx):
    """PillarScatter.forward of 7de488b (channel-first canvas)."""
    flat = (coords[:, 0] * ny + coords[:, 2]) * nx + coords[:, 3]
    canvas = feats.new_zeros(feats.shape[1], batch_size * ny * nx)
    canvas = canvas.index_copy(1, flat, feats.t())
    return canvas.view(-1, batch_size, ny, nx).transpose(0, 1)


def old_scatter_max(values, index, num):
    """scatter_max of 7de488b."""
    out = values.new_zeros(num, values.shape[1])
    return out.scatter_reduce(0, index.unsqueeze(1).expand_as(values), values, reduce="amax",
                              include_self=False)


def old_pfn(pfn, v):
    """PillarFeatureNet.forward of 7de488b."""
    x = pfn.point_inputs(v)
    for i, (lin, norm) in enumerate(zip(pfn.linears, pfn.norms)):
        x = F.relu(norm(lin(x)))
        m = old_scatter_max(x, v.point_voxel, v.num_voxels)
        if i < len(pfn.linears) - 1:
            x = torch.cat([x, m[v.point_voxel]], 1)
    return m


def old_lidar_forward(enc: LidarEncoder, points):
    v = voxelize(points, enc.point_range, enc.voxel_size, max_points=enc.max_points)
    return enc.neck(enc.bev(old_pillar_scatter(old_pfn(enc.pfn, v), v.coords, v.batch_size,
                                               enc.ny, enc.nx)))


def old_radar_forward(enc: RadarEncoder, points):
    v = voxelize(points, enc.point_range, enc.voxel_size, max_points=enc.max_points)
    x = old_pillar_scatter(old_pfn(enc.pfn, v), v.coords, v.batch_size, enc.ny, enc.nx)
    if enc.proj is not None:
        x = enc.proj(x)
    outs = [x]
    for conv in enc.extra:
        outs.append(conv(outs[-1]))
    return outs


# -- helpers -----------------------------------------------------------------------------------
def _maps(shapes, b, c, dtype, seed=0, grad=False):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(b, c, h, w, generator=g, dtype=dtype).requires_grad_(grad)
            for h, w in shapes]


def _locs(b, nq, hh, nl, npt, dtype, seed=1):
    g = torch.Generator().manual_seed(seed)
    loc = torch.rand(b, nq, hh, nl, npt, 2, generator=g, dtype=dtype) * 1.4 - 0.2  # some outside
    w = torch.rand(b, nq, hh, nl, npt, generator=g, dtype=dtype)
    return loc, w / w.sum((-1, -2), keepdim=True)


# -- deformable attention: sample, then project ------------------------------------------------
def test_sample_then_project_equals_project_then_sample_float64():
    shapes, b, c, hh, nq, npt = [(5, 7), (3, 4), (1, 2)], 2, 6, 3, 4, 3
    maps = _maps(shapes, b, c, torch.float64)
    loc, attn = _locs(b, nq, hh, len(shapes), npt, torch.float64)
    g = torch.Generator().manual_seed(2)
    weight = torch.randn(c, c, generator=g, dtype=torch.float64)
    bias = torch.randn(c, generator=g, dtype=torch.float64)        # non-zero: border handling
    flat, _ = flatten_maps(maps)
    value = (flat @ weight.T + bias).view(b, -1, hh, c // hh)
    expect = ms_deform_attn(value, shapes, loc, attn)
    got = ms_deform_attn_maps(maps, weight, bias, loc, attn)
    assert got.shape == (b, nq, c)
    torch.testing.assert_close(got, expect, **F64)
    torch.testing.assert_close(ms_deform_attn_maps(maps, weight, None, loc, attn),
                               ms_deform_attn((flat @ weight.T).view(b, -1, hh, c // hh),
                                              shapes, loc, attn), **F64)


def test_sample_then_project_gradcheck():
    shapes, b, c, hh, nq, npt = [(4, 5), (2, 3)], 1, 4, 2, 2, 2
    maps = _maps(shapes, b, c, torch.float64, grad=True)
    loc, attn = _locs(b, nq, hh, len(shapes), npt, torch.float64)
    g = torch.Generator().manual_seed(3)
    weight = torch.randn(c, c, generator=g, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(c, generator=g, dtype=torch.float64, requires_grad=True)
    loc.requires_grad_(True)
    attn.requires_grad_(True)

    def fn(m0, m1, w, bb, lc, a):
        return ms_deform_attn_maps([m0, m1], w, bb, lc, a)

    assert torch.autograd.gradcheck(fn, (*maps, weight, bias, loc, attn), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("ratio", [None, 0.0, float("inf")])
def test_tapped_maps_gradcheck(monkeypatch, ratio):
    """Every sampling of a tapped map adds into one gradient buffer: gradcheck with the map
    sampled twice (two decoder layers). ``project_first`` changes the cost, never the value:
    the same check with every level projected first (ratio 0) and sampled first (inf)."""
    import t2s.models.deform_attn as da
    if ratio is not None:
        monkeypatch.setattr(da, "PROJECT_FIRST_RATIO", ratio)
    shapes, b, c, hh, nq, npt = [(4, 5), (2, 3)], 1, 4, 2, 2, 2
    if ratio is not None:
        assert [da.project_first(hh, nq, npt, h, w) for h, w in shapes] == [ratio == 0.0] * 2
    maps = _maps(shapes, b, c, torch.float64, grad=True)
    loc, attn = _locs(b, nq, hh, len(shapes), npt, torch.float64)
    loc2, _ = _locs(b, nq, hh, len(shapes), npt, torch.float64, seed=7)
    g = torch.Generator().manual_seed(3)
    weight = torch.randn(c, c, generator=g, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(c, generator=g, dtype=torch.float64, requires_grad=True)
    flat, _ = flatten_maps(maps)
    value = (flat @ weight.T + bias).view(b, -1, hh, c // hh)
    torch.testing.assert_close(ms_deform_attn_maps(maps, weight, bias, loc, attn),
                               ms_deform_attn(value, shapes, loc, attn), **F64)
    loc.requires_grad_(True)
    attn.requires_grad_(True)

    def fn(m0, m1, w, bb, lc, a):
        pairs = [tap(m0 * 1.0), tap(m1)]             # a tapped non-leaf and a tapped leaf
        ms, gs = [p[0] for p in pairs], [p[1] for p in pairs]
        return (ms_deform_attn_maps(ms, w, bb, lc, a, gs) * 2
                + ms_deform_attn_maps(ms, w, bb, loc2, a, gs) + ms[0].sum())

    assert torch.autograd.gradcheck(fn, (*maps, weight, bias, loc, attn), eps=1e-6, atol=1e-6)


def test_deform_branch_equals_old_code_float32_with_gradients():
    torch.manual_seed(0)
    shapes, b, c, hh, nq, npt = [(9, 11), (5, 6), (3, 3)], 2, 16, 4, 5, 3
    for gate_mode, visible in [("before", None), ("after", True), (None, None)]:
        br = DeformBranch(c, hh, len(shapes), npt)
        with torch.no_grad():                         # away from the zero / circle init
            for p in br.parameters():
                p.add_(0.3 * torch.randn_like(p))
        maps = _maps(shapes, b, c, torch.float32, grad=True)
        query = torch.randn(b, nq, c, requires_grad=True)
        anchor = torch.rand(b, nq, 2)
        gate = torch.rand(b, nq) if gate_mode else None
        vis = (torch.rand(b, nq) > 0.3) if visible else None
        new = br(query, anchor, maps, vis, gate, gate_mode)
        old = old_deform_branch(br, query, anchor, maps, vis, gate, gate_mode)
        for x, y in zip(new, old):
            torch.testing.assert_close(x, y, **F32)
        probe = torch.randn_like(new[0])
        inputs = [query, *maps, *br.parameters()]
        g_new = torch.autograd.grad((new[0] * probe).sum(), inputs)
        g_old = torch.autograd.grad((old[0] * probe).sum(), inputs)
        for x, y in zip(g_new, g_old):
            torch.testing.assert_close(x, y, **F32)


def test_lrps_and_mafs_outputs_equal_old_branches():
    mods, levels = ("camera", "lidar", "radar"), {"camera": 2, "lidar": 2, "radar": 1}
    torch.manual_seed(4)
    g = torch.Generator().manual_seed(0)
    shapes = {"camera": [(8, 12), (4, 6)], "lidar": [(10, 10), (5, 5)], "radar": [(12, 12)]}
    cam = torch.tensor([[24.0, -24.0, 0, 0], [16.0, 0, -16.0, 0], [1.0, 0, 0, 0], [0, 0, 0, 1]])
    ctx = SamplerContext(feats={m: _maps(shapes[m], 2, 16, torch.float32, seed=i)
                                for i, m in enumerate(mods)},
                         pc_range=torch.tensor([0.0, -25.6, -3.0, 51.2, 25.6, 2.0]),
                         text_global=torch.randn(2, 16, generator=g),
                         lidar2img=cam[None].repeat(2, 1, 1), image_hw=(32, 48))
    query, ref = torch.randn(2, 6, 16), torch.rand(2, 6, 3)
    ref[:, :, 0] = 0.3
    for spec in ("lrps", "mafs"):
        s = build_sampler(spec, mods, 16, 4, 3, levels)
        with torch.no_grad():
            for p in s.parameters():
                p.add_(0.2 * torch.randn_like(p))
        outs, info = s(query, ref, ctx)
        for m in mods:
            br = s.branches[m]
            if not isinstance(br, DeformBranch):
                continue
            anchor, visible = anchor_2d(m, ref, ctx)
            gate = s.modulation(query, ctx.text_global, m) if spec == "lrps" else None
            old = old_deform_branch(br, query, anchor, ctx.feats[m],
                                    visible if (m == "camera" and spec == "lrps") else None,
                                    gate, "before" if gate is not None else None)
            torch.testing.assert_close(outs[m], old[0], **F32)
            torch.testing.assert_close(info[m]["locations"], old[1], **F32)


def test_samplers_gradients_through_tapped_maps_equal_plain_ones():
    mods, levels = ("camera", "lidar", "radar"), {"camera": 2, "lidar": 2, "radar": 1}
    shapes = {"camera": [(8, 12), (4, 6)], "lidar": [(10, 10), (5, 5)], "radar": [(12, 12)]}
    cam = torch.tensor([[24.0, -24.0, 0, 0], [16.0, 0, -16.0, 0], [1.0, 0, 0, 0], [0, 0, 0, 1]])
    torch.manual_seed(5)
    query, ref = torch.randn(2, 6, 16), torch.rand(2, 6, 3)
    ref[:, :, 0] = 0.3
    for spec in ("lrps", "mafs"):
        s = build_sampler(spec, mods, 16, 4, 3, levels)
        with torch.no_grad():
            for p in s.parameters():
                p.add_(0.2 * torch.randn_like(p))
        grads = []
        for tapped in (True, False):
            feats = {m: _maps(shapes[m], 2, 16, torch.float32, seed=i, grad=True)
                     for i, m in enumerate(mods)}
            ctx = SamplerContext(feats=feats, pc_range=torch.tensor([0.0, -25.6, -3.0, 51.2, 25.6, 2.0]),
                                 text_global=torch.randn(2, 16, generator=torch.Generator().manual_seed(0)),
                                 lidar2img=cam[None].repeat(2, 1, 1), image_hw=(32, 48))
            if not tapped:                                       # plain grid_sample gradients
                ctx.cache.update({("tapped", m): (feats[m], None) for m in mods})
            else:
                assert ctx.tapped("lidar")[1] is not None
            outs, _ = s(query, ref, ctx)
            outs2, _ = s(query + 0.5, ref * 0.9, ctx)            # a second layer's sampling
            loss = sum((o * (i + 1)).sum() for i, o in enumerate([*outs.values(), *outs2.values()]))
            wrt = [x for m in mods for x in feats[m]] + list(s.parameters())
            grads.append(torch.autograd.grad(loss, wrt, allow_unused=True))
        for x, y in zip(*grads):
            if x is None or y is None:
                assert x is None and y is None
            else:
                torch.testing.assert_close(x, y, **F32)


# -- pillar encoders: first convolution from the pillars --------------------------------------
def _pillars(b, ny, nx, n, c, dtype, seed=5):
    g = torch.Generator().manual_seed(seed)
    cells = torch.randperm(b * ny * nx, generator=g)[:n]          # distinct cells
    coords = torch.stack([cells // (ny * nx), torch.zeros_like(cells), (cells // nx) % ny,
                          cells % nx], 1)
    return torch.randn(n, c, generator=g, dtype=dtype), coords


def test_sparse_conv_equals_dense_conv_of_the_canvas():
    b, ny, nx, cin, cout = 2, 9, 7, 5, 4
    g = torch.Generator().manual_seed(6)
    for k, stride, pad, n in [(3, 1, 1, 30), (3, 2, 1, 40), (1, 1, 0, 20), (5, 1, 2, 25),
                              (3, 2, 1, 2 * 9 * 7)]:              # the last: every cell occupied
        feats, coords = _pillars(b, ny, nx, n, cin, torch.float64)
        feats.requires_grad_(True)
        w = torch.randn(cout, cin, k, k, generator=g, dtype=torch.float64, requires_grad=True)
        bias = torch.randn(cout, generator=g, dtype=torch.float64, requires_grad=True)
        dense = F.conv2d(old_pillar_scatter(feats, coords, b, ny, nx), w, bias, stride, pad)
        probe = torch.randn_like(dense)
        gd = torch.autograd.grad((dense * probe).sum(), (feats, w, bias), retain_graph=True)
        for channels_last in (True, False):
            sparse = sparse_conv2d(feats, coords, b, ny, nx, w, bias, stride, pad,
                                   channels_last=channels_last)
            assert sparse.shape == dense.shape
            assert sparse.is_contiguous(memory_format=torch.channels_last if channels_last
                                        else torch.contiguous_format)
            torch.testing.assert_close(sparse, dense, **F64)
            gs = torch.autograd.grad((sparse * probe).sum(), (feats, w, bias))
            for x, y in zip(gs, gd):
                torch.testing.assert_close(x, y, **F64)


def test_segment_max_equals_scatter_reduce_max():
    g = torch.Generator().manual_seed(9)
    counts = torch.tensor([3, 1, 4, 2, 5])
    index = torch.repeat_interleave(torch.arange(5), counts)
    x = torch.randn(int(counts.sum()), 6, generator=g, dtype=torch.float64)
    x[1, 2] = x[0, 2] = x[:3, 2].max() + 1.0         # a tie at a positive maximum
    x[3, :] = -0.5                                    # a one-point group
    x.requires_grad_(True)
    new = scatter_max(x, index, 5, counts)
    old = old_scatter_max(x, index, 5)
    assert torch.equal(new, old)
    probe = torch.randn(new.shape, generator=g, dtype=torch.float64)
    g_new, = torch.autograd.grad((new * probe).sum(), x)
    g_old, = torch.autograd.grad((old * probe).sum(), x)
    torch.testing.assert_close(g_new, g_old, **F64)
    assert g_new[0, 2] == g_new[1, 2] == probe[0, 2] / 2   # shared by the tie
    # scatter_reduce also counts its zero-initialised output as a tie where a group's maximum
    # is exactly 0; the pillar net's inputs there are ReLU zeros, which pass no gradient
    # either way (the encoder test below compares the whole encoders)
    z = torch.zeros(4, 2, dtype=torch.float64, requires_grad=True)
    g_new, = torch.autograd.grad(scatter_max(z, torch.tensor([0, 0, 1, 1]), 2,
                                             torch.tensor([2, 2])).sum(), z)
    assert torch.equal(g_new, torch.full((4, 2), 0.5, dtype=torch.float64))


def _cloud(n, f, seed):
    g = torch.Generator().manual_seed(seed)
    lo, span = torch.tensor([0.0, -6.4, -3.0]), torch.tensor([12.8, 12.8, 5.0])
    return torch.cat([torch.rand(n, 3, generator=g) * span + lo,
                      torch.rand(n, f - 3, generator=g)], 1)


def test_lidar_and_radar_encoders_equal_old_code():
    pr = (0.0, -6.4, -3.0, 12.8, 6.4, 2.0)
    torch.manual_seed(7)
    lidar = LidarEncoder(pr, (0.4, 0.4), bev_channels=(8, 16), bev_blocks=(1, 2),
                         bev_strides=(2, 2), out_channels=8, num_levels=3)
    radar = RadarEncoder(pr, (0.8, 0.8), out_channels=8, num_levels=2)
    for enc, f, old in [(lidar, 4, old_lidar_forward), (radar, 7, old_radar_forward)]:
        enc.train()
        points = [_cloud(300, f, 1), _cloud(120, f, 2)]
        twin = copy.deepcopy(enc)                    # same weights and BN statistics
        new = enc(points)
        ref = old(twin, points)
        assert len(new) == len(ref)
        for x, y in zip(new, ref):
            torch.testing.assert_close(x, y, **F32)
        for x, y in zip(enc.buffers(), twin.buffers()):   # BN running statistics
            torch.testing.assert_close(x, y, **F32)
        probes = [torch.randn_like(x) for x in ref]
        g_new = torch.autograd.grad(sum((x * p).sum() for x, p in zip(new, probes)),
                                    list(enc.parameters()))
        g_ref = torch.autograd.grad(sum((x * p).sum() for x, p in zip(ref, probes)),
                                    list(twin.parameters()))
        for x, y in zip(g_new, g_ref):
            # float32 sums over hundreds of points in another order: the rounding scales with
            # the gradient's size (up to about 150 here; measured 1e-6 of it on two CPU models,
            # where a fixed atol of 1e-4 failed on one of them)
            torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5 * float(y.abs().max()))


def test_rows_linear_equals_linear_with_gradients():
    """The PFN's product with the transposed weight made contiguous: the same values and
    gradients as F.linear (float64: exact up to the order of the row sums)."""
    from t2s.models.point_encoders import rows_linear
    torch.manual_seed(9)
    x = torch.randn(5000, 9, dtype=torch.float64, requires_grad=True)
    w = torch.randn(64, 9, dtype=torch.float64, requires_grad=True)
    probe = torch.randn(5000, 64, dtype=torch.float64)
    new, ref = rows_linear(x, w), F.linear(x, w)
    torch.testing.assert_close(new, ref, rtol=1e-12, atol=1e-12)
    g_new = torch.autograd.grad((new * probe).sum(), [x, w])
    g_ref = torch.autograd.grad((ref * probe).sum(), [x, w])
    for a, b in zip(g_new, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-10)


# -- heatmap query init: resize, then the 1x1 projection ---------------------------------------
def old_heatmap_logit(init, feats, text):
    """HeatmapQueryInit's logit of 7de488b: resize(proj(x))."""
    maps = [F.interpolate(init.proj[m](feats[m][0]), size=init.size, mode="bilinear",
                          align_corners=False, antialias=True) for m in init.bev_modalities]
    x = torch.stack(maps).mean(0)
    gamma, beta = init.film(text).chunk(2, -1)
    return init.head(x * (1 + gamma[..., None, None]) + beta[..., None, None])


def test_heatmap_resize_then_project_equals_project_then_resize():
    from t2s.models.tsformer import HeatmapQueryInit
    torch.manual_seed(8)
    pr = (0.0, -6.4, -3.0, 12.8, 6.4, 2.0)
    for size, hw in [((4, 4), (13, 11)), ((8, 8), (5, 6))]:      # down- and upsampling
        init = HeatmapQueryInit(8, ("lidar", "radar"), size, 5, pr)
        with torch.no_grad():
            for p in init.parameters():
                p.add_(0.2 * torch.randn_like(p))
        feats = {m: [torch.randn(2, 8, *hw, requires_grad=True)] for m in ("lidar", "radar")}
        text = torch.randn(2, 8)
        logit, old = init(feats, text)[2], old_heatmap_logit(init, feats, text)
        torch.testing.assert_close(logit, old, **F32)
        wrt = [feats["lidar"][0], feats["radar"][0], init.proj["radar"].weight,
               init.proj["radar"].bias]
        for x, y in zip(torch.autograd.grad(logit.sum(), wrt), torch.autograd.grad(old.sum(), wrt)):
            torch.testing.assert_close(x, y, **F32)


# -- optimiser: fused AdamW ---------------------------------------------------------------------
def test_fused_adamw_equals_the_per_tensor_loop():
    from types import SimpleNamespace

    from t2s.engine.train import build_optimizer
    torch.manual_seed(10)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3), torch.nn.Flatten(), torch.nn.Linear(8 * 36, 5))
    twin = copy.deepcopy(net)
    opt = build_optimizer(net, SimpleNamespace(lr=1e-2, weight_decay=1e-2))
    assert opt.defaults["fused"]
    ref = torch.optim.AdamW(twin.parameters(), lr=1e-2, weight_decay=1e-2, foreach=False)  # 7de488b
    g = torch.Generator().manual_seed(11)
    for _ in range(5):
        x = torch.randn(4, 3, 8, 8, generator=g)
        for m, o in ((net, opt), (twin, ref)):
            o.zero_grad()
            m(x).square().mean().backward()
            o.step()
    for p, q in zip(net.parameters(), twin.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-6, atol=1e-6)


# -- data: range filter and image normalisation ------------------------------------------------
def test_float32_range_filter_equals_the_float64_comparison():
    import numpy as np

    from t2s.data.dataset import in_range_points
    pr = (0.0, -25.6, -3.0, 51.2, 25.6, 2.0)
    rng = np.random.default_rng(0)
    pts = (rng.random((5000, 4)) * [60, 60, 6, 1] - [5, 30, 3.5, 0]).astype(np.float32)
    f32 = np.float32
    below = np.nextafter(f32(51.2), f32(0))
    pts[:7, :3] = [[0, -25.6, -3], [51.2, 25.6, 2], [below, 0, 0], [f32(-25.6), 0, 0],
                   [0, np.nextafter(f32(-25.6), f32(-30)), 0], [np.nan, 0, 0], [np.inf, 0, 0]]
    r = np.asarray(pr, dtype=np.float64)                 # 7de488b
    old = np.all((pts[:, :3] >= r[:3]) & (pts[:, :3] < r[3:]), axis=1)
    new = in_range_points(pts, pr)
    assert new.dtype == bool and np.array_equal(new, old)
    assert new[2] and not new[1] and not new[5]
    assert np.array_equal(in_range_points(pts.astype(np.float64), pr),
                          np.all((pts[:, :3] >= r[:3]) & (pts[:, :3] < r[3:]), axis=1))


def test_image_normalisation_is_bitwise_the_old_one():
    import numpy as np

    from t2s.data.dataset import IMAGENET_MEAN, IMAGENET_STD, _normalise
    img = np.random.default_rng(1).integers(0, 256, (7, 9, 3), dtype=np.uint8)
    t = torch.from_numpy(img.copy()).permute(2, 0, 1).float() / 255.0     # 7de488b
    old = (t - torch.tensor(IMAGENET_MEAN).view(3, 1, 1)) / torch.tensor(IMAGENET_STD).view(3, 1, 1)
    assert torch.equal(_normalise(img), old)


# -- data: per-frame cache of prepared samples ---------------------------------------------------
def _same_sample(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if k == "target":
            for kk in a[k]:
                assert torch.equal(a[k][kk], b[k][kk]), (k, kk)
        elif torch.is_tensor(a[k]) or torch.is_tensor(b[k]):
            assert torch.equal(a[k], b[k]), k
        else:
            assert a[k] == b[k], k


def test_cached_samples_equal_uncached_ones(tmp_path):
    from engine_root import make_tiny_root

    from t2s.data.dataset import GroundingDataset
    root = make_tiny_root(tmp_path / "root", n_train=4, n_val=1)
    for scale in (1.0, 0.5):                       # no resize (uint8 kept) and a resize
        kw = dict(train=True, flip_prob=0.5, max_lidar_points=50, seed=3, image_scale=scale,
                  point_range=(0.0, -6.4, -3.0, 25.6, 6.4, 2.0))
        plain = GroundingDataset(root, "train", **kw)
        cache = tmp_path / f"cache{scale}"
        for rep in range(2):                       # the first pass writes, the second reads
            cached = GroundingDataset(root, "train", cache_dir=cache, **kw)
            for epoch in (0, 1):
                plain.set_epoch(epoch)
                cached.set_epoch(epoch)
                for i in range(len(plain)):
                    _same_sample(cached[i], plain[i])
        assert len(list(cache.glob("*/*.npz"))) == len(plain)


def test_cache_follows_the_frame_files_and_the_options(tmp_path):
    import os

    from engine_root import make_tiny_root

    from t2s.data.dataset import GroundingDataset
    root = make_tiny_root(tmp_path / "root", n_train=2, n_val=1)
    cache = tmp_path / "cache"
    ds = GroundingDataset(root, "train", cache_dir=cache)
    fid = ds.ids[0]
    assert ds[0]["prompt"] != "the purple bus"
    prompt = next(root.glob(f"lidar/training/prompt/{fid}.txt"))
    prompt.write_text("the purple bus\n")
    os.utime(prompt, ns=(prompt.stat().st_atime_ns, prompt.stat().st_mtime_ns + 10 ** 9))
    assert GroundingDataset(root, "train", cache_dir=cache)[0]["prompt"] == "the purple bus"
    GroundingDataset(root, "train", cache_dir=cache, point_range=(0, -5, -3, 20, 5, 2))[0]
    assert len(list(cache.iterdir())) == 2          # other options: another key


def test_cache_folder_of_a_config(tmp_path):
    from types import SimpleNamespace

    import yaml

    from t2s.config import CONFIG_DIR
    from t2s.data.dataset import cache_folder, user_cache_root
    # a relative cache folder lies in the user's cache folder, never in the data root
    assert cache_folder(SimpleNamespace(root="data/r", cache_dir=".c")) == user_cache_root() / ".c"
    assert cache_folder(SimpleNamespace(root="r", cache_dir=str(tmp_path))) == tmp_path
    assert cache_folder(SimpleNamespace(root="r", cache_dir="")) is None
    presets = {n: yaml.safe_load((CONFIG_DIR / f"{n}.yaml").read_text()) for n in ("lite", "tiny")}
    assert presets["lite"]["data"]["cache_dir"] and presets["tiny"]["data"]["cache_dir"] == ""


def test_in_map_kernel_mass_is_grid_sample_of_ones():
    from t2s.models.deform_attn import _in_map_mass
    g = torch.Generator().manual_seed(12)
    grid = (torch.rand(2, 7, 5, 2, generator=g, dtype=torch.float64) * 2.6 - 1.3)
    grid[0, 0, 0] = torch.tensor([-1.0, 1.0], dtype=torch.float64)   # on the map's edges
    grid.requires_grad_(True)
    for h, w in [(4, 6), (1, 1), (3, 2)]:
        ref = F.grid_sample(torch.ones(2, 1, h, w, dtype=torch.float64), grid, mode="bilinear",
                            padding_mode="zeros", align_corners=False)[:, 0]
        got = _in_map_mass(grid, h, w)
        torch.testing.assert_close(got, ref, **F64)
        gr, = torch.autograd.grad(ref.sum(), grid)
        gg, = torch.autograd.grad(got.sum(), grid)
        torch.testing.assert_close(gg, gr, **F64)
