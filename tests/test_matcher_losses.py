"""Hungarian matcher (Eq. 23-24) and grounding criterion (Eq. 25-27)."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from t2s.models.box_coder import encode_boxes
from t2s.models.iou3d import giou3d, iou3d
from t2s.models.losses import GroundingCriterion, sigmoid_focal_loss
from t2s.models.matcher import HungarianMatcher

torch.set_num_threads(1)


def _targets(g, k, with_labels=True):
    boxes = torch.empty(k, 7)
    boxes[:, 0] = torch.rand(k, generator=g) * 40 + 2
    boxes[:, 1] = torch.rand(k, generator=g) * 30 - 15
    boxes[:, 2] = torch.rand(k, generator=g) - 1
    boxes[:, 3:6] = torch.rand(k, 3, generator=g) * 3 + 0.5
    boxes[:, 6] = (torch.rand(k, generator=g) - 0.5) * 2 * math.pi
    t = {"boxes": boxes}
    if with_labels:
        t["labels"] = torch.randint(0, 3, (k,), generator=g)
    return t


def matching_cost(logits, codes, boxes, **kw):
    """Eq. 24 for one sample, (Nq,), (Nq, 8), (M, 7) -> (Nq, M), from the matcher's cost."""
    cost, counts = HungarianMatcher(**kw).cost_layers(logits[None, None], codes[None, None],
                                                      [{"boxes": boxes}])
    return cost[0, 0, :, :counts[0]]


def _preds(g, B, nq, targets=None, noise=0.3):
    """Random predictions; if targets are given, some queries sit near the targets."""
    logits = torch.randn(B, nq, generator=g)
    codes = torch.randn(B, nq, 8, generator=g)
    codes[..., :2] *= 20
    codes[..., 0] += 20
    if targets is not None:
        for b, t in enumerate(targets):
            k = t["boxes"].shape[0]
            codes[b, :k] = encode_boxes(t["boxes"]) + noise * torch.randn(k, 8, generator=g)
    return logits, codes


def test_matcher_invariant_to_query_order():
    g = torch.Generator().manual_seed(0)
    targets = [_targets(g, 4), _targets(g, 1), _targets(g, 6)]
    logits, codes = _preds(g, 3, 30, targets, noise=1.0)
    codes = codes[:, torch.randperm(30, generator=g)]  # near queries scattered
    m = HungarianMatcher()
    ref = m(logits, codes, targets)
    perm = torch.randperm(30, generator=g)
    inv = torch.argsort(perm)
    got = m(logits[:, perm], codes[:, perm], targets)
    for (q0, t0), (q1, t1) in zip(ref, got):
        assert len(q0) == len(t0) and len(q1) == len(t1)
        a = dict(zip(t0.tolist(), q0.tolist()))  # target -> query (original order)
        b = dict(zip(t1.tolist(), q1.tolist()))  # target -> query (permuted order)
        assert set(a) == set(b)
        # query i of the permuted set is query perm[i] of the original
        assert all(perm[b[j]].item() == a[j] for j in a)
        assert inv[a[0]].item() == b[0] if 0 in a else True


def test_matcher_finds_the_obvious_assignment_and_is_optimal():
    g = torch.Generator().manual_seed(1)
    t = _targets(g, 3)
    logits, codes = _preds(g, 1, 10)
    # queries 7, 2, 5 hold targets 0, 1, 2 exactly
    for q, j in ((7, 0), (2, 1), (5, 2)):
        codes[0, q] = encode_boxes(t["boxes"][j])
    qi, ti = HungarianMatcher()(logits, codes, [t])[0]
    assert dict(zip(ti.tolist(), qi.tolist())) == {0: 7, 1: 2, 2: 5}
    # brute force optimality on a random small instance
    import itertools
    logits, codes = _preds(g, 1, 5)
    t = _targets(g, 3)
    cost = matching_cost(logits[0], codes[0], t["boxes"])
    best = min(sum(cost[p[j], j].item() for j in range(3))
               for p in itertools.permutations(range(5), 3))
    qi, ti = HungarianMatcher()(logits, codes, [t])[0]
    assert sum(cost[q, j].item() for q, j in zip(qi, ti)) == pytest.approx(best, abs=1e-5)


