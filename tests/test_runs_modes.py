"""Under umask 022 everything a run and an evaluation write is readable by others: files
0644 and folders 0755 (not tempfile's private 0600 / 0700)."""
from __future__ import annotations

import os
import stat

from engine_root import make_tiny_root
from t2s.cli import main as cli_main
from t2s.config import load_config
from t2s.engine.infer import evaluate_checkpoint
from t2s.engine.train import train


def test_run_and_evaluation_outputs_follow_the_umask(tmp_path):
    root = make_tiny_root(tmp_path / "root", n_train=4, n_val=2)
    saved = os.umask(0o022)
    try:
        run = tmp_path / "run"
        over = [f"data.root={root}", "train.ckpt_every=1", "train.eval_max_frames=2",
                f"data.cache_dir={tmp_path / 'c'}"]
        train(load_config("tiny", [*over, "train.max_steps=2"]), run, progress=False)
        # a resume with a longer budget rewrites config.yaml and the log, records the change
        train(load_config("tiny", [*over, "train.max_steps=3"]), run, resume=True,
              progress=False)
        evaluate_checkpoint(run, split="val", drop_each=True, max_frames=2, progress=False)
        # the CLI's evaluate stages its --out in a temporary folder renamed into place
        assert cli_main(["evaluate", str(run / "checkpoint"), "--out", str(run / "cli_eval"),
                         "--max-frames", "2"]) in (0, None)
    finally:
        os.umask(saved)
    seen = {"checkpoint", "config.yaml", "log.jsonl", "config_changes.jsonl", "report.json",
            "report.md"}
    names = set()
    for base in (run, tmp_path / "c"):
        for dirpath, dirs, files in os.walk(base):
            assert stat.S_IMODE(os.stat(dirpath).st_mode) == 0o755, dirpath
            for f in files:
                names.add(f)
                mode = stat.S_IMODE(os.stat(os.path.join(dirpath, f)).st_mode)
                assert mode == 0o644, (os.path.join(dirpath, f), oct(mode))
    assert seen <= names and any(n.endswith(".npz") for n in names)
    assert (run / "cli_eval" / "report.json").exists()
