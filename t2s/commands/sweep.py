"""``python -m t2s sweep NOTEBOOK --grid GRID.yaml --out RUNS [--jobs N]``."""
from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("notebook", help="notebook to run once per parameter set (must declare out_dir)")
    p.add_argument("--grid", required=True, help="grid YAML: base / grid (product) / runs")
    p.add_argument("--out", required=True, help="sweep folder: one sub-folder per run + results")
    p.add_argument("--jobs", type=int, default=1, help="parallel runs, each with its own kernel")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds allowed per notebook cell (default: no limit)")
    p.add_argument("--kernel", default=None, help="kernel name (default: the notebook's)")
    p.add_argument("--collect-only", action="store_true",
                   help="only rebuild results.csv / results.md from the run folders")


def run(args) -> int:
    from t2s import sweep

    if args.collect_only:
        res = sweep.collect(args.out)
    else:
        res = sweep.run_sweep(args.notebook, args.grid, args.out, jobs=args.jobs,
                              kernel_name=args.kernel, timeout=args.timeout)
    failed = [r["run"] for r in res["rows"] if r["status"] != "ok"]
    if failed:
        print(f"[sweep] {len(failed)} run(s) not ok: {', '.join(failed)} "
              f"(errors in each run's status.json)")
        return 1
    return 0
