"""Train a preset for a few steps on the real example frames, once per camera sensor set.

    python benchmarks/realframes.py ROOT OUT PRESET STEPS SENSORS... [--repeat N] [-- OVERRIDE...]

e.g. ``python benchmarks/realframes.py ../shared/vod_example /tmp/rf tiny 20 C C+R1 C+L C+L+R1
--repeat 2``. Each repeat trains the sets one after the other in a child process, so a native
crash (the oneDNN heap corruption of t2s.models.conv) is reported with its exit code and the
set it hit, and the next repeat still runs; one line per set, ``PRESET SENSORS: N steps in T s``
and one per repeat, ``repeat K: rc R``; the exit status is 1 when any repeat failed. tests/test_conv_safety.py runs it once per preset. A camera-only set gets
``model.query_init=learned`` (the heatmap needs a BEV modality).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time


def train_one(root: str, out: str, preset: str, steps: int, sensors: str, overrides) -> None:
    import torch

    from t2s.config import load_config
    from t2s.engine.train import train
    torch.set_num_threads(1)
    extra = [] if ("L" in sensors or "R" in sensors) else ["model.query_init=learned"]
    cfg = load_config(preset, [f"data.root={root}", f"model.sensors={sensors}",
                               "data.train_split=all", "data.val_split=all",
                               f"train.max_steps={steps}", "train.time_budget_s=0",
                               "train.eval_at_end=false", "train.eval_every=0",
                               "train.ckpt_every=0", "data.num_workers=0", "data.cache_dir=",
                               *extra, *overrides])
    train(cfg, out, progress=False)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    overrides = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root"), ap.add_argument("out"), ap.add_argument("preset")
    ap.add_argument("steps", type=int)
    ap.add_argument("sensors", nargs="+")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        for sensors in a.sensors:
            t0 = time.time()
            train_one(a.root, os.path.join(a.out, f"{a.preset}_{sensors}"), a.preset, a.steps,
                      sensors, overrides)
            print(f"{a.preset} {sensors}: {a.steps} steps in {time.time() - t0:.1f} s", flush=True)
        return 0
    failed = 0
    for rep in range(a.repeat):
        proc = subprocess.run([sys.executable, __file__, a.root, os.path.join(a.out, str(rep)),
                               a.preset, str(a.steps), *a.sensors, "--child", "--", *overrides],
                              capture_output=True, text=True)
        failed += proc.returncode != 0
        print(proc.stdout, end="")
        print(f"repeat {rep}: rc {proc.returncode}", flush=True)
        if proc.returncode:
            print(proc.stderr[-2000:], file=sys.stderr)
    return 1 if failed else 0

if __name__ == "__main__":
    sys.exit(main())
