"""A resumed run's folder describes the run: allowed option changes (the budget, the
bookkeeping) are applied, written into config.yaml and recorded in config_changes.jsonl with
the step they hold from, with a one-line notice; changes that make another run (the model,
the optimiser) are refused and leave the folder as it was."""
from __future__ import annotations

import json

import pytest

from engine_root import make_tiny_root
from t2s.config import load_config
from t2s.engine.checkpoint import CheckpointError, load_checkpoint
from t2s.engine.train import CONFIG_CHANGES, record_resume, train


def no_eval(model, cfg, max_frames):
    return {}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return make_tiny_root(tmp_path_factory.mktemp("resume") / "root", n_train=4, n_val=2)


def _cfg(root, *extra):
    return load_config("tiny", [f"data.root={root}", "train.eval_at_end=false", *extra])


def _jsonl(path):
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]


def test_resume_with_a_longer_budget_records_the_change(root, tmp_path, capsys):
    run = tmp_path / "run"
    train(_cfg(root, "train.max_steps=2"), run, progress=False, evaluate_fn=no_eval)
    assert not (run / CONFIG_CHANGES).exists()
    capsys.readouterr()

    longer = _cfg(root, "train.max_steps=4", "train.log_every=2")
    assert train(longer, run, resume=True, progress=False, evaluate_fn=no_eval)["step"] == 4
    err = capsys.readouterr().err
    notice = [ln for ln in err.splitlines() if "changed options" in ln]
    assert len(notice) == 1
    assert "resumed at step 2" in notice[0] and "train.max_steps 2 -> 4" in notice[0]
    assert "train.log_every 1 -> 2" in notice[0] and CONFIG_CHANGES in notice[0]
    # the folder says what the run is now, and what changed when
    assert load_config(run / "config.yaml").to_dict() == longer.to_dict()
    assert _jsonl(run / CONFIG_CHANGES) == [
        {"step": 2, "key": "train.log_every", "old": 1, "new": 2},
        {"step": 2, "key": "train.max_steps", "old": 2, "new": 4}]
    resume = [r for r in _jsonl(run / "log.jsonl") if r["event"] == "resume"]
    assert resume[0]["config_changes"] == [{"key": "train.log_every", "old": 1, "new": 2},
                                           {"key": "train.max_steps", "old": 2, "new": 4}]

    # resuming from the run's own config.yaml changes nothing and says nothing
    again = load_config(run / "config.yaml", ["train.max_steps=5"])
    train(again, run, resume=True, progress=False, evaluate_fn=no_eval)
    assert [(r["step"], r["key"]) for r in _jsonl(run / CONFIG_CHANGES)] == [
        (2, "train.log_every"), (2, "train.max_steps"), (4, "train.max_steps")]
    same = load_config(run / "config.yaml")
    capsys.readouterr()
    assert train(same, run, resume=True, progress=False, evaluate_fn=no_eval)["step"] == 5
    assert "changed options" not in capsys.readouterr().err
    assert len(_jsonl(run / CONFIG_CHANGES)) == 3


def test_resume_that_changes_the_model_is_refused(root, tmp_path, capsys):
    run = tmp_path / "run"
    first = _cfg(root, "train.max_steps=1")
    train(first, run, progress=False, evaluate_fn=no_eval)
    before = (run / "config.yaml").read_text()
    other = _cfg(root, "train.max_steps=3", "model.num_queries=4", "train.lr=0.01")
    with pytest.raises(CheckpointError) as e:
        train(other, run, resume=True, progress=False, evaluate_fn=no_eval)
    msg = str(e.value)
    assert "model.num_queries: checkpoint 8 vs now 4" in msg and "train.lr" in msg
    assert "train.max_steps" in msg and "another --out" in msg   # what may change, what to do
    assert (run / "config.yaml").read_text() == before
    assert not (run / CONFIG_CHANGES).exists()
    assert load_checkpoint(run)["step"] == 1


def test_a_second_resume_of_the_same_checkpoint_replaces_its_records(root, tmp_path):
    """A resume that stopped before saving leaves the checkpoint's config as it was; resuming
    it again (with the old values or others) restates the changes of that step."""
    run = tmp_path / "run"
    cfg = _cfg(root, "train.max_steps=1")
    train(cfg, run, progress=False, evaluate_fn=no_eval)
    (run / CONFIG_CHANGES).write_text(json.dumps({"step": 0, "key": "train.max_steps", "old": 9,
                                                  "new": 1}) + "\n")
    record_resume(run, _cfg(root, "train.max_steps=7"), 1, [("train.max_steps", 1, 7)])
    record_resume(run, _cfg(root, "train.max_steps=8"), 1, [("train.max_steps", 1, 8)])
    assert [(r["step"], r["new"]) for r in _jsonl(run / CONFIG_CHANGES)] == [(0, 1), (1, 8)]
    assert load_config(run / "config.yaml").train.max_steps == 8
    record_resume(run, cfg, 1, [], announce=False)        # back to the checkpoint's values
    assert [(r["step"], r["new"]) for r in _jsonl(run / CONFIG_CHANGES)] == [(0, 1)]
    assert load_config(run / "config.yaml").train.max_steps == 1
