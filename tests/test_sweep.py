"""The papermill sweep runner: grid expansion, run folders, failures, resume, parallel jobs."""
from __future__ import annotations

import csv
import json

import pytest
import yaml

from nb_toy import write_toy_notebook
from t2s import sweep
from t2s.notebook_params import repo_root


def _grid(tmp_path, doc):
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_expand_product_plus_explicit_runs_named_by_varying_keys():
    g = sweep.Grid(base={"scale": 2.0, "x": 0}, grid={"x": [1, 2], "fail": [False]},
                   runs=[{"x": 3, "fail": True}, {"x": 1}])
    runs = g.expand()
    assert [r.params for r in runs] == [
        {"scale": 2.0, "x": 1, "fail": False}, {"scale": 2.0, "x": 2, "fail": False},
        {"scale": 2.0, "x": 3, "fail": True}, {"scale": 2.0, "x": 1}]
    assert [r.name for r in runs] == ["x=1,fail=False", "x=2,fail=False", "x=3,fail=True",
                                      "x=1"]
    # with the notebook's defaults filled in, {x: 1} is the same run as {x: 1, fail: False}
    runs = g.expand(defaults={"x": 0, "scale": 1.0, "fail": False})
    assert [r.name for r in runs] == ["x=1,fail=False", "x=2,fail=False", "x=3,fail=True"]
    assert [r.name for r in sweep.Grid(base={"x": 1}).expand()] == ["single"]
    dup = sweep.Grid(grid={"x": [1, 1]}).expand()
    assert len(dup) == 1


def test_grid_file_errors_are_clear(tmp_path):
    with pytest.raises(ValueError, match="unknown key"):
        sweep.load_grid(_grid(tmp_path, {"grdi": {"x": [1]}}))
    with pytest.raises(ValueError, match="non-empty list"):
        sweep.load_grid(_grid(tmp_path, {"grid": {"x": 1}}))
    nb = tmp_path / "toy.ipynb"
    write_toy_notebook(nb)
    with pytest.raises(ValueError, match=r"\['y'\] not declared"):
        sweep.check_runs(sweep.Grid(grid={"y": [1]}).expand(), nb)
    with pytest.raises(TypeError, match="'x' must be int"):
        sweep.check_runs(sweep.Grid(grid={"x": ["one"]}).expand(), nb)


def test_sweep_two_runs_and_a_failure_then_resume(tmp_path):
    nb = tmp_path / "toy.ipynb"
    write_toy_notebook(nb)
    grid = _grid(tmp_path, {"table": "toy", "base": {"scale": 3.0},
                            "grid": {"x": [1, 2]}, "runs": [{"x": 5, "fail": True}]})
    # the product runs lack 'fail', the explicit one sets it: only its name mentions it
    out = tmp_path / "runs"
    lines = []
    res = sweep.run_sweep(nb, grid, out, log=lines.append)
    by = {r["run"]: r for r in res["rows"]}
    assert by["x=1,fail=False"]["status"] == "ok" and by["x=1,fail=False"]["y"] == 3.0
    assert by["x=2,fail=False"]["y"] == 6.0 and by["x=2,fail=False"]["nested.x"] == 2
    bad = by["x=5,fail=True"]
    assert bad["status"] == "failed" and "RuntimeError: asked to fail" in bad["error"]
    st = json.loads((out / "x=5,fail=True" / "status.json").read_text())
    assert st["error"]["ename"] == "RuntimeError" and "asked to fail" in st["error"]["traceback"]
    out_nb = json.loads((out / "x=2,fail=False" / "output.ipynb").read_text())
    assert out_nb["metadata"]["papermill"]["parameters"]["x"] == 2
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [r["status"] for r in rows] == ["ok", "ok", "failed"] and rows[1]["y"] == "6"
    assert "| x=2,fail=False | ok |" in (out / "results.md").read_text()
    assert json.loads((out / "results.json").read_text())["table"] == "toy"
    # resume: finished runs are skipped (output untouched), the failed one is run again
    mtime = (out / "x=1,fail=False" / "output.ipynb").stat().st_mtime_ns
    lines.clear()
    sweep.run_sweep(nb, grid, out, log=lines.append)
    assert (out / "x=1,fail=False" / "output.ipynb").stat().st_mtime_ns == mtime
    assert any("skip x=1,fail=False" in ln for ln in lines)
    assert any("1 to run" in ln for ln in lines)


def test_parallel_jobs_use_separate_kernels(tmp_path):
    nb = tmp_path / "toy.ipynb"
    write_toy_notebook(nb)
    grid = _grid(tmp_path, {"grid": {"x": [7, 8, 9]}})
    res = sweep.run_sweep(nb, grid, tmp_path / "runs", jobs=3, log=lambda s: None)
    assert sorted(r["y"] for r in res["rows"]) == [14.0, 16.0, 18.0]
    assert all(r["status"] == "ok" for r in res["rows"])


def test_shipped_grids_match_their_notebooks():
    """Every grid under sweeps/ names only parameters its notebook declares."""
    root = repo_root()
    grids = sorted((root / "sweeps").glob("*/*.yaml"))
    for g in grids:
        grid = sweep.load_grid(g)
        nb = root / "notebooks" / "02_train.ipynb"
        if nb.exists():
            sweep.check_runs(grid.expand(), nb)
        assert grid.table, f"{g}: says which paper table it regenerates"


def test_sweep_command_line(tmp_path):
    """``python -m t2s sweep``: exit 1 naming the failed run; --collect-only rebuilds tables."""
    import subprocess
    import sys
    nb = tmp_path / "toy.ipynb"
    write_toy_notebook(nb)
    grid = _grid(tmp_path, {"grid": {"fail": [False, True]}})
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "t2s", "sweep", str(nb), "--grid", str(grid), "--out", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=repo_root(), timeout=300)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "1 run(s) not ok: fail=True" in p.stdout
    (out / "results.csv").unlink()
    p = subprocess.run(cmd + ["--collect-only"], capture_output=True, text=True,
                       cwd=repo_root(), timeout=120)
    assert p.returncode == 1 and (out / "results.csv").exists()
