"""Ctrl-C and SIGTERM in ``t2s sweep``: interrupted runs are marked and rerun on resume, as
are runs left ``running`` by a process that is gone; runs whose process lives are left to it."""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import nbformat
import pytest
import yaml

from subproc import ENV, REPO, local_command, wait_for
from t2s import sweep


GATE_PARAMS = '''x: int = 1  # the input
gate: str = ""  # while this file exists the notebook waits
out_dir: str = ""  # run folder
'''
GATE_BODY = '''import time
from pathlib import Path
from t2s import notebook_params as nbp
P = nbp.load(globals(), "gate")
(Path(P.out_dir) / "started").write_text("")
while P.gate and Path(P.gate).exists():
    time.sleep(0.05)
nbp.write_metrics(P, {"y": P.x})
'''


def _gate_sweep(tmp_path, xs=(1, 2)):
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    cell = nbformat.v4.new_code_cell(GATE_PARAMS)
    cell.metadata["tags"] = ["parameters"]
    nb.cells = [cell, nbformat.v4.new_code_cell(GATE_BODY)]
    path = tmp_path / "gate.ipynb"
    nbformat.write(nb, str(path))
    gate = tmp_path / "gate"
    gate.write_text("")
    grid = tmp_path / "grid.yaml"
    grid.write_text(yaml.safe_dump({"base": {"gate": str(gate)}, "grid": {"x": list(xs)}}))
    return path, grid, gate


def _status(out, name):
    return json.loads((out / name / "status.json").read_text())


def _start_sweep(nb, grid, out, *extra):
    cmd = [sys.executable, "-m", "t2s", "sweep", str(nb), "--grid", str(grid), "--out", str(out),
           *extra]
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_sweep_sigint_marks_the_run_interrupted_and_resume_reruns_it(tmp_path):
    nb, grid, gate = _gate_sweep(tmp_path)
    out = tmp_path / "runs"
    proc = _start_sweep(nb, grid, out, "--jobs", "1")   # one run at a time (default: one per core)
    wait_for(lambda: (out / "x=1" / "started").exists(), proc, "the first run")
    proc.send_signal(signal.SIGINT)
    stdout, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, stdout + err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    m = re.fullmatch(r"interrupted by SIGINT: run\(s\) x=1 marked interrupted; "
                     r"resume with: (.+)", err.strip())
    assert m, err
    assert _status(out, "x=1")["status"] == "interrupted"
    assert not (out / "x=2" / "status.json").exists()
    assert "| x=1 | interrupted |" in (out / "results.md").read_text()
    gate.unlink()
    again = subprocess.run(local_command(m.group(1)), cwd=REPO, env=ENV, capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "[sweep] rerun x=1 (interrupted)" in again.stdout
    assert [_status(out, n)["status"] for n in ("x=1", "x=2")] == ["ok", "ok"]


def test_parallel_sweep_sigterm_stops_every_worker(tmp_path):
    nb, grid, gate = _gate_sweep(tmp_path)
    out = tmp_path / "runs"
    proc = _start_sweep(nb, grid, out, "--jobs", "2")
    wait_for(lambda: all((out / n / "started").exists() for n in ("x=1", "x=2")), proc,
             "both runs")
    workers = [_status(out, n)["process"]["pid"] for n in ("x=1", "x=2")]
    t0 = time.time()
    proc.send_signal(signal.SIGTERM)  # to the sweep process alone: it stops its workers
    try:
        stdout, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:  # leave no sweep behind if it hangs
            proc.kill()
            for pid in workers:
                os.kill(pid, signal.SIGKILL)
    assert proc.returncode == 143, stdout + err
    # within the workers' grace period (on a loaded machine a kernel can take most of it to
    # stop), not a pool's shutdown waiting for the gated runs, which would never end
    assert time.time() - t0 < sweep.STOP_GRACE_S + 30
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("interrupted by SIGTERM: run(s) x=1, x=2 marked interrupted; "
                          "resume with: python -m t2s sweep"), err
    assert err.strip().endswith("--jobs 2")
    assert [_status(out, n)["status"] for n in ("x=1", "x=2")] == ["interrupted"] * 2
    for pid in workers:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_resume_reruns_runs_whose_process_is_gone_and_leaves_live_ones(tmp_path):
    nb, grid, gate = _gate_sweep(tmp_path)
    gate.unlink()
    out = tmp_path / "runs"
    dead = subprocess.Popen(["true"])
    dead.wait()
    alive = subprocess.Popen(["sleep", "120"])
    try:
        host = socket.gethostname()
        for name, pid in (("x=1", dead.pid), ("x=2", alive.pid)):
            (out / name).mkdir(parents=True)
            (out / name / "status.json").write_text(json.dumps({
                "status": "running", "params": {"gate": str(gate), "x": int(name[-1])},
                "process": {"pid": pid, "host": host, "pid_start": sweep._process_start(pid)}}))
        # a killed sweep's run reads as interrupted, a live one as running
        assert [r["status"] for r in sweep.collect(out, [sweep.Run("x=1", {}),
                                                         sweep.Run("x=2", {})])["rows"]] == \
            ["interrupted", "running"]
        lines = []
        res = sweep.run_sweep(nb, grid, out, log=lines.append)
        assert f"[sweep] rerun x=1 (left 'running' by process {dead.pid}, which is gone)" in lines
        assert f"[sweep] skip x=2 (running in process {alive.pid} on {host})" in lines
        assert any("1 running elsewhere, 1 to run" in ln for ln in lines)
        assert {r["run"]: r["status"] for r in res["rows"]} == {"x=1": "ok", "x=2": "running"}
    finally:
        alive.kill()
        alive.wait()
    assert {r["run"]: r["status"] for r in sweep.collect(out)["rows"]}["x=2"] == "interrupted"
