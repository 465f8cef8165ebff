"""``t2s evaluate`` refuses what cannot work in one line before any work (a device this torch
lacks, a dropout of every sensor, ``--max-frames`` below 1) and, without ``--split``,
evaluates the run's own validation split and says so; ``t2s evaluate-kitti`` says its table
is in % (issue 27, items 2, 9, 10)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from engine_root import make_tiny_root
from subproc import ENV, REPO, one_error_line
from t2s.cli import main

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """The tiny root with a third split, ``mini`` (2 frames), beside train (4) and val (2)."""
    root = make_tiny_root(tmp_path_factory.mktemp("cli_eval") / "root", n_train=4, n_val=2)
    for base in ("lidar", "radar_5frames"):
        (root / base / "ImageSets" / "mini.txt").write_text("00000\n00001\n")
    return root


def _run(root, folder, *over, sensors="C+L+R5"):
    """An untrained tiny checkpoint (and its config.yaml) trained, as it were, with ``over``."""
    from t2s.config import load_config
    from t2s.engine.checkpoint import save_checkpoint
    from t2s.models.tsformer import build_model

    cfg = load_config("tiny", [f"data.root={root}", f"model.sensors={sensors}", *over])
    save_checkpoint(folder / "checkpoint", model=build_model(cfg.model), config=cfg.to_dict())
    cfg.save(folder / "config.yaml")
    return folder


@pytest.fixture(scope="module")
def run_dir(root, tmp_path_factory):
    return _run(root, tmp_path_factory.mktemp("cli_eval_run") / "run", "data.val_split=mini")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch without CUDA")
def test_device_cuda_without_cuda_is_one_line(run_dir, capsys):
    assert main(["evaluate", str(run_dir), "--device", "cuda"]) == 2
    line = one_error_line(capsys)
    assert line.startswith("error: --device cuda: this torch") and "--device cpu" in line
    assert not (run_dir / "eval").exists()


def test_unknown_device_is_one_line(run_dir, capsys):
    assert main(["evaluate", str(run_dir), "--device", "gpu0"]) == 2
    assert "error: --device 'gpu0': not a device; use cpu, cuda or cuda:N" == \
        one_error_line(capsys)


def test_dropping_every_sensor_is_one_line(root, run_dir, tmp_path, capsys):
    assert main(["evaluate", str(run_dir), "--drop", "camera", "--drop", "lidar",
                 "--drop", "radar"]) == 2
    assert one_error_line(capsys) == (
        "error: --drop camera --drop lidar --drop radar: removes every sensor of the model "
        "(model.sensors=C+L+R5); keep at least one")
    lidar_only = _run(root, tmp_path / "l", sensors="L")
    assert main(["evaluate", str(lidar_only), "--drop", "lidar"]) == 2
    assert "(model.sensors=L)" in one_error_line(capsys)
    assert not (run_dir / "eval").exists() and not (lidar_only / "eval").exists()


@pytest.mark.parametrize("n", ["-1", "0"])
def test_max_frames_below_one_is_one_line(run_dir, n, capsys):
    assert main(["evaluate", str(run_dir), "--max-frames", n]) == 2
    assert one_error_line(capsys) == (f"error: --max-frames must be at least 1, got {n} "
                                       f"(leave it out to evaluate every frame)")


def test_the_errors_are_one_line_from_the_shell(run_dir):
    p = subprocess.run([sys.executable, "-m", "t2s", "evaluate", str(run_dir), "--max-frames",
                        "-1"], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.startswith("error: --max-frames") and \
        len(p.stderr.splitlines()) == 1, p


def test_default_split_is_the_runs_own_val_split(run_dir, capsys):
    """The run trained with data.val_split=mini: evaluate reads mini (2 frames), not val."""
    assert main(["evaluate", str(run_dir)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("split: mini (the run's data.val_split; --split to choose another)\n")
    rep = json.loads((run_dir / "eval" / "mini" / "report.json").read_text())
    assert rep["split"] == "mini" and rep["frames"] == 2
    # --split wins; an eval.split override wins over the run's val split and is named
    assert main(["evaluate", str(run_dir), "--split", "val", "--max-frames", "1",
                 "--out", str(run_dir / "ev_val")]) == 0
    assert "split: " not in capsys.readouterr().out
    assert json.loads((run_dir / "ev_val" / "report.json").read_text())["split"] == "val"
    assert main(["evaluate", str(run_dir), "eval.split=train", "--max-frames", "1",
                 "--out", str(run_dir / "ev_train")]) == 0
    assert capsys.readouterr().out.startswith("split: train (eval.split of the overrides;")
    assert json.loads((run_dir / "ev_train" / "report.json").read_text())["split"] == "train"


def test_evaluate_kitti_table_says_percent(root, tmp_path, capsys):
    labels = root / "lidar" / "training" / "label_2"
    pred = tmp_path / "pred"          # the ground truth as predictions, score 1
    pred.mkdir()
    for p in labels.glob("*.txt"):
        (pred / p.name).write_text("".join(ln + " 1.0\n" for ln in p.read_text().splitlines()))
    assert main(["evaluate-kitti", str(labels), str(pred)]) == 0
    lines = capsys.readouterr().out.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("Region"))
    assert lines[head - 1].startswith("3D AP, mAP, mAOS and BEV AP in % (0-100)")
    assert lines[head].split()[:3] == ["Region", "Car", "3D"]
    assert lines[head + 2].startswith("EAA R11")
