"""Outputs a command cannot write and folders it must not write into: one ``error:`` line on
stderr, exit 2, nothing written -- for ``train``, ``synth``, ``evaluate``, ``show``, ``info
--json`` and ``evaluate-kitti --json`` (issue 27, items 2 and 8).

The tests run as root in CI, where permissions do not stop a write: a read-only folder is
simulated through ``os.access`` (what the commands ask before any work) and through a
``PermissionError`` from the write itself (what a read-only file system gives root).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import vod_tmp
from engine_root import make_tiny_root
from subproc import ENV, REPO, one_error_line
from t2s.cli import main

torch.set_num_threads(1)


def _tree(folder: Path) -> dict:
    """Every path under ``folder`` with its bytes (None for a folder)."""
    return {str(p.relative_to(folder)): (None if p.is_dir() else p.read_bytes())
            for p in sorted(folder.rglob("*"))}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return make_tiny_root(tmp_path_factory.mktemp("refusals") / "root", n_train=4, n_val=2)


@pytest.fixture(scope="module")
def run_dir(root, tmp_path_factory):
    """An untrained tiny checkpoint beside its config.yaml (no training needed)."""
    from t2s.config import load_config
    from t2s.engine.checkpoint import save_checkpoint
    from t2s.models.tsformer import build_model

    cfg = load_config("tiny", [f"data.root={root}"])
    run = tmp_path_factory.mktemp("refusals_run") / "run"
    save_checkpoint(run / "checkpoint", model=build_model(cfg.model), config=cfg.to_dict())
    cfg.save(run / "config.yaml")
    return run


def _commands(root, run_dir, out: Path) -> dict:
    """name -> argv writing ``out`` (a folder or a file, as the command writes)."""
    return {
        "train": ["train", "--config", "tiny", f"data.root={root}", "train.max_steps=1",
                  "--out", str(out), "--no-progress"],
        "synth": ["synth", str(out), "--frames", "2", "--image-scale", "0.05", "--workers", "1",
                  "--quiet"],
        "evaluate": ["evaluate", str(run_dir), "--max-frames", "1", "--out", str(out)],
        "show": ["show", str(root), "00000", "--out", str(out / "f.png")],
        "info": ["info", str(root), "--json", str(out / "info.json")],
        "evaluate-kitti": ["evaluate-kitti", str(root / "lidar" / "training" / "label_2"),
                           str(root / "lidar" / "training" / "label_2"),
                           "--json", str(out / "k.json")],
    }


COMMANDS = ["train", "synth", "evaluate", "show", "info", "evaluate-kitti"]


@pytest.mark.parametrize("cmd", COMMANDS)
def test_an_output_under_a_regular_file_is_one_line(cmd, root, run_dir, tmp_path, capsys):
    (tmp_path / "afile").write_text("a file, not a folder")
    before = _tree(tmp_path)
    argv = _commands(root, run_dir, tmp_path / "afile" / "out")[cmd]
    assert main(argv) == 2
    line = one_error_line(capsys)
    assert f"{tmp_path}/afile is a file, not a folder" in line, line
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("cmd", COMMANDS)
def test_a_read_only_folder_is_refused_before_any_work(cmd, root, run_dir, tmp_path, capsys,
                                                       monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **k: False if Path(p) == ro
                        else real(p, mode, **k))
    argv = _commands(root, run_dir, ro / "out")[cmd]
    assert main(argv) == 2
    line = one_error_line(capsys)
    assert f"cannot write into {ro} (permission denied or a read-only file system)" in line, line
    assert _tree(tmp_path) == {"ro": None}


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a folder of mode 0555")
def test_a_real_read_only_folder(root, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert main(["info", str(root), "--json", str(ro / "x.json")]) == 2
        assert "cannot write into" in one_error_line(capsys)
    finally:
        ro.chmod(0o755)


@pytest.mark.parametrize("cmd", ["train", "show", "info"])
def test_a_write_that_fails_midway_is_one_line_and_leaves_nothing(cmd, root, run_dir, tmp_path,
                                                                  capsys, monkeypatch):
    """The folder passes the check, then the write itself is refused (a read-only file
    system as root sees it, a full disk): still one line, nothing left behind."""
    import t2s.commands.info as info
    import t2s.commands.show as show
    import t2s.commands.train as train

    def denied(path, *a, **k):
        raise PermissionError(13, "Permission denied", str(path))

    if cmd == "train":   # the run writes its folder, then the disk refuses
        def train_denied(cfg, out, **k):
            Path(out).mkdir(parents=True, exist_ok=True)
            (Path(out) / "config.yaml").write_text("partial")
            denied(Path(out) / "log.jsonl")
        monkeypatch.setattr(train, "train", train_denied)
    elif cmd == "show":
        monkeypatch.setattr(show, "save_png", lambda fig, path: denied(path))
    else:
        monkeypatch.setattr(info, "atomic_write_json", lambda path, obj: denied(path))
    out = tmp_path / "new"
    assert main(_commands(root, run_dir, out)[cmd]) == 2
    line = one_error_line(capsys)
    assert "Permission denied" in line and str(out) in line, line
    assert not out.exists()


def test_synth_errors_say_error_and_exit_2_from_the_shell(tmp_path):
    for args, text in ((["--frames", "0"], "error: --frames must be at least 1"),
                       (["--image-scale", "2"], "error: --image-scale must lie in (0, 1], got 2.0"),
                       (["--workers", "0"], "error: --workers must be at least 1, got 0")):
        p = subprocess.run([sys.executable, "-m", "t2s", "synth", str(tmp_path / "s"), *args,
                            "--quiet"], cwd=REPO, env=ENV, capture_output=True, text=True,
                           timeout=120)
        assert p.returncode == 2 and p.stderr == text + "\n" and not p.stdout, p
    assert not (tmp_path / "s").exists()


# -- item 8: folders holding something else ---------------------------------------------------
def test_train_refuses_a_folder_that_is_not_a_run_and_resumes_a_run(root, tmp_path, capsys):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    base = ["train", "--config", "tiny", f"data.root={root}", "train.eval_at_end=false",
            "--no-progress"]
    assert main(base + ["train.max_steps=1", "--out", str(foreign)]) == 2
    line = one_error_line(capsys)
    assert f"--out {foreign}: folder is not empty and is not a run folder" in line
    assert ("give a new or empty folder, a run folder to continue it with --resume, or "
            "--exist-ok to add the run to it") in line
    assert _tree(foreign) == {"notes.txt": b"mine"}
    # --exist-ok: on purpose (a script's own notes beside the run); the notes are kept
    assert main(base + ["train.max_steps=1", "--out", str(foreign), "--exist-ok"]) == 0
    assert (foreign / "notes.txt").read_text() == "mine" and (foreign / "checkpoint").is_file()
    # an empty folder is fine; the run folder then resumes
    run = tmp_path / "empty"
    run.mkdir()
    assert main(base + ["train.max_steps=1", "--out", str(run)]) == 0
    assert main(base + ["train.max_steps=2", "--out", str(run), "--resume"]) == 0
    steps = [json.loads(ln).get("step") for ln in (run / "log.jsonl").read_text().splitlines()
             if json.loads(ln)["event"] == "train"]
    assert steps == [1, 2]
    capsys.readouterr()
    # without --resume the run folder is not taken over either (the engine's own refusal)
    assert main(base + ["train.max_steps=2", "--out", str(run)]) == 2
    assert "pass --resume" in one_error_line(capsys)


def test_synth_refuses_a_foreign_folder_and_resumes_its_own_root(tmp_path, capsys):
    args = ["--frames", "2", "--image-scale", "0.05", "--frames-per-scene", "2", "--workers",
            "1", "--quiet"]
    foreign = vod_tmp.write_root(tmp_path / "vod")          # a data root not written by synth
    before = _tree(foreign)
    assert main(["synth", str(foreign), *args]) == 2
    line = one_error_line(capsys)
    assert f"OUT {foreign}: folder is not empty and is not a root written by `t2s synth` " \
           f"(no synth.json); write into a new or empty folder" in line
    assert _tree(foreign) == before
    (foreign / "synth.json").write_text(json.dumps({"image_scale": 0.5}))   # hand-made
    assert main(["synth", str(foreign), *args]) == 2
    assert "its synth.json is not the generator's" in one_error_line(capsys)
    # an empty folder is written; a rerun finds its root complete
    out = tmp_path / "empty"
    out.mkdir()
    assert main(["synth", str(out), *args]) == 0
    assert "wrote 2 frames (0 already present)" in capsys.readouterr().out
    assert main(["synth", str(out), *args]) == 0
    assert "wrote 0 frames (2 already present)" in capsys.readouterr().out
