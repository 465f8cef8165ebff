"""benchmarks/health.py: its metrics on hand-made boxes, and a tiny end-to-end run (tiny
preset, one system, a few steps on 8 frames of a small synthetic root) that writes the
results file and, called again, skips the system it holds."""
from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from benchmark_script import load_benchmark

health = load_benchmark("health")


def _box(x, y, l=4.0, w=2.0, yaw=0.0):
    return [x, y, -1.0, l, w, 1.5, yaw]


# -- yaw, footprint, matching --------------------------------------------------------------
def test_yaw_error_wraps_modulo_two_pi():
    err = health.yaw_error([0.0, 2 * math.pi - 0.01, 3.1, math.pi, 0.5 + 4 * math.pi],
                           [0.0, 0.0, -3.1, 0.0, 0.5])
    assert err == pytest.approx([0.0, 0.01, 2 * math.pi - 6.2, math.pi, 0.0], abs=1e-9)
    assert (err >= 0).all() and (err <= math.pi + 1e-12).all()


def test_yaw_summary_counts_reversed_and_turned_boxes():
    s = health.yaw_summary(np.radians([0.0, 2.0, 90.0, 179.0, 185.0 - 10.0]))
    assert s["yaw_median_deg"] == pytest.approx(90.0)
    assert s["yaw_180_frac"] == pytest.approx(2 / 5)           # 179 and 175 degrees
    assert s["yaw_90_frac"] == pytest.approx(1 / 5)
    assert health.yaw_summary([]) == {"yaw_median_deg": None, "yaw_180_frac": None,
                                      "yaw_90_frac": None}


def test_footprint_error_of_a_box_turned_90_degrees():
    """The defect's signature: a car predicted w 4.36 / l 1.83 against l 4.75 / w 1.85."""
    dl, dw = health.footprint_error([_box(0, 0, l=1.83, w=4.36)], [_box(0, 0, l=4.75, w=1.85)])
    assert dl == pytest.approx([2.92]) and dw == pytest.approx([2.51])


def test_match_boxes_nearest_first_one_to_one_within_class_and_distance():
    gt = [_box(0, 0), _box(10, 0), _box(20, 0)]
    pred = [_box(10.5, 0), _box(0.2, 0), _box(0.4, 0), _box(25, 0)]
    assert sorted(health.match_boxes(pred, gt)) == [(0, 1), (1, 0)]   # 25 m: too far
    labels = ["Car", "Pedestrian", "Car", "Car"]
    pairs = health.match_boxes(pred, gt, pred_labels=labels, gt_labels=["Car"] * 3)
    assert sorted(pairs) == [(0, 1), (2, 0)]                      # the pedestrian is skipped
    assert health.match_boxes([], gt) == [] and health.match_boxes(pred, []) == []


def test_match_boxes_by_score_takes_the_best_scored_box_first():
    """A low-scored duplicate nearer to the truth does not take the match from the box the
    evaluation counts."""
    gt = [_box(0, 0)]
    pred = [_box(0.1, 0, yaw=math.pi), _box(0.5, 0)]
    assert health.match_boxes(pred, gt) == [(0, 0)]
    assert health.match_boxes(pred, gt, scores=[0.2, 0.9]) == [(1, 0)]
    assert health.match_boxes(pred, gt, scores=[0.2, 0.9], max_dist=0.3) == [(0, 0)]


def test_matched_summary_per_class_and_over_all():
    frame = SimpleNamespace(boxes=np.array([_box(0, 0, yaw=0.1), _box(10, 5, 0.7, 0.7, 1.0)]),
                            classes=np.array(["Car", "Pedestrian"]))
    rec = {"frame": frame, "boxes": np.array([_box(0.3, 0, l=2.0, w=4.0, yaw=0.1 + math.pi)]),
           "labels": np.array(["Car"]), "scores": np.array([0.9])}
    pairs = health.matched_pairs([rec])
    assert [p["pred"] is None for p in pairs] == [False, True]
    assert pairs[0]["class"] == "Car" and pairs[0]["score"] == pytest.approx(0.9)
    s = health.matched_summary([rec])
    assert s == health.matched_summary(pairs=pairs)
    assert list(s) == ["all", "Car", "Pedestrian"]
    assert s["Car"]["n"] == 1 and s["Car"]["gt"] == 1 and s["Pedestrian"]["n"] == 0
    assert s["Car"]["yaw_median_deg"] == pytest.approx(180.0)
    assert s["Car"]["yaw_180_frac"] == 1.0
    assert s["Car"]["orientation_similarity"] == pytest.approx(0.0)
    assert (s["Car"]["dl_median"], s["Car"]["dw_median"]) == pytest.approx((2.0, 2.0))
    assert s["all"]["gt"] == 2 and s["Pedestrian"]["yaw_median_deg"] is None


