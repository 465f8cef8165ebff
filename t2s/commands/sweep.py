"""``python -m t2s sweep NOTEBOOK --grid GRID.yaml --out RUNS [--jobs N] [--threads T]``.

Ctrl-C (SIGINT) or SIGTERM marks the runs in progress interrupted and exits with one line
naming the command that resumes the sweep (exit status 130 / 143). Bad grid files, notebooks
and parameters are one-line errors (exit 2, printed by :func:`t2s.cli.main`).
"""
from __future__ import annotations

import shlex
import sys

from t2s import sweep


def add_arguments(p) -> None:
    p.add_argument("notebook", help="notebook to run once per parameter set (must declare out_dir)")
    p.add_argument("--grid", required=True, help="grid YAML: base / grid (product) / runs")
    p.add_argument("--out", required=True, help="sweep folder: one sub-folder per run + results")
    p.add_argument("--jobs", type=int, default=None,
                   help="parallel runs, each with its own kernel (default: one per core, at "
                        "most 8; t2s.sweep.default_concurrency)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per run (default: the cores shared out over the runs, "
                        "1 with the default --jobs; a 'threads' value in the grid wins)")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds allowed per notebook cell (default: no limit)")
    p.add_argument("--kernel", default=None, help="kernel name (default: the notebook's)")
    p.add_argument("--collect-only", action="store_true",
                   help="only rebuild results.csv / results.md from the run folders")


def command_line(args) -> str:
    """This sweep as a shell line (started again, it resumes)."""
    words = ["python", "-m", "t2s", "sweep", args.notebook, "--grid", args.grid, "--out", args.out]
    if args.jobs is not None:
        words += ["--jobs", str(args.jobs)]
    if args.threads is not None:
        words += ["--threads", str(args.threads)]
    if args.timeout is not None:
        words += ["--timeout", f"{args.timeout:g}"]
    if args.kernel:
        words += ["--kernel", args.kernel]
    return shlex.join(words)


def run(args) -> int:
    if args.jobs is not None and args.jobs < 1:
        raise sweep.SweepError(f"--jobs must be >= 1, got {args.jobs}")
    if args.threads is not None and args.threads < 1:
        raise sweep.SweepError(f"--threads must be >= 1, got {args.threads}")
    jobs, threads = sweep.default_concurrency()
    if args.jobs is not None:
        jobs, threads = args.jobs, max(1, jobs * threads // args.jobs)
    threads = args.threads or threads
    if args.collect_only:
        res = sweep.collect(args.out)
    else:
        try:
            res = sweep.run_sweep(args.notebook, args.grid, args.out, jobs=jobs,
                                  kernel_name=args.kernel, timeout=args.timeout, threads=threads)
        except sweep.SweepInterrupted as e:
            which = (f"run(s) {', '.join(e.runs)} marked interrupted" if e.runs
                     else "no run was in progress")
            print(f"interrupted by {e.signame}: {which}; resume with: {command_line(args)}",
                  file=sys.stderr)
            return 128 + e.signum
    failed = [r["run"] for r in res["rows"] if r["status"] != "ok"]
    if failed:
        print(f"[sweep] {len(failed)} run(s) not ok: {', '.join(failed)} "
              f"(errors in each run's status.json)")
        return 1
    return 0
