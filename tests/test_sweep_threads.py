"""The sweep's concurrency: runs at once and torch threads per run."""
from __future__ import annotations

import json
import os

import nbformat
import yaml

from t2s import sweep
from t2s.cli import main

PARAMS = '''x: int = 1  # the input
threads: int = 1  # torch threads
out_dir: str = ""  # run folder
'''
BODY = '''import os
from t2s import notebook_params as nbp
P = nbp.load(globals(), "toy")
nbp.write_metrics(P, {"threads": P.threads, "omp": int(os.environ.get("OMP_NUM_THREADS", 0))})
'''


def _notebook(path):
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    cell = nbformat.v4.new_code_cell(PARAMS)
    cell.metadata["tags"] = ["parameters"]
    nb.cells = [cell, nbformat.v4.new_code_cell(BODY)]
    nbformat.write(nb, str(path))
    return path


def _metrics(out, name):
    return json.loads((out / name / "metrics.json").read_text())["metrics"]


def test_default_concurrency_is_one_thread_per_run_one_run_per_core():
    jobs, threads = sweep.default_concurrency()
    cores = len(os.sched_getaffinity(0))
    assert jobs == min(cores, 8) and threads == max(1, cores // jobs)
    assert jobs * threads <= cores


def test_threads_reach_every_run_unless_the_grid_sets_them(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "5")
    nb = _notebook(tmp_path / "toy.ipynb")
    grid = tmp_path / "grid.yaml"
    grid.write_text(yaml.safe_dump({"grid": {"x": [1, 2]}}))
    out = tmp_path / "a"
    res = sweep.run_sweep(nb, grid, out, threads=3, log=lambda s: None)
    assert [r["status"] for r in res["rows"]] == ["ok", "ok"]
    for name in ("x=1", "x=2"):
        assert _metrics(out, name) == {"threads": 3, "omp": 3}
    grid.write_text(yaml.safe_dump({"base": {"threads": 1}, "grid": {"x": [1]}}))
    out = tmp_path / "b"
    sweep.run_sweep(nb, grid, out, threads=2, log=lambda s: None)
    assert _metrics(out, "single") == {"threads": 1, "omp": 2}    # the grid's value wins
    assert os.environ["OMP_NUM_THREADS"] == "5"                   # restored afterwards


def test_threads_below_one_is_a_one_line_error(tmp_path, capsys):
    nb = _notebook(tmp_path / "toy.ipynb")
    grid = tmp_path / "grid.yaml"
    grid.write_text(yaml.safe_dump({"grid": {"x": [1]}}))
    assert main(["sweep", str(nb), "--grid", str(grid), "--out", str(tmp_path / "runs"),
                 "--threads", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: --threads must be >= 1, got 0"