# -- zero gradients, AP against its cap ------------------------------------------------------
def test_zero_grad_summary_on_a_toy_module():
    """A zero last layer stops the gradient to the first; an unused parameter has none; a
    frozen one is not counted."""
    net = nn.Module()
    net.first = nn.Linear(3, 4)               # 16 elements: zero gradient behind the zero layer
    net.last = nn.Linear(4, 2)                # 10 elements: a gradient
    net.unused = nn.Parameter(torch.ones(5))  # 5 elements: no gradient at all
    net.frozen = nn.Parameter(torch.ones(7), requires_grad=False)
    nn.init.zeros_(net.last.weight)
    net.last(torch.relu(net.first(torch.randn(6, 3)))).pow(2).sum().backward()
    z = health.zero_grad_summary(net)
    assert z["trainable"] == 31 and z["tensors"] == 5
    assert z["fraction"] == pytest.approx(21 / 31)
    assert z["fraction_absent"] == pytest.approx(5 / 31)
    assert z["zero_tensors"] == 3
    assert sorted(z["names"]) == ["first.bias", "first.weight", "unused (no grad)"]


def test_zero_grad_names_once_for_all_layers():
    net = nn.Module()
    net.layers = nn.ModuleList(nn.Linear(2, 2) for _ in range(3))
    for p in net.parameters():
        p.grad = torch.zeros_like(p)
    assert health.zero_grad_summary(net)["names"] == ["layers.*.weight", "layers.*.bias"]


def _cls(ap, cap, ap2d, aos, n):
    return {"3d_R11": ap, "max_3d_R11": cap, "3d_R40": ap, "max_3d_R40": cap, "bev_R11": ap,
            "2d_R11": ap2d, "aos_R11": aos, "num_gt": n}


def test_eaa_summary_and_verdict():
    eaa = {"Car": _cls(30.0, 36.4, 36.4, 18.2, 15), "Pedestrian": _cls(0.0, 0.0, 0.0, 0.0, 0),
           "Cyclist": _cls(20.0, 27.3, 27.3, 27.0, 3)}
    s = health.eaa_summary(eaa)
    assert list(s["classes"]) == ["Car", "Cyclist"]              # no valid pedestrian
    assert s["fit"] == pytest.approx(50.0 / 63.7)
    assert s["orientation"] == pytest.approx(45.2 / 63.7)
    assert s["classes"]["Car"]["orientation"] == pytest.approx(0.5)
    v, why = health.verdict(s)
    assert v == "fail" and len(why) == 1 and why[0].startswith("wrong yaw")
    good = health.eaa_summary({"Car": _cls(36.4, 36.4, 36.4, 36.0, 15)})
    assert health.verdict(good) == ("pass", [])
    unfit = health.eaa_summary({"Car": _cls(5.0, 36.4, 36.4, 36.0, 15)})
    assert health.verdict(unfit)[1][0].startswith("cannot fit")
    assert health.verdict(health.eaa_summary({}))[0] == "fail"
    # the matched boxes' orientation: a fifth reversed fails though AOS / 2D AP passes
    matched = {"all": {"orientation_similarity": 0.8, "yaw_180_frac": 0.2, "yaw_90_frac": 0.0}}
    v, why = health.verdict(good, matched)
    assert v == "fail" and why[0].startswith("wrong yaw of the matched boxes")
    assert health.verdict(good, {"all": {"orientation_similarity": 0.95}}) == ("pass", [])


