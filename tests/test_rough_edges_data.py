"""Rough edges a new user hits with data and evaluation (issue 14): label lines read shifted,
the height rule of evaluate-kitti on a shrunk root, a synthetic root written with other
parameters, small scene-split roots, empty prompts, failed runs leaving their --out folder,
and a report in which no box passed the score threshold."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import vod_tmp
from t2s.cli import main
from t2s.data import kitti
from t2s.data.kitti import LABEL_FIELDS, parse_label_lines, read_labels
from t2s.data.vod import VoDRoot
from t2s.errors import DataError, DataWarning

REPO = Path(__file__).resolve().parents[1]
LABEL = Path("lidar") / "training" / "label_2" / "00549.txt"


def _drop(line: str, field: str) -> str:
    parts = line.split()
    del parts[LABEL_FIELDS.index(field)]
    return " ".join(parts)


def _set(line: str, field: str, value: str) -> str:
    parts = line.split()
    parts[LABEL_FIELDS.index(field)] = value
    return " ".join(parts)


@pytest.fixture(scope="module")
def synth6(tmp_path_factory):
    """A root written by ``t2s synth``: 6 frames, 2 a scene (3 scenes), image scale 0.25."""
    out = tmp_path_factory.mktemp("rough") / "synth6"
    subprocess.run([sys.executable, "-m", "t2s", "synth", str(out), "--frames", "6",
                    "--frames-per-scene", "2", "--image-scale", "0.25", "--workers", "1",
                    "--quiet"], check=True, cwd=REPO, capture_output=True)
    return out


@pytest.fixture
def vod_copy(vod_example, tmp_path):
    root = tmp_path / "vod"
    shutil.copytree(vod_example, root, symlinks=True)
    return root


# -- 1. plausibility of label lines -------------------------------------------------------------
def test_real_line_missing_h_is_refused_by_show(vod_copy, tmp_path, capsys):
    p = vod_copy / LABEL
    lines = p.read_text().splitlines()
    lines[1] = _drop(lines[1], "h")   # 16 -> 15 fields: x = -4.75 is read as l
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"00549\.txt:2: field 'l' is -4\.75\d*: box sizes "
                                        r"\(h, w, l\) must be positive \(this line has 15 fields"):
        VoDRoot(vod_copy, radar="R1").frame("00549")
    assert main(["show", str(vod_copy), "00549", "--out", str(tmp_path / "s.png")]) == 2
    out = capsys.readouterr().err
    assert out.startswith("error: ") and "00549.txt:2: field 'l'" in out
    assert len(out.strip().splitlines()) == 1 and not (tmp_path / "s.png").exists()


def test_line_missing_a_field_with_plausible_values_is_refused(vod_copy):
    p = vod_copy / LABEL
    lines = p.read_text().splitlines()
    lines[0] = _drop(lines[0], "h")   # x = 2.83 > 0 moves into l: every value still plausible
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"00549\.txt:1: 15 fields, but line 2 has 16: a field "
                                        r"is missing or extra"):
        read_labels(p)


def test_single_line_file_missing_a_field_warns_on_alpha(vod_copy, monkeypatch):
    monkeypatch.setattr(kitti, "_alpha_warned", set())
    p = vod_copy / LABEL
    first = p.read_text().splitlines()[0]
    p.write_text(_drop(first, "h") + "\n")   # no other line to compare with
    with pytest.warns(DataWarning, match=r"00549\.txt:1: alpha -1\.7082 differs from "
                                         r"rot - atan2\(x, z\)"):
        VoDRoot(vod_copy, radar="R1").frame("00549")


GOOD = ("Car 0 1 -1.5 10.0 20.0 110.0 90.0 1.5 1.8 4.2 2.0 1.6 12.0 -1.4 0.9")


@pytest.mark.parametrize("field,value,why", [
    ("h", "-1.5", r"field 'h' is -1\.5: box sizes \(h, w, l\) must be positive"),
    ("w", "0", r"field 'w' is 0: box sizes"),
    ("l", "nan", r"field 'l' is not finite"),
    ("alpha", "3.5", r"field 'alpha' is 3\.5: outside \[-pi, pi\]"),
    ("rot", "7.0", r"field 'rot' is 7\.0: outside \[-2 pi, 2 pi\]"),
    ("occluded", "5", r"field 'occluded' is 5: expected an occlusion code 0, 1, 2 or 3"),
    ("occluded", "1.5", r"field 'occluded' is 1\.5"),
    ("truncated", "-1", r"field 'truncated' is -1: expected a truncation in \[0, 1\], VoD's "
                        r"moving flag"),
    ("truncated", "2.5", r"field 'truncated' is 2\.5"),
    ("x2", "5.0", r"field 'x2' is 5\.0, left of x1 = 10\.0: the 2D box is inverted"),
    ("y2", "5.0", r"field 'y2' is 5\.0, above y1 = 20\.0"),
])
def test_implausible_fields_name_file_line_and_field(field, value, why):
    lines = [GOOD, _set(GOOD, field, value)]
    with pytest.raises(DataError, match=r"^f\.txt:2: " + why):
        parse_label_lines(lines, "f.txt")
    from t2s.eval.kitti_io import _parse_fast  # the bulk reader of evaluate-kitti
    with pytest.raises(DataError, match=r"^f\.txt:2: " + why):
        _parse_fast(lines, "f.txt", need_score=False)
    if value != "0":  # prediction files may hold sizes rounded to 0, nothing else
        with pytest.raises(DataError, match=r"^f\.txt:2: " + why):
            _parse_fast(lines, "f.txt", need_score=True)


def test_plausible_lines_still_read():
    lines = [GOOD,
             _set(GOOD, "truncated", "0.35"),          # KITTI truncation
             _set(GOOD, "truncated", "17"),            # a VoD track id
             _set(GOOD, "rot", "-4.70"),               # VoD rot beyond -pi (REFERENCE.md §2)
             _set(_set(GOOD, "alpha", "3.141593"), "occluded", "3"),   # rounded pi, unknown
             "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10 1"]
    lab = parse_label_lines(lines, "f.txt")
    assert len(lab) == 6 and list(lab.truncated[:3]) == [0.0, 0.35, 17.0]
    with pytest.raises(DataError, match="box sizes"):
        parse_label_lines([_set(GOOD, "h", "0.000000")], "f.txt")
    from t2s.eval.kitti_io import _parse_fast
    assert len(_parse_fast([_set(GOOD, "h", "0.000000")], "p.txt", need_score=True)) == 1
    with pytest.raises(DataError, match=r"f\.txt:1: expected 15 or 16 fields, found 14 "
                                        r"\(layout: class truncated occluded alpha .* rot "
                                        r"\[score\]\)"):
        parse_label_lines([_drop(GOOD, "h")[:-4]], "f.txt")


def test_real_frames_and_a_fresh_synthetic_root_read_without_complaint(vod_example, synth6,
                                                                     monkeypatch):
    monkeypatch.setattr(kitti, "_alpha_warned", set())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for fid in ("00549", "01047"):
            assert len(VoDRoot(vod_example, radar="R1").frame(fid).labels) > 10
        root = VoDRoot(synth6)
        for fid in root.ids:
            f = root.frame(fid)
            assert f.all_labels is not None and len(f.all_labels) >= len(f.labels)


def test_evaluate_kitti_refuses_an_implausible_ground_truth_line(tmp_path, capsys):
    gt, pred = tmp_path / "gt", tmp_path / "pred"
    gt.mkdir()
    pred.mkdir()
    (gt / "00000.txt").write_text(GOOD + "\n" + _set(GOOD, "w", "-0.7") + "\n")
    (pred / "00000.txt").write_text(GOOD + "\n")
    assert main(["evaluate-kitti", str(gt), str(pred)]) == 2
    out = capsys.readouterr().err
    assert "00000.txt:2: field 'w' is -0.7: box sizes (h, w, l) must be positive" in out


# -- 2. evaluate-kitti applies the height rule in the root's pixels ------------------------------
def test_evaluate_kitti_reads_the_pixel_scale_of_the_root_holding_gt(synth6, tmp_path, capsys):
    gt = synth6 / "lidar" / "training" / "label_all"   # every object: many small boxes
    pred = tmp_path / "pred"
    shutil.copytree(gt, pred)                           # ground truth as predictions (score 1)
    assert main(["evaluate-kitti", str(gt), str(pred), "--json", str(tmp_path / "a.json")]) == 0
    out = capsys.readouterr().out
    assert ("height rule: 2D boxes under 10 px tall are ignored (VoD's 40 px x pixel scale 0.25 "
            f"from {synth6 / 'synth.json'}") in out
    auto = json.loads((tmp_path / "a.json").read_text())
    assert auto["height_rule"] == {"min_height": 10.0, "pixel_scale": 0.25,
                                   "source": str(synth6 / "synth.json")}
    assert main(["evaluate-kitti", str(gt), str(pred), "--pixel-scale", "1",
                 "--json", str(tmp_path / "b.json")]) == 0
    assert "under 40 px tall are ignored (VoD's 40 px x --pixel-scale 1)" in capsys.readouterr().out
    full = json.loads((tmp_path / "b.json").read_text())
    assert auto["EAA"]["mAP_3d_R40"] > full["EAA"]["mAP_3d_R40"]   # more boxes count
    assert main(["evaluate-kitti", str(gt), str(pred), "--min-height", "25"]) == 0
    assert "under 25 px tall are ignored (--min-height)" in capsys.readouterr().out
    assert main(["evaluate-kitti", str(gt), str(pred), "--min-height", "25",
                 "--pixel-scale", "1"]) == 2
    assert "error: give --min-height or --pixel-scale, not both" in capsys.readouterr().err
    plain = tmp_path / "plain"                          # folders outside any root: VoD's 40 px
    shutil.copytree(gt, plain)
    assert main(["evaluate-kitti", str(plain), str(pred)]) == 0
    assert "under 40 px tall are ignored (VoD's 40 px: no synth.json above GT_DIR" in \
        capsys.readouterr().out


# -- 3. a root made by `t2s synth` with other parameters --------------------------------------
def test_notebook_data_root_names_the_differing_parameters_and_the_way_out(synth6):
    from t2s import workbench as wb
    logs = []
    with pytest.raises(ValueError, match=r"synth\.json: this root was written by `t2s synth` "
                                         r"with frames 6, frames_per_scene 2 \(asked: frames 30, "
                                         r"frames_per_scene 10\); set synthetic_frames = 0 to "
                                         r"read the root as it is"):
        wb.data_root(synth6, 30, 0, 0.25, log=logs.append)   # notebook 01's defaults
    assert wb.data_root(synth6, 0, 0, 0.25, log=logs.append) == synth6
    # a bigger root serves a smaller request with its own parameters (frames per scene too)
    assert wb.data_root(synth6, 4, 0, 0.25, log=logs.append) == synth6
    assert json.loads((synth6 / "synth.json").read_text())["frames"] == 6


def test_synth_command_names_the_differing_parameters(synth6, capsys):
    assert main(["synth", str(synth6), "--frames", "7", "--frames-per-scene", "2",
                 "--image-scale", "0.5", "--quiet"]) == 2
    assert re.search(r"^error: .*other parameters \(frames: 6 written, 7 asked; "
                     r"image_scale: 0\.25 written, 0\.5 asked\)", capsys.readouterr().err)


# -- 4. small scene-split roots ---------------------------------------------------------------
def test_small_scene_split_warns_once_naming_the_counts(synth6, monkeypatch):
    from t2s.data import dataset as D
    monkeypatch.setattr(D, "_small_split_warned", set())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            D.GroundingDataset(synth6, "train", sensors="L")
            D.GroundingDataset(synth6, "val", sensors="L")
    msgs = [str(w.message) for w in caught if issubclass(w.category, DataWarning)]
    assert msgs == [f"{synth6}: split 'train' holds 2 of 6 frames (33%; 59% nominal) because "
                    f"the synthetic root is split by scene (2 frames a scene: train 2 frames / "
                    f"1 scene, val 2 frames / 1 scene, test 2 frames / 1 scene); write more "
                    f"frames or fewer a scene (t2s synth --frames N --frames-per-scene K)"]


def test_roots_with_even_splits_do_not_warn(tmp_path, monkeypatch):
    from t2s.data import dataset as D
    monkeypatch.setattr(D, "_small_split_warned", set())
    ids = [f"{i:05d}" for i in range(20)]
    root = vod_tmp.write_root(tmp_path / "r", ids=ids, splits={"train": ids[:12], "val": ids[12:15],
                                                                "test": ids[15:]})
    (root / "synth.json").write_text(json.dumps({"frames": 20, "frames_per_scene": 1,
                                                 "image_scale": 1.0}))
    vod_root = VoDRoot(root, radar="R1")
    assert [D.small_scene_split(vod_root, s) for s in ("train", "val", "test")] == [None] * 3
    (root / "synth.json").unlink()          # not a synthetic root: nothing to say either
    (root / "lidar" / "ImageSets" / "train.txt").write_text("00000\n")
    assert D.small_scene_split(VoDRoot(root, radar="R1"), "train") is None


# -- 5. empty prompts ---------------------------------------------------------------------------
def test_empty_prompt_file_is_an_error_naming_it(tmp_path, capsys):
    root = vod_tmp.write_root(tmp_path / "r")
    p = root / "lidar" / "training" / "prompt" / "00002.txt"
    p.write_text("  \n\n")
    vod = VoDRoot(root, radar="R1")
    assert vod.frame("00001").prompt
    with pytest.raises(DataError, match=rf"^{p}: prompt file is empty"):
        vod.frame("00002")
    assert main(["show", str(root), "00002", "--out", str(tmp_path / "s.png")]) == 2
    assert f"error: {p}: prompt file is empty" in capsys.readouterr().err


def test_typed_empty_prompt_is_a_value_error(tmp_path):
    from t2s.workbench import with_prompt
    frame = VoDRoot(vod_tmp.write_root(tmp_path / "r"), radar="R1").frame("00001")
    for bad in ("", "   ", "\n"):
        with pytest.raises(ValueError, match=r"prompt for frame 00001 is empty"):
            with_prompt(frame, bad)
    assert with_prompt(frame, None) is frame          # the explorer's empty box: the frame's own
    assert with_prompt(frame, "the red car").prompt == "the red car"


# -- 6. a failed run leaves its --out folder as it found it ------------------------------------
@pytest.fixture(scope="module")
def untrained_run(synth6, tmp_path_factory):
    """A checkpoint of the untrained tiny model on ``synth6`` (no training needed)."""
    from t2s.config import load_config
    from t2s.engine.checkpoint import save_checkpoint
    from t2s.models.tsformer import build_model
    cfg = load_config("tiny", [f"data.root={synth6}", "model.text_encoder=small"])
    run = tmp_path_factory.mktemp("rough_run") / "run"
    save_checkpoint(run / "checkpoint", model=build_model(cfg.model), config=cfg.to_dict())
    return run


@pytest.fixture(scope="module")
def broken_root(synth6, tmp_path_factory):
    """``synth6`` with an implausible line in the label file of a val frame."""
    root = tmp_path_factory.mktemp("rough_broken") / "root"
    shutil.copytree(synth6, root, symlinks=True)
    fid = (root / "lidar" / "ImageSets" / "val.txt").read_text().split()[0]
    p = root / "lidar" / "training" / "label_2" / f"{fid}.txt"
    p.write_text(_set(p.read_text().splitlines()[0], "h", "-1") + "\n")
    return root


def _siblings(folder: Path) -> list:
    return sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []


def test_failed_evaluate_leaves_no_new_folder_and_no_half_written_report(
        untrained_run, broken_root, synth6, tmp_path, capsys):
    ckpt = str(untrained_run / "checkpoint")
    bad = ["--set", f"data.root={broken_root}"]
    out = tmp_path / "new" / "ev"
    assert main(["evaluate", ckpt, "--out", str(out)] + bad) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]  # not tqdm's
    assert len(err) == 1 and err[0].startswith("error: ") and "field 'h' is -1" in err[0]
    assert not (tmp_path / "new").exists()
    assert main(["evaluate", ckpt] + bad) == 2                 # default RUN_DIR/eval/val
    assert not (untrained_run / "eval").exists()
    # an existing folder: a failed run changes nothing in it
    out = tmp_path / "ev"
    out.mkdir()
    (out / "mine.txt").write_text("kept")
    assert main(["evaluate", ckpt, "--out", str(out)]) == 0
    capsys.readouterr()
    assert _siblings(out) == ["mine.txt", "pred", "report.json", "report.md"]
    before = {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    assert main(["evaluate", ckpt, "--out", str(out), "--max-frames", "1"] + bad) == 2
    assert {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()} == before
    assert _siblings(tmp_path) == ["ev"]                      # no temporary folder left
    assert main(["evaluate", ckpt, "--out", str(out), "--max-frames", "1"]) == 0
    assert len(list((out / "pred").iterdir())) == 1            # pred/ replaced, not merged
    assert (out / "mine.txt").read_text() == "kept"
    assert main(["evaluate", ckpt]) == 0                       # the default folder
    assert _siblings(untrained_run / "eval") == ["val"]
    assert "wrote " + str(untrained_run / "eval" / "val") in capsys.readouterr().out


def test_failed_synth_leaves_no_new_folder(tmp_path, monkeypatch, capsys):
    from t2s.data.synth import writer
    real = writer.generate_frame
    calls = []

    def flaky(spec, index, *a, **k):
        calls.append(index)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(spec, index, *a, **k)

    monkeypatch.setattr(writer, "generate_frame", lambda *a, **k: (_ for _ in ()).throw(
        RuntimeError("simulated failure")))
    out = tmp_path / "s"
    with pytest.raises(RuntimeError, match="simulated"):
        main(["synth", str(out), "--frames", "2", "--workers", "1", "--image-scale", "0.1",
              "--quiet"])
    assert not out.exists()
    monkeypatch.setattr(writer, "generate_frame", flaky)
    assert main(["synth", str(out), "--frames", "3", "--workers", "1", "--image-scale", "0.1",
                 "--quiet"]) == 130
    assert re.fullmatch(r"interrupted: 1 of 3 frames written to .*; rerun the same command to "
                        r"finish\n", capsys.readouterr().err)
    assert len(list((out / "lidar" / "training" / "prompt_meta").glob("*.json"))) == 1


def test_output_folder_helpers(tmp_path):
    from t2s.commands.outdir import removing_on_failure, staged_output
    new = tmp_path / "a" / "run"
    with pytest.raises(KeyboardInterrupt):
        with removing_on_failure(new):
            new.mkdir(parents=True)
            (new / "log.jsonl").write_text("{}")
            raise KeyboardInterrupt
    assert not (tmp_path / "a").exists()
    old = tmp_path / "old"
    old.mkdir()
    (old / "notes.txt").write_text("mine")
    with pytest.raises(ValueError):
        with removing_on_failure(old):
            (old / "config.yaml").write_text("x")
            raise ValueError("boom")
    assert _siblings(old) == ["notes.txt"]
    with pytest.raises(ValueError):
        with removing_on_failure(new, keep=lambda p: (p / "checkpoint").exists()):
            new.mkdir(parents=True)
            (new / "checkpoint").write_text("weights")
            raise ValueError("boom")
    assert _siblings(new) == ["checkpoint"]
    with pytest.raises(ValueError):
        with staged_output(tmp_path / "b" / "ev") as st:
            (st.path / "report.json").write_text("{}")
            raise ValueError("boom")
    assert not (tmp_path / "b").exists()
    with staged_output(old) as st:
        (st.path / "notes.txt").write_text("new")
        (st.path / "pred").mkdir()
    assert _siblings(old) == ["notes.txt", "pred"] and (old / "notes.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "old"]


# -- 7. no box passed the score threshold -------------------------------------------------------
def test_report_says_when_no_box_passed_the_score_threshold(untrained_run, tmp_path, capsys):
    ckpt = str(untrained_run / "checkpoint")
    out = tmp_path / "ev"
    assert main(["evaluate", ckpt, "--out", str(out), "--set", "eval.score_threshold=0.9999"]) == 0
    printed = capsys.readouterr().out
    note = "no predicted box passed the score threshold 0.9999 in 2 frames: every AP is 0"
    rep = json.loads((out / "report.json").read_text())
    assert len(rep["notes"]) == 1 and rep["notes"][0].startswith(note)
    assert f"**Note:** {note}" in (out / "report.md").read_text()
    assert f"note: {note}" in printed
    assert all(p.read_text() == "" for p in (out / "pred").iterdir())
    assert main(["evaluate", ckpt, "--out", str(out), "--set", "eval.score_threshold=0"]) == 0
    assert "note:" not in capsys.readouterr().out
    assert json.loads((out / "report.json").read_text())["notes"] == []


def test_failed_train_leaves_no_new_folder(synth6, tmp_path):
    """Training that fails before its first checkpoint (a bad label in a training frame)
    removes the run folder it created; an existing folder keeps only what it held."""
    from t2s.cli import main
    root = tmp_path / "root"
    shutil.copytree(synth6, root, symlinks=True)
    for fid in (root / "lidar" / "ImageSets" / "train.txt").read_text().split():
        p = root / "lidar" / "training" / "label_2" / f"{fid}.txt"
        if p.read_text().strip():
            p.write_text(_set(p.read_text().splitlines()[0], "h", "-1") + "\n")
    out = tmp_path / "runs" / "new"
    args = ["train", "--config", "tiny", f"data.root={root}", "train.max_steps=2",
            "--out", str(out), "--no-progress"]
    assert main(args) == 2
    assert not out.exists() and not out.parent.exists()
    out.mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    assert main(args) == 2
    assert _siblings(out) == ["notes.txt"]
