"""Ctrl-C and SIGTERM in training: the step it finished is saved, one line says how to resume,
and the printed command continues the run exactly."""
from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from engine_root import synth_root
from subproc import ENV, REPO, local_command, wait_for
from t2s.config import load_config
from t2s.engine.checkpoint import load_checkpoint
from t2s.engine.train import Dist, StopSignals, TrainingInterrupted, train


@pytest.fixture(scope="session")
def root(tmp_path_factory):
    return synth_root(tmp_path_factory.getbasetemp())


def no_eval(model, cfg, max_frames):
    return {}


def _over(root, *extra):
    # constant lr: a resumed run with another max_steps follows the same schedule
    return [f"data.root={root}", "train.deterministic=true", "train.eval_at_end=false",
            "train.scheduler=constant", *extra]


def _log(run):
    p = Path(run) / "log.jsonl"
    return [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()] if p.exists() else []


def _start_training(run, over):
    cmd = [sys.executable, "-m", "t2s", "train", "--config", "tiny", *over, "--out", str(run),
           "--no-progress"]
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _no_tmp_files(folder):
    return not [p.name for p in Path(folder).iterdir() if p.name.endswith(".tmp")]


# -- training ---------------------------------------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_saves_the_step_and_the_printed_command_resumes_it(root, tmp_path, sig):
    run = tmp_path / "run"
    base = _over(root, "data.flip_prob=0.5")
    proc = _start_training(run, base + ["train.max_steps=1000"])
    wait_for(lambda: any(r["event"] == "train" for r in _log(run)), proc, "a training step")
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, out + err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    name = signal.Signals(sig).name
    m = re.fullmatch(rf"interrupted by {name}: step (\d+) saved to (\S+); resume with: (.+)",
                     lines[0])
    assert m, lines[0]
    step = int(m.group(1))
    assert Path(m.group(2)) == run / "checkpoint"
    assert load_checkpoint(run)["step"] == step >= 1
    assert _no_tmp_files(run)
    assert [r for r in _log(run) if r["event"] == "checkpoint"][-1]["step"] == step
    if sig == signal.SIGTERM:
        return
    # the printed command continues the run from that step (two more steps here) ...
    more = subprocess.run(local_command(m.group(3)) + ["--set", f"train.max_steps={step + 2}"],
                          cwd=REPO, env=ENV, capture_output=True, text=True, timeout=240)
    assert more.returncode == 0, more.stdout + more.stderr
    state = load_checkpoint(run)
    assert state["step"] == step + 2
    assert any(r["event"] == "resume" and r["step"] == step for r in _log(run))
    # ... exactly as a run that was never interrupted
    ref = train(load_config("tiny", base + [f"train.max_steps={step + 2}"]), tmp_path / "ref",
                progress=False, evaluate_fn=no_eval, keep_model=True)["model"]
    for k, v in ref.state_dict().items():
        torch.testing.assert_close(state["model"][k], v, rtol=0, atol=1e-6, msg=k)


def test_repeated_ctrl_c_leaves_nothing_broken(root, tmp_path):
    """Ctrl-C pressed twice at once: one line, no traceback, no temporary file, and the
    checkpoint (if the second press came during the save) loads."""
    run = tmp_path / "run"
    proc = _start_training(run, _over(root, "train.max_steps=1000"))
    wait_for(lambda: any(r["event"] == "train" for r in _log(run)), proc, "a training step")
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, out + err
    assert len(err.strip().splitlines()) == 1, err
    assert _no_tmp_files(run)
    if (run / "checkpoint").exists():
        assert f"step {load_checkpoint(run)['step']}" in err
    else:
        assert "no checkpoint written; start again with: python -m t2s train" in err


def test_stop_signal_modes(tmp_path):
    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    with pytest.raises(TrainingInterrupted) as e:
        with StopSignals(tmp_path / "checkpoint") as stop:
            stop.mode = "step"
            signal.raise_signal(signal.SIGINT)  # recorded: the step in progress finishes
            assert stop.requested(Dist()) and stop.signum == signal.SIGINT
            signal.raise_signal(signal.SIGTERM)  # torchrun's follow-up: recorded only
            with stop.protected():  # a save: further Ctrl-C never cuts it short
                signal.raise_signal(signal.SIGINT)
                signal.raise_signal(signal.SIGINT)
                stop.step = stop.saved_step = 3
            signal.raise_signal(signal.SIGINT)  # another Ctrl-C outside a save: at once
            pytest.fail("a second Ctrl-C did not stop")
    assert (e.value.signum, e.value.step, e.value.saved_step) == (signal.SIGINT, 3, 3)
    assert str(e.value) == f"interrupted by SIGINT: step 3 saved to {tmp_path / 'checkpoint'}"
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    # in the set-up (and in evaluations) a signal stops at once
    with pytest.raises(TrainingInterrupted, match="SIGTERM at step 0: no checkpoint written"):
        with StopSignals(tmp_path / "checkpoint"):
            signal.raise_signal(signal.SIGTERM)
            pytest.fail("SIGTERM did not stop the set-up")


def test_signal_during_an_evaluation_stops_it_and_saves_the_step(root, tmp_path):
    def evaluate(model, cfg, max_frames):
        signal.raise_signal(signal.SIGINT)
        time.sleep(60)  # cut short by the signal
        return {"never": 1.0}

    cfg = load_config("tiny", _over(root, "train.max_steps=50", "train.eval_every=2"))
    t0 = time.perf_counter()
    with pytest.raises(TrainingInterrupted) as e:
        train(cfg, tmp_path / "run", progress=False, evaluate_fn=evaluate)
    assert time.perf_counter() - t0 < 50
    assert (e.value.step, e.value.saved_step) == (2, 2)
    assert load_checkpoint(tmp_path / "run")["step"] == 2
    assert not [r for r in _log(tmp_path / "run") if r["event"] == "eval"]