def test_orientation_similarity_is_aos_term_per_box():
    assert health.orientation_similarity([0.0, math.pi, math.pi / 2]) == pytest.approx(0.5)
    assert health.orientation_similarity([]) is None


def test_system_configs_follow_the_claims_benchmark():
    preset, own = health.system_config("TSFormer@R5")
    assert preset is None and "model.sensors=R5" in own and "model.fusion=spma" in own
    preset, own = health.system_config("TSFormer@R5/before")
    assert own[-3:] == list(health.BEFORE)
    assert health.system_config("CenterPoint@R5")[0] == "configs/baselines/centerpoint.yaml"
    assert "model.query_init=learned" in health.system_config("TSFormer@C")[1]
    with pytest.raises(ValueError):
        health.system_config("Ges3ViG@L")
    assert health.SYSTEMS[:2] == ["TSFormer@R5", "TSFormer@R5/before"]
    assert health.record_key("TSFormer@R5", health.DEFAULT_STEPS) == "TSFormer@R5"
    key = health.record_key("TSFormer@R5/before", 1500)
    assert key == "TSFormer@R5/before (1500 steps)"
    assert health.system_of(key) == "TSFormer@R5/before"


# -- end to end ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    from t2s.data.synth import SynthSpec, write_root
    root = tmp_path_factory.mktemp("health") / "root"
    write_root(root, SynthSpec(frames=16, seed=0, image_scale=0.1, frames_per_scene=2),
               workers=1, progress=False)
    return root


def test_end_to_end_writes_the_table_and_resumes(synth_root, tmp_path, capsys):
    results = tmp_path / "health.json"
    argv = ["--preset", "tiny", "--steps", "12", "--warmup-steps", "0", "--systems",
            "TSFormer@R5", "--root", str(synth_root), "--out", str(tmp_path / "runs"),
            "--results", str(results), "--no-progress"]
    assert health.main(argv) == 0
    data = json.loads(results.read_text())
    key = "TSFormer@R5 (12 steps)"                  # a row of its own beside the 500-step one
    rec = data["systems"][key]
    for field in ("protocol", "verdict", "reasons", "fit", "orientation", "EAA", "matched",
                  "matched_pairs", "magnitude", "gates", "zero_grad", "steps", "config",
                  "losses_end"):
        assert field in rec, field
    assert rec["steps"] == 12 and rec["verdict"] in ("pass", "fail")
    assert rec["protocol"]["train_ids"] == (synth_root / "lidar" / "ImageSets"
                                            / "health8.txt").read_text().split()
    assert len(rec["protocol"]["train_ids"]) == 8
    assert "data.flip_prob=0" in rec["config"]["overrides"]
    mag = rec["magnitude"]["steps"]
    assert set(mag) == {"0", "11", "eval"} and set(mag["0"]) == {"radar"}
    assert rec["gates"]["layer0"]["radar"] == pytest.approx(1.0)   # SPMA over one modality
    zg = rec["zero_grad"]
    assert 0 <= zg["fraction"] < 1 and zg["trainable"] > 0
    assert len(zg["names"]) <= zg["zero_tensors"] <= zg["tensors"]
    out = capsys.readouterr().out
    assert f"| {key} | 12 |" in out

    # a second call finds the system with the same protocol and trains nothing
    (tmp_path / "runs").rename(tmp_path / "runs_first")
    before = results.read_text()
    assert health.main(argv) == 0
    second = capsys.readouterr()
    assert f"{key}: in health.json with this protocol, skipped" in second.out + second.err
    assert results.read_text() == before
    assert not (tmp_path / "runs").exists()
    assert health.main(["--report", "--results", str(results)]) == 0
    assert f"| {key} | 12 |" in capsys.readouterr().out

    # --rescore evaluates the stored checkpoint again: the same numbers, training untouched
    assert health.main(["--rescore", "--out", str(tmp_path / "runs_first"), "--results",
                        str(results)]) == 0
    again = json.loads(results.read_text())["systems"][key]
    assert again["EAA"] == rec["EAA"] and again["matched"] == rec["matched"]
    assert again["zero_grad"] == rec["zero_grad"] and again["magnitude"] == rec["magnitude"]
