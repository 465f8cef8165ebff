"""Evaluation of a checkpoint: KITTI files with projected 2D boxes, the report's documented
keys in JSON and Markdown, modality dropout; the paper preset trains one step on CPU."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from engine_root import synth_root
from t2s.config import load_config
from t2s.data.kitti import read_labels
from t2s.data.vod import VoDRoot
from t2s.engine.infer import REPORT_KEYS, evaluate_checkpoint
from t2s.engine.train import train
from t2s.geometry import boxes_to_2d, camera_labels_to_lidar_boxes

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def root(tmp_path_factory):
    return synth_root(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def run_dir(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_run") / "run"
    cfg = load_config("tiny", [f"data.root={root}", "train.max_steps=3", "train.eval_every=2",
                               "train.deterministic=true"])
    train(cfg, out, progress=False)
    return out


def test_training_log_holds_periodic_evaluations(run_dir):
    recs = [json.loads(ln) for ln in (run_dir / "log.jsonl").read_text().splitlines()]
    evals = [r for r in recs if r["event"] == "eval"]
    assert [r["step"] for r in evals] == [2, 3]          # every 2 steps and at the end
    for r in evals:
        assert {"EAA_mAP", "DCA_mAP", "EAA_mAOS", "Acc@0.25", "Acc@0.5"} <= set(r)
        assert 0.0 <= r["EAA_mAP"] <= 100.0
    train_recs = [r for r in recs if r["event"] == "train"]
    assert {"lr", "total", "step_s", "data_s", "train_time_s", "grad_norm"} <= set(train_recs[0])


def test_evaluate_writes_kitti_files_and_the_report(run_dir, root):
    out = run_dir / "eval_all"
    # score threshold 0 so that every frame gets boxes to check
    rep = evaluate_checkpoint(run_dir / "checkpoint", split="val", drop_each=True, out_dir=out,
                              overrides=["eval.score_threshold=0.0"], progress=False)
    vod = VoDRoot(root)
    ids = vod.splits["val"]
    files = sorted(p.stem for p in (out / "pred").glob("*.txt"))
    assert files == sorted(ids)                          # one file per frame
    for fid in ids:
        lines = (out / "pred" / f"{fid}.txt").read_text().splitlines()
        assert lines, f"{fid}: no prediction at threshold 0"
        assert all(len(ln.split()) == 16 for ln in lines)
        # the 2D boxes are the projections of the 3D boxes (as the VoD protocol reads them)
        lab = read_labels(out / "pred" / f"{fid}.txt")
        frame = vod.frame(fid)
        T = frame.calib_lidar.sensor_to_cam
        boxes = camera_labels_to_lidar_boxes(lab.loc, lab.dims_hwl, lab.rot, T)
        b2d, valid = boxes_to_2d(boxes, T, frame.calib_lidar.P2, frame.image_size)
        np.testing.assert_allclose(lab.bbox[valid], b2d[valid], atol=0.01)

    saved = json.loads((out / "report.json").read_text())
    assert set(REPORT_KEYS) <= set(saved)
    for region in ("EAA", "DCA"):
        for c in ("Car", "Pedestrian", "Cyclist"):
            assert {"3d_R11", "3d_R40", "bev_R11", "bev_R40", "2d_R11", "aos_R11",
                    "aos_R40"} <= set(saved[region][c])
        assert {"mAP_3d_R11", "mAP_3d_R40", "mAOS_R11", "mAOS_R40"} <= set(saved[region])
    assert {"Acc@0.25", "Acc@0.5", "mean_iou", "Overall", "Unique", "Multiple"} <= set(saved["grounding"])
    assert saved["grounding"]["n"] == len(ids)
    assert {"cues", "class", "distance"} <= set(saved["breakdown"])
    assert set(saved["dropout"]) == {"none", "-camera", "-lidar", "-radar"}
    # the pooled sensor breakdown per dropped sensor; "none" is the main breakdown
    assert set(saved["dropout_by_sensor"]) == set(saved["dropout"])
    assert saved["dropout_by_sensor"]["none"] == saved["breakdown"]["sensor"]
    for drop, groups in saved["dropout_by_sensor"].items():
        n = {g: v["prompts"] for g, v in groups.items()}
        for x in "CLR":  # every prompt with cue metadata is in exactly one of the pair
            assert n.get(f"needs {x}", 0) + n.get(f"no {x}", 0) == len(ids), (drop, n)
    assert saved["frames"] == len(ids) and saved["split"] == "val"
    assert (out / "pred_drop-radar").is_dir()
    md = (out / "report.md").read_text()
    for words in ("VoD protocol", "| EAA |", "| DCA |", "Grounding", "Modality dropout",
                  "| -lidar |", "Breakdown by class", "Breakdown by sensor",
                  "Modality dropout by needed sensor"):
        assert words in md
    assert rep["dropout"]["none"]["EAA_mAP"] == saved["EAA"]["mAP_3d_R11"]


def test_every_evaluation_pass_shows_a_bar(run_dir, capsys):
    """The full-sensor pass and each modality-dropout pass get a bar of their own."""
    evaluate_checkpoint(run_dir, split="val", drop_each=True, out_dir=run_dir / "eval_bars",
                        max_frames=2, progress=True)
    err = capsys.readouterr().err
    descs = {m.group(1) for m in re.finditer(r"(eval val(?: -\w+)?):", err)}
    assert descs == {"eval val", "eval val -camera", "eval val -lidar", "eval val -radar"}


def test_evaluate_command_with_a_dropped_sensor(run_dir):
    r = subprocess.run([sys.executable, "-m", "t2s", "evaluate", str(run_dir / "checkpoint"),
                        "--split", "val", "--drop", "camera"], cwd=REPO, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = run_dir / "eval" / "val_drop-camera"
    rep = json.loads((out / "report.json").read_text())
    assert rep["drop"] == ["camera"] and list(rep["dropout"]) == ["-camera"]
    assert "dropped: camera" in r.stdout
    bad = subprocess.run([sys.executable, "-m", "t2s", "evaluate", str(run_dir / "nothing")],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "checkpoint file not found" in bad.stderr


@pytest.mark.slow
def test_paper_preset_trains_one_step_on_cpu(root, tmp_path):
    """The paper model (ResNet-101 FPN, 900 queries, 6 layers, 256 dims, CLIP-sized text tower
    with random weights: no weights file in CI) on a reduced input: the tenth-scale images
    of the test root, batch 1 and a 19.2 x 12.8 m point range (BEV 120 x 80 instead of
    320 x 320)."""
    cfg = load_config("paper", [f"data.root={root}", "model.text_options={random_init: true}",
                                "train.max_steps=1", "train.batch_size=1",
                                "train.eval_at_end=false", "data.num_workers=0",
                                "model.point_range=[0, -6.4, -3, 19.2, 6.4, 2]"])
    m = cfg.model
    assert (m.num_queries, m.num_layers, m.dim, m.camera_depth, m.text_encoder) == \
        (900, 6, 256, 101, "clip")
    s = train(cfg, tmp_path / "paper", progress=False, evaluate_fn=lambda *a: {})
    assert s["step"] == 1 and np.isfinite(s["losses"]["total"])
