"""The demo trains a number of steps (the same on a loaded and a quiet machine), says how long
it will take once it has timed its first steps, and warns on a machine much slower than the
README's."""
from __future__ import annotations

import json

import pytest

from engine_root import synth_root
from t2s import demo


def _records(rate, steps, every=10, warm=5.0):
    """Train records of a run at ``rate`` steps/s after a slow first step (``warm`` s)."""
    out = [{"event": "start", "step": 0}]
    for s in [1, *range(every, steps + 1, every)]:
        out.append({"event": "train", "step": s, "train_time_s": warm + (s - 1) / rate})
    return out


def test_step_rate_skips_the_warm_up_and_waits_for_the_probe():
    recs = _records(2.0, 100)
    assert demo.step_rate(recs, (10, 30)) == pytest.approx((2.0, 10, 30))
    assert demo.step_rate(recs[:3], (10, 30)) is None       # only steps 1 and 10 so far
    assert demo.step_rate([], (10, 30)) is None


def test_estimate_and_warning_lines():
    b = {**demo.BUDGET, "train_steps": 1000, "reference_steps_per_s": 1.08}
    quiet = demo.estimate_lines(1.1, 30, b, span=(10, 30))
    assert len(quiet) == 1 and "about 15 minutes" in quiet[0] and "1.10 steps/s" in quiet[0]
    slow = demo.estimate_lines(0.25, 30, b)
    assert len(slow) == 2 and "about 65 minutes" in slow[0]
    assert slow[1].startswith("[demo] warning:") and "4.3x slower" in slow[1]
    assert "the numbers will still be the README's" in slow[1]
    assert len(demo.estimate_lines(0.6, 30, b)) == 1        # above half the reference: no warning


def test_budget_is_a_step_count_with_its_reference_rate():
    b = demo.BUDGET
    assert b["train_steps"] == 1000 and "train_seconds" not in b
    assert b["reference_steps_per_s"] == pytest.approx(974 / 906, abs=0.01)
    # the whole demo stays in its promise on the README's machine (data 61 s, the rest)
    assert 61 + b["train_steps"] / b["reference_steps_per_s"] + b["rest_seconds"] \
        < 60 * b["total_minutes"]


def test_main_refuses_the_old_time_budget(capsys):
    with pytest.raises(SystemExit) as e:
        demo.main(["--train-seconds", "900"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--train-seconds is gone" in err and "--steps" in err


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return synth_root(tmp_path_factory.getbasetemp())


def test_train_stage_on_a_tiny_budget(root, tmp_path, capsys):
    """A few steps of the tiny preset through the demo's training stage: the estimate (and,
    against an impossible reference rate, the warning) printed, the step count exact; a
    rerun reuses the checkpoint; another budget does not resume the old run silently."""
    b = {**demo.BUDGET, "preset": "tiny", "train_steps": 6, "rate_probe": (1, 4),
         "reference_steps_per_s": 1e6}
    run = tmp_path / "train"
    s = demo.train_stage(b, root, run, threads=1)
    out = capsys.readouterr().out
    assert s["step"] == 6 and s["steps_per_s"] > 0 and s["batch_size"] == 2
    assert "6 steps to train" in out
    assert "steps/s over steps 1-4" in out and "training ends in about" in out
    assert "[demo] warning: this machine trains" in out
    cfg = (run / "config.yaml").read_text()
    assert "max_steps: 6" in cfg and "time_budget_s: 0" in cfg

    again = demo.train_stage(b, root, run, threads=1)       # finished: kept as it is
    out = capsys.readouterr().out
    assert again["step"] == 6 and again["steps_per_s"] is None
    assert "reusing the trained checkpoint (6 steps)" in out and "steps/s over" not in out

    fast = {**b, "reference_steps_per_s": 1e-3, "train_steps": 8}
    third = demo.train_stage(fast, root, run, threads=1)
    out = capsys.readouterr().out
    assert third["step"] == 8 and "warning" not in out
    log = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines()]
    # the old run is either kept aside (the trainer refused the changed config) or resumed
    # with the change on record; never trained on under the old config's name
    assert (tmp_path / "train.previous").is_dir() or any(r["event"] == "resume" for r in log)
    assert "max_steps: 8" in (run / "config.yaml").read_text()