def test_matching_cost_is_eq24():
    g = torch.Generator().manual_seed(2)
    t = _targets(g, 2)
    logits, codes = _preds(g, 1, 4)
    c = matching_cost(logits[0], codes[0], t["boxes"], w_cls=1.0, w_l1=0.25, w_iou=2.0)
    from t2s.models.box_coder import decode_boxes
    for i in range(4):
        for j in range(2):
            hand = (-torch.sigmoid(logits[0, i])
                    + 0.25 * (codes[0, i] - encode_boxes(t["boxes"][j])).abs().sum()
                    + 2.0 * (1 - giou3d(decode_boxes(codes[0, i:i + 1]), t["boxes"][j:j + 1])[0, 0]))
            assert c[i, j].item() == pytest.approx(hand.item(), rel=1e-5, abs=1e-5)
    cf = matching_cost(logits[0], codes[0], t["boxes"], cls_cost="focal")
    assert cf.shape == (4, 2) and not torch.allclose(cf, c)
    with pytest.raises(ValueError, match="cls_cost"):
        matching_cost(logits[0], codes[0], t["boxes"], cls_cost="bogus")


def test_matching_cost_batched_equals_one_sample_at_a_time():
    """Every layer and sample of the batched Eq. 24 (targets padded to the largest M) is the
    cost of that layer and sample computed alone, padding columns aside."""
    g = torch.Generator().manual_seed(9)
    targets = [_targets(g, 3), _targets(g, 0), _targets(g, 5), _targets(g, 1)]
    ld, b, nq = 3, len(targets), 7
    logits = torch.randn(ld, b, nq, generator=g)
    codes = torch.randn(ld, b, nq, 8, generator=g) * 5
    for kw in ({}, {"cls_cost": "focal", "w_iou": 2.0}):
        m = HungarianMatcher(**kw)
        cost, counts = m.cost_layers(logits, codes, targets)
        assert cost.shape == (ld, b, nq, 5) and counts == [3, 0, 5, 1]
        for l in range(ld):
            for i, t in enumerate(targets):
                alone, _ = m.cost_layers(logits[l:l + 1, i:i + 1], codes[l:l + 1, i:i + 1], [t])
                torch.testing.assert_close(cost[l, i, :, :counts[i]], alone[0, 0, :, :counts[i]],
                                           rtol=1e-6, atol=1e-6)


def test_empty_targets_all_negative_and_finite():
    g = torch.Generator().manual_seed(3)
    logits, codes = _preds(g, 2, 12)
    logits.requires_grad_(True)
    codes.requires_grad_(True)
    empty = {"boxes": torch.zeros(0, 7), "labels": torch.zeros(0, dtype=torch.int64)}
    idx = HungarianMatcher()(logits, codes, [empty, empty])
    assert all(len(q) == 0 and len(t) == 0 for q, t in idx)
    out = {"logits": logits[None], "boxes": codes[None],
           "class_logits": torch.randn(1, 2, 12, 3, requires_grad=True)}
    losses = GroundingCriterion()(out, [empty, empty])
    assert all(torch.isfinite(v).all() for v in losses.values())
    # every query is a negative; normaliser max(0, 1) = 1
    neg = F.binary_cross_entropy_with_logits(logits, torch.zeros_like(logits), reduction="sum")
    assert losses["cls"].item() == pytest.approx(neg.item(), rel=1e-6)
    assert losses["l1"].item() == 0.0 and losses["giou"].item() == 0.0
    losses["total"].backward()
    assert torch.isfinite(logits.grad).all() and torch.isfinite(codes.grad).all()
    # a mixed batch: one empty sample, one with a target
    t = _targets(g, 2)
    idx = HungarianMatcher()(logits.detach(), codes.detach(), [empty, t])
    assert len(idx[0][0]) == 0 and len(idx[1][0]) == 2


def test_more_targets_than_queries():
    g = torch.Generator().manual_seed(4)
    t = _targets(g, 5)
    logits, codes = _preds(g, 1, 3)
    qi, ti = HungarianMatcher()(logits, codes, [t])[0]
    assert len(qi) == 3 and len(set(ti.tolist())) == 3


