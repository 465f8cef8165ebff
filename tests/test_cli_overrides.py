"""Config overrides (``key=value``) anywhere on the line of ``train`` and ``evaluate``, also
split around an option (issue 27, item 6); anything else left over is still refused."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch
import yaml

from engine_root import make_tiny_root
from subproc import ENV, REPO
from t2s.cli import OVERRIDE, main

torch.set_num_threads(1)


@pytest.fixture
def captured_train(monkeypatch):
    """Replace the training itself: the config and folder each call would train with."""
    import t2s.commands.train as train_cmd

    calls = []

    def fake_train(cfg, out, **kw):
        calls.append((cfg, out))
        return {"step": 0, "train_time_s": 0.0}

    monkeypatch.setattr(train_cmd, "train", fake_train)
    return calls


@pytest.mark.parametrize("argv", [
    ["--config", "tiny", "data.root=X", "--out", "{out}", "train.max_steps=3", "train.lr=0.002"],
    ["--out", "{out}", "data.root=X", "--config", "tiny", "train.max_steps=3", "--no-progress",
     "train.lr=0.002"],
    ["data.root=X", "--config", "tiny", "train.max_steps=3", "--out", "{out}",
     "--set", "train.lr=0.002"],
    ["--config", "tiny", "--out", "{out}", "data.root=X", "train.max_steps=3", "train.lr=0.002"],
])
def test_train_takes_overrides_anywhere(argv, tmp_path, captured_train):
    out = str(tmp_path / "runs" / "a=1")          # a path with '=' stays the --out value
    assert main(["train", *[a.replace("{out}", out) for a in argv]]) == 0
    (cfg, got), = captured_train
    assert got == out
    assert cfg.data.root == "X" and cfg.train.max_steps == 3 and cfg.train.lr == 0.002


def test_later_overrides_win_in_the_order_written(tmp_path, captured_train):
    assert main(["train", "--config", "tiny", "train.max_steps=3", "--out", str(tmp_path / "r"),
                 "train.max_steps=5"]) == 0
    assert captured_train[0][0].train.max_steps == 5


def test_a_stray_word_is_still_refused(tmp_path, capsys, captured_train):
    with pytest.raises(SystemExit) as e:
        main(["train", "--config", "tiny", "a=1", "--out", str(tmp_path / "r"), "stray"])
    assert e.value.code == 2 and "unrecognized arguments: stray" in capsys.readouterr().err
    with pytest.raises(SystemExit):    # a command without overrides takes none
        main(["info", str(tmp_path), "data.root=X"])
    assert "unrecognized arguments: data.root=X" in capsys.readouterr().err
    assert not captured_train


def test_the_override_pattern():
    for word in ("train.lr=3e-4", "a=1", "model.text_options={small: {dropout: 0.1}}",
                 "data.root=/x/y=z"):
        assert OVERRIDE.match(word), word
    for word in ("runs/a=1", "./a=1", "=1", "1a=2", "-x=1", "a.b", "--set=a=1"):
        assert not OVERRIDE.match(word), word


def test_the_issue_command_trains_from_the_shell(tmp_path):
    """``train --config tiny data.root=X --out R train.max_steps=3`` (the issue's example)."""
    root = make_tiny_root(tmp_path / "root", n_train=4, n_val=2)
    run = tmp_path / "R"
    p = subprocess.run([sys.executable, "-m", "t2s", "train", "--config", "tiny",
                        f"data.root={root}", "--out", str(run), "train.max_steps=3",
                        "train.eval_at_end=false", "--no-progress"],
                       cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["train"]["max_steps"] == 3 and saved["train"]["eval_at_end"] is False
    assert "trained 3 steps" in p.stdout


def test_evaluate_takes_overrides_anywhere(tmp_path, monkeypatch):
    import t2s.commands.evaluate as evaluate_cmd
    from t2s.config import load_config
    from t2s.engine.checkpoint import save_checkpoint
    from t2s.models.tsformer import build_model

    cfg = load_config("tiny", ["data.root=X"])
    save_checkpoint(tmp_path / "run" / "checkpoint", model=build_model(cfg.model),
                    config=cfg.to_dict())
    seen = {}

    def fake_evaluate(checkpoint, **kw):
        seen.update(kw)
        raise KeyboardInterrupt      # stop here: the arguments are what this test looks at

    monkeypatch.setattr(evaluate_cmd, "evaluate_checkpoint", fake_evaluate)
    assert main(["evaluate", str(tmp_path / "run"), "eval.score_threshold=0.3", "--split",
                 "val", "--set", "eval.nms=none", "eval.batch_size=1"]) == 130
    assert seen["overrides"] == ["eval.nms=none", "eval.score_threshold=0.3",
                                 "eval.batch_size=1"]
    assert seen["split"] == "val"
