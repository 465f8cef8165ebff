"""Training engine: exact resume after SIGKILL, checkpoint errors, weights_only, DDP, CLI."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from engine_root import synth_root
from t2s.config import load_config
from t2s.engine.checkpoint import CheckpointError, load_checkpoint, load_model_state
from t2s.engine.train import train

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}


class Foreign:
    """A pickled object: weights_only loading refuses it."""


def no_eval(model, cfg, max_frames):
    return {}


@pytest.fixture(scope="session")
def root(tmp_path_factory):
    return synth_root(tmp_path_factory.getbasetemp())


def _args(root, *extra):
    return [f"data.root={root}", "train.deterministic=true", "train.eval_at_end=false", *extra]


def _cli(out, overrides, **kw):
    cmd = [sys.executable, "-m", "t2s", "train", "--config", "tiny", "--out", str(out),
           "--no-progress", *overrides]
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, **kw)


def _log(out):
    p = Path(out) / "log.jsonl"
    return [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()] if p.exists() else []


def test_sigkill_then_resume_gives_the_same_weights(root, tmp_path):
    # 14 steps over 2.8 epochs (5 batches of 2 per epoch), random flips, checkpoints every 2
    over = _args(root, "train.max_steps=14", "train.ckpt_every=2", "data.flip_prob=0.5")
    ref = train(load_config("tiny", over), tmp_path / "ref", progress=False,
                evaluate_fn=no_eval, keep_model=True)["model"]

    run = tmp_path / "killed"
    proc = _cli(run, over)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        # kill after the second checkpoint (step 4): mid-epoch 1, not at a boundary
        if any(r.get("event") == "checkpoint" and r["step"] >= 4 for r in _log(run)):
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    rc = proc.wait(timeout=60)
    assert rc == -signal.SIGKILL, f"run ended before it could be killed (rc {rc}): " \
        f"{proc.stdout.read().decode()[-2000:]}"
    killed_at = load_checkpoint(run / "checkpoint")["step"]
    assert 4 <= killed_at < 14

    resumed = subprocess.run([sys.executable, "-m", "t2s", "train", "--config", "tiny", "--out",
                              str(run), "--no-progress", "--resume", *over], cwd=REPO, env=ENV,
                             capture_output=True, text=True, timeout=240)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    state = load_checkpoint(run / "checkpoint")
    assert state["step"] == 14
    # bit-identical in our runs on CPU (deterministic flags, one thread); 1e-6 absolute is
    # the stated tolerance for float summation noise on other builds
    ref_sd = ref.state_dict()
    for k, v in state["model"].items():
        torch.testing.assert_close(v, ref_sd[k], rtol=0, atol=1e-6, msg=f"{k} differs after resume")
    # the log holds each step once, continued after a 'resume' record
    steps = [r["step"] for r in _log(run) if r["event"] == "train"]
    assert steps == sorted(set(steps)) and steps[-1] == 14
    assert any(r["event"] == "resume" and r["step"] == killed_at for r in _log(run))


def test_checkpoint_contents_load_with_weights_only(root, tmp_path):
    cfg = load_config("tiny", _args(root, "train.max_steps=2"))
    train(cfg, tmp_path / "run", progress=False, evaluate_fn=no_eval)
    raw = torch.load(tmp_path / "run" / "checkpoint", weights_only=True)
    assert raw["step"] == 2 and raw["config"] == cfg.to_dict()
    assert {"model", "optimizer", "scheduler", "rng", "sampler", "epoch"} <= set(raw)
    assert isinstance(raw["rng"]["torch"], torch.Tensor)
    # no temporary files are left behind by the atomic writes
    assert not [p for p in (tmp_path / "run").iterdir() if p.name.endswith(".tmp")]
    # a second run into the same folder without --resume is refused
    with pytest.raises(FileExistsError, match="--resume"):
        train(cfg, tmp_path / "run", progress=False, evaluate_fn=no_eval)


def test_corrupt_and_foreign_checkpoints_give_clear_errors(root, tmp_path):
    cfg = load_config("tiny", _args(root, "train.max_steps=1"))
    train(cfg, tmp_path / "run", progress=False, evaluate_fn=no_eval)
    good = (tmp_path / "run" / "checkpoint").read_bytes()
    bad = tmp_path / "truncated"
    bad.write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match=r"truncated.*corrupt or truncated"):
        load_checkpoint(bad)
    empty = tmp_path / "empty"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty"):
        load_checkpoint(empty)
    torch.save({"format": "t2s-checkpoint", "x": Foreign()}, tmp_path / "foreign")
    with pytest.raises(CheckpointError, match="foreign.*other than tensors"):
        load_checkpoint(tmp_path / "foreign")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other")
    with pytest.raises(CheckpointError, match="not a t2s checkpoint"):
        load_checkpoint(tmp_path / "other")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nothing")


def test_mismatched_checkpoint_is_refused(root, tmp_path):
    cfg = load_config("tiny", _args(root, "train.max_steps=1"))
    train(cfg, tmp_path / "run", progress=False, evaluate_fn=no_eval)
    other = load_config("tiny", _args(root, "train.max_steps=2", "model.dim=16", "train.lr=0.01"))
    with pytest.raises(CheckpointError) as e:
        train(other, tmp_path / "run", resume=True, progress=False, evaluate_fn=no_eval)
    msg = str(e.value)
    assert "checkpoint" in msg and "another config" in msg
    assert "model.dim: checkpoint 32 vs now 16" in msg and "train.lr" in msg
    # loading the weights into a model of another shape names the mismatching tensors
    from t2s.models.tsformer import build_model
    state = load_checkpoint(tmp_path / "run")
    with pytest.raises(CheckpointError, match="shape mismatch"):
        load_model_state(build_model(other.model), state)
    # a longer run with the same config may resume (max_steps may differ)
    longer = load_config("tiny", _args(root, "train.max_steps=2"))
    assert train(longer, tmp_path / "run", resume=True, progress=False,
                 evaluate_fn=no_eval)["step"] == 2


@pytest.mark.slow
def test_ddp_two_processes_match_one_process(root, tmp_path):
    """torchrun 2 x batch 1 (gloo) vs 1 process x batch 2: identical ranks, same losses.

    Tolerance: relative 1e-5 on the loss of every step. The engine normalises the loss by
    the global number of referred boxes (all-reduced), so with every loss term normalised
    that way, BatchNorm frozen (``train.norm_eval``) and no dropout (tiny preset) the two
    computations differ only in float32 summation order (per-process sums averaged by
    all-reduce vs one sum): about 1e-7 relative measured. Excluded here, because they would
    legitimately differ: BatchNorm batch statistics in training mode (per process), and the
    two loss terms that are per-process *means* by design -- the auxiliary class
    cross-entropy (mean over matched queries) and the heatmap focal loss (normalised by the
    local peak count); with them on, the step-1 loss differed by 0.1 % (32.617 vs 32.579).
    """
    over = _args(root, "train.max_steps=3", "train.norm_eval=true",
                 "train.loss={w_class: 0.0}", "train.heatmap_weight=0")
    worker = str(REPO / "tests" / "ddp_worker.py")
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                "--master_port", str(29500 + os.getpid() % 1000)]
    ddp = subprocess.run(torchrun + [worker, str(tmp_path / "ddp"), *over, "train.batch_size=1"],
                         cwd=REPO, env=ENV, capture_output=True, text=True, timeout=240)
    assert ddp.returncode == 0, ddp.stdout[-3000:] + ddp.stderr[-3000:]
    one = subprocess.run([sys.executable, worker, str(tmp_path / "one"), *over,
                          "train.batch_size=2"], cwd=REPO, env=ENV, capture_output=True,
                         text=True, timeout=240)
    assert one.returncode == 0, one.stdout[-3000:] + one.stderr[-3000:]
    w0 = torch.load(tmp_path / "ddp" / "weights_rank0.pt")
    w1 = torch.load(tmp_path / "ddp" / "weights_rank1.pt")
    for k in w0:
        assert torch.equal(w0[k], w1[k]), f"ranks differ in {k}"
    ld = [r for r in _log(tmp_path / "ddp") if r["event"] == "train"]
    l1 = [r for r in _log(tmp_path / "one") if r["event"] == "train"]
    assert [r["step"] for r in ld] == [r["step"] for r in l1] == [1, 2, 3]
    assert _log(tmp_path / "ddp")[0]["world"] == 2
    for a, b in zip(ld, l1):
        assert a["total"] == pytest.approx(b["total"], rel=1e-5)
        assert a["num_targets"] == pytest.approx(b["num_targets"] / 2)
    # only rank 0 wrote the log and the checkpoint
    assert load_checkpoint(tmp_path / "ddp")["step"] == 3
