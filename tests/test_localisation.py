"""benchmarks/localisation.py: bird's-eye offsets of a run's boxes to the referred and to every
object, against hand-computed values."""
from __future__ import annotations

import json

import numpy as np
import pytest

from benchmark_script import load_benchmark

loc = load_benchmark("localisation")


def _line(name, x, z, score=None):
    # class trunc occ alpha x1 y1 x2 y2 h w l x y z rot [score]
    fields = [name, "0", "0", "0", "10", "10", "20", "20", "1.5", "1.6", "4.0",
              f"{x}", "1.5", f"{z}", "0"]
    return " ".join(fields + ([f"{score}"] if score is not None else [])) + "\n"


def test_nearest_offsets_by_hand():
    pred = np.array([[0.0, 10.0], [5.0, 20.0]])
    gt = np.array([[1.0, 13.0], [5.0, 21.5]])
    # pred 0: distances sqrt(1+9)=3.16 and sqrt(25+132.25): nearest gt 0 -> (1, 3)
    # pred 1: nearest gt 1 -> (0, 1.5)
    np.testing.assert_allclose(loc.nearest_offsets(pred, gt), [[1.0, 3.0], [0.0, 1.5]])
    with pytest.raises(ValueError, match="no ground-truth"):
        loc.nearest_offsets(pred, np.zeros((0, 2)))


def test_summarise_medians_and_share_within_2m():
    s = loc.summarise(np.array([[1.0, 3.0], [0.0, 1.5], [-0.5, -1.0]]))
    assert s["n"] == 3
    assert s["median_abs_lateral_m"] == pytest.approx(0.5)
    assert s["median_depth_m"] == pytest.approx(1.5)
    assert s["median_abs_depth_m"] == pytest.approx(1.5)
    assert s["within_2m"] == pytest.approx(2 / 3)     # 3.16 m is out, 1.5 and 1.12 m are in


def test_run_offsets_top1_against_referred_topk_against_any(tmp_path):
    root = tmp_path / "root"
    lab = root / "lidar" / "training"
    (lab / "label_2").mkdir(parents=True)
    (lab / "label_all").mkdir(parents=True)
    run = tmp_path / "run"
    (run / "eval_val" / "pred").mkdir(parents=True)
    # frame 0: the referred car at (4, 20); another car at (0, 10)
    (lab / "label_2" / "00000.txt").write_text(_line("Car", 4, 20))
    (lab / "label_all" / "00000.txt").write_text(_line("Car", 4, 20) + _line("Car", 0, 10))
    # the top box sits on the unreferred car, the second on the referred one
    (run / "eval_val" / "pred" / "00000.txt").write_text(
        _line("Car", 0.5, 10, 0.9) + _line("Car", 4, 21, 0.4))
    # frame 1 has no prediction: left out
    (lab / "label_2" / "00001.txt").write_text(_line("Car", 1, 5))
    (lab / "label_all" / "00001.txt").write_text(_line("Car", 1, 5))
    (run / "eval_val" / "pred" / "00001.txt").write_text("")
    out = tmp_path / "out.json"
    loc.main([str(run), "--root", str(root), "--k", "2", "--out", str(out)])
    r = json.loads(out.read_text())["runs"][0]
    assert r["frames_left_out"] == 1
    top1 = r["top1_vs_referred"]               # (0.5, 10) against (4, 20): (3.5, 10)
    assert top1["n"] == 1 and top1["median_abs_lateral_m"] == pytest.approx(3.5)
    assert top1["median_depth_m"] == pytest.approx(10.0) and top1["within_2m"] == 0.0
    any2 = r["top2_vs_any"]                    # (-0.5, 0) and (0, -1): both within 2 m
    assert any2["n"] == 2 and any2["within_2m"] == 1.0
    assert any2["median_abs_lateral_m"] == pytest.approx(0.25)
    assert any2["median_depth_m"] == pytest.approx(-0.5)


def test_run_without_predictions_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no predictions"):
        loc.main([str(tmp_path / "nothing"), "--root", str(tmp_path)])
