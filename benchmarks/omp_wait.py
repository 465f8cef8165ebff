"""Seconds per training step under each OpenMP wait policy, on this machine as it is now.

    python benchmarks/omp_wait.py ROOT [--steps 6] [--threads 2] [--sensors C+L+R5]

Trains the lite preset for a few steps in a fresh process per policy (``OMP_WAIT_POLICY`` is
read when torch loads OpenMP, so each policy needs its own process) and prints the mean
``step_s`` of the steps after the first two. Run it once on a quiet machine and once beside
other work: the spinning wait (ACTIVE) costs little alone and a lot on shared cores
(t2s/__init__.py sets PASSIVE unless the environment says otherwise).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def step_seconds(root: str, policy: str, steps: int, threads: int, sensors: str) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        env = {**os.environ, "OMP_WAIT_POLICY": policy, "PYTHONPATH": str(REPO)}
        cmd = [sys.executable, "-m", "t2s", "train", "--config", "lite", "--out", str(out),
               f"data.root={root}", f"model.sensors={sensors}", f"train.max_steps={steps}",
               "train.time_budget_s=0", "train.eval_at_end=false", "train.eval_every=0",
               f"train.num_threads={threads}", "train.log_every=1", "data.cache_dir=",
               "--no-progress"]
        subprocess.run(cmd, check=True, env=env, capture_output=True)
        rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines() if x.strip()]
        s = [r["step_s"] for r in rows if r.get("event") == "train" and r["step"] > 2]
        return sum(s) / len(s)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root")
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--sensors", default="C+L+R5")
    a = p.parse_args(argv)
    load = os.getloadavg()[0]
    for policy in ("ACTIVE", "PASSIVE"):
        s = step_seconds(a.root, policy, a.steps, a.threads, a.sensors)
        print(f"OMP_WAIT_POLICY={policy}: {s:.2f} s a step ({a.threads} threads, load "
              f"{load:.1f} on {os.cpu_count()} cores)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