def test_loss_hand_computation_one_layer():
    box = torch.tensor([[10.0, 2.0, -0.5, 4.0, 1.8, 1.5, 0.3]])
    codes = torch.stack([encode_boxes(box)[0], encode_boxes(box)[0] + 3.0])[None, None]  # (1,1,2,8)
    logits = torch.tensor([[[2.0, -1.0]]])
    crit = GroundingCriterion(w_cls=1.0, w_l1=0.25, w_iou=1.0, w_class=0.0)
    out = crit({"logits": logits, "boxes": codes}, [{"boxes": box}])
    bce = F.binary_cross_entropy_with_logits
    hand_cls = bce(torch.tensor(2.0), torch.tensor(1.0)) + bce(torch.tensor(-1.0), torch.tensor(0.0))
    assert out["cls"].item() == pytest.approx(hand_cls.item(), rel=1e-6)
    assert out["l1"].item() == pytest.approx(0.0, abs=1e-6)
    assert out["giou"].item() == pytest.approx(0.0, abs=1e-5)
    assert out["total"].item() == pytest.approx(out["ground"].item())
    assert "class" not in out
    # swap the queries: matching follows the box, not the index
    out2 = crit({"logits": logits.flip(-1), "boxes": codes.flip(2)}, [{"boxes": box}])
    assert out2["l1"].item() == pytest.approx(0.0, abs=1e-6)
    # focal option: the focal loss of the same assignment
    crit_f = GroundingCriterion(cls_loss="focal", w_class=0.0)
    outf = crit_f({"logits": logits, "boxes": codes}, [{"boxes": box}])
    hand_f = sigmoid_focal_loss(logits[0, 0], torch.tensor([1.0, 0.0])).sum()
    assert outf["cls"].item() == pytest.approx(hand_f.item(), rel=1e-6)
    with pytest.raises(ValueError, match="cls_loss"):
        GroundingCriterion(cls_loss="softmax")


def test_aux_losses_one_per_intermediate_layer_with_own_matching():
    g = torch.Generator().manual_seed(5)
    targets = [_targets(g, 2), _targets(g, 3)]
    Ld, B, nq = 4, 2, 16
    logits = torch.randn(Ld, B, nq, generator=g)
    codes = torch.stack([_preds(g, B, nq, targets, noise=0.2)[1] for _ in range(Ld)])
    for l in range(Ld):  # each layer puts its good queries elsewhere
        codes[l] = codes[l][:, torch.randperm(nq, generator=g)]
    cls = torch.randn(Ld, B, nq, 3, generator=g)
    crit = GroundingCriterion(lambda_aux=0.5)
    out = crit({"logits": logits, "boxes": codes, "class_logits": cls}, targets)
    for part in ("cls", "l1", "giou", "class"):
        aux_keys = sorted(k for k in out if k.startswith(part + "_aux"))
        assert aux_keys == [f"{part}_aux{l}" for l in range(Ld - 1)]
        assert part in out
    # each layer's loss equals that layer alone (separate matching)
    for l in range(Ld):
        alone = crit({"logits": logits[l:l + 1], "boxes": codes[l:l + 1],
                      "class_logits": cls[l:l + 1]}, targets)
        sfx = "" if l == Ld - 1 else f"_aux{l}"
        for part in ("cls", "l1", "giou", "class"):
            assert out[part + sfx].item() == pytest.approx(alone[part].item(), rel=1e-5)
    aux = sum(out[f"{p}_aux{l}"] for l in range(Ld - 1) for p in ("cls", "l1", "giou", "class"))
    assert out["aux"].item() == pytest.approx(aux.item(), rel=1e-5)
    assert out["total"].item() == pytest.approx(out["ground"].item() + 0.5 * aux.item(), rel=1e-5)
    # the class term is the cross-entropy of the matched queries
    idx = crit.matcher(logits[-1], codes[-1], targets)
    lg = torch.cat([cls[-1, b, q] for b, (q, _) in enumerate(idx)])
    lb = torch.cat([targets[b]["labels"][t] for b, (_, t) in enumerate(idx)])
    assert out["class"].item() == pytest.approx(F.cross_entropy(lg, lb).item(), rel=1e-5)


