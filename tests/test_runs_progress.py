"""What training shows on the console: a bar over what bounds the run (steps, or the seconds
of a time budget, never epochs x steps of a budget that stops long before), one line per
periodic evaluation, and a closing summary of steps, time, loss and the final evaluation."""
from __future__ import annotations

import re

import pytest

from engine_root import make_tiny_root
from t2s.config import load_config
from t2s.engine.train import metrics_line, summary_text, train


def fake_eval(model, cfg, max_frames):
    return {"EAA_mAP": 12.345, "DCA_mAP": 20.0, "EAA_mAOS": 10.0, "Acc@0.25": 50.0,
            "Acc@0.5": 25.0, "mean_iou": 0.3}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return make_tiny_root(tmp_path_factory.mktemp("progress") / "root", n_train=4, n_val=2)


def _cfg(root, *extra):
    return load_config("tiny", [f"data.root={root}", *extra])


def _bar_lines(err: str) -> list:
    return [ln for ln in re.split(r"[\r\n]", err) if ln.startswith("train")]


def test_a_time_budget_shows_a_bar_of_seconds(root, tmp_path, capsys):
    # 1000 epochs of 2 steps: the old bar counted to 2000 steps the budget never reaches
    s = train(_cfg(root, "train.epochs=1000", "train.max_steps=0", "train.time_budget_s=0.4",
                   "train.eval_at_end=false"), tmp_path / "run", evaluate_fn=fake_eval)
    cap = capsys.readouterr()
    bars = _bar_lines(cap.err)
    assert bars and all("s of training" in b for b in bars), bars[-1:]
    assert not any("/2000" in b for b in bars)
    assert f"step={s['step']}" in bars[-1] and "100%" in bars[-1]
    assert s["stopped_by"] == "time_budget_s" and s["step"] < 2000
    assert f"done: {s['step']} steps (the time budget)" in cap.out


def test_max_steps_bounds_the_bar_even_with_a_time_budget(root, tmp_path, capsys):
    s = train(_cfg(root, "train.epochs=1000", "train.max_steps=3", "train.time_budget_s=600",
                   "train.eval_at_end=false"), tmp_path / "run", evaluate_fn=fake_eval)
    bars = _bar_lines(capsys.readouterr().err)
    assert "3/3" in bars[-1] and "s of training" not in bars[-1]
    assert s["stopped_by"] == "max_steps"


def test_evaluations_and_the_end_are_summarised_on_the_console(root, tmp_path, capsys):
    s = train(_cfg(root, "train.max_steps=4", "train.eval_every=2", "train.eval_at_end=true"),
              tmp_path / "run", evaluate_fn=fake_eval)
    out = capsys.readouterr().out
    evals = [ln for ln in out.splitlines() if ln.startswith("eval at step")]
    assert len(evals) == 1 and evals[0].startswith("eval at step 2 (")
    assert "EAA mAP 12.35, DCA mAP 20.00, EAA mAOS 10.00, Acc@0.25 50.00" in evals[0]
    done = [ln for ln in out.splitlines() if ln.startswith("done:")]
    assert len(done) == 1 and done[0].startswith("done: 4 steps, ")
    assert "s of training" in done[0] and f"final loss {s['losses']['total']:.3f}" in done[0]
    assert "mean of the last 4 steps" in done[0]
    assert "final evaluation (step 4): EAA mAP 12.35" in out
    assert s["eval"]["step"] == 4 and s["eval"]["EAA_mAP"] == 12.345


def test_no_progress_prints_nothing(root, tmp_path, capsys):
    train(_cfg(root, "train.max_steps=2", "train.eval_every=1", "train.eval_at_end=true"),
          tmp_path / "run", evaluate_fn=fake_eval, progress=False)
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""


def test_summary_lines_without_an_evaluation_or_headline_numbers():
    assert metrics_line({"my_score": 0.5, "note": "x"}) == "my_score 0.5"
    assert metrics_line({}) == "no metrics"
    text = summary_text({"step": 7, "epoch": 3, "train_time_s": 1.25, "wall_s": 2.0,
                         "losses": {"total": 2.0, "cls": 1.0, "cls_aux0": 9.0, "num_targets": 2.0},
                         "stopped_by": "epochs", "eval": None, "loss_steps": 1})
    assert text == "done: 7 steps (the epochs), 1.2 s of training (2.0 s in all); " \
                   "final loss 2.000 (cls 1.000)"