def test_normalised_by_number_of_targets():
    g = torch.Generator().manual_seed(6)
    t = _targets(g, 3)
    logits, codes = _preds(g, 1, 10, [t])
    crit = GroundingCriterion()
    one = crit({"logits": logits[None], "boxes": codes[None]}, [t])
    two = crit({"logits": logits.repeat(2, 1)[None], "boxes": codes.repeat(2, 1, 1)[None]}, [t, t])
    for k in ("cls", "l1", "giou", "class", "total"):
        if k in one:
            assert two[k].item() == pytest.approx(one[k].item(), rel=1e-5)
    # an explicit (e.g. all-reduced) count is used as given
    half = crit({"logits": logits[None], "boxes": codes[None]}, [t], num_targets=6)
    assert half["l1"].item() == pytest.approx(one["l1"].item() / 2, rel=1e-5)


def test_bad_labels_and_shapes_are_clear_errors():
    g = torch.Generator().manual_seed(7)
    t = _targets(g, 2)
    t["labels"] = torch.tensor([0, 5])
    logits, codes = _preds(g, 1, 6, [t])
    out = {"logits": logits[None], "boxes": codes[None], "class_logits": torch.randn(1, 1, 6, 3)}
    with pytest.raises(ValueError, match="label out of range"):
        GroundingCriterion()(out, [t])
    with pytest.raises(ValueError, match="no 'labels'"):
        GroundingCriterion()(out, [{"boxes": t["boxes"]}])
    with pytest.raises(ValueError, match="expected logits"):
        GroundingCriterion()({"logits": logits[None], "boxes": codes[None, ..., :7]}, [t])
    bad = codes.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        HungarianMatcher()(logits, bad, [t])


def test_loss_decreases_on_free_parameters():
    """A few Adam steps on free logits/box codes fit the referred boxes (3 layers)."""
    g = torch.Generator().manual_seed(8)
    targets = [_targets(g, 2), _targets(g, 1)]
    Ld, B, nq = 3, 2, 8
    logits = torch.zeros(Ld, B, nq, requires_grad=True)
    codes0 = torch.zeros(Ld, B, nq, 8)
    codes0[..., 0] = 20.0
    codes0[..., 7] = 1.0
    codes0 += 3.0 * torch.randn(Ld, B, nq, 8, generator=g)
    codes = codes0.clone().requires_grad_(True)
    cls = torch.zeros(Ld, B, nq, 3, requires_grad=True)
    crit = GroundingCriterion()
    opt = torch.optim.Adam([logits, codes, cls], lr=0.1)
    first = None
    for _ in range(200):
        out = crit({"logits": logits, "boxes": codes, "class_logits": cls}, targets)
        if first is None:
            first = {k: v.item() for k, v in out.items()}
        opt.zero_grad()
        out["total"].backward()
        opt.step()
    last = {k: v.item() for k, v in out.items()}
    assert last["total"] < 0.05 * first["total"]
    for part in ("cls", "l1", "giou", "class"):
        assert last[part] < 0.2 * first[part], part
    # the matched queries now overlap their targets well
    from t2s.models.box_coder import decode_boxes
    idx = crit.matcher(logits[-1].detach(), codes[-1].detach(), targets)
    for b, (q, t) in enumerate(idx):
        iou = iou3d(decode_boxes(codes[-1, b, q].detach()), targets[b]["boxes"][t], aligned=True)
        assert (iou > 0.8).all(), iou


def test_zero_initialised_head_gives_finite_loss_and_gradients():
    """A zero-initialised regression layer predicts sin = cos = 0 and identical boxes."""
    g = torch.Generator().manual_seed(9)
    targets = [_targets(g, 2), {"boxes": torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]),
                                "labels": torch.tensor([1])}]
    logits = torch.full((3, 2, 6), -4.6, requires_grad=True)
    codes = torch.zeros(3, 2, 6, 8, requires_grad=True)
    cls = torch.zeros(3, 2, 6, 13, requires_grad=True)
    out = GroundingCriterion()({"logits": logits, "boxes": codes, "class_logits": cls}, targets)
    assert all(torch.isfinite(v).all() for v in out.values())
    out["total"].backward()
    for t in (logits, codes, cls):
        assert torch.isfinite(t.grad).all()
    assert codes.grad.abs().sum() > 0
