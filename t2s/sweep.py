"""Run a notebook once per parameter set through papermill, and collect the results.

A grid file (YAML)::

    table: table4            # optional: which paper table notebooks/03_ablations renders
    base:                    # parameters shared by every run
      preset: tiny
      epochs: 1
    grid:                    # product of lists (one run per combination)
      sampler: [mafs, lrps]
      fusion: [sum, spma]
    runs:                    # optional explicit runs, each merged over ``base``
      - {sampler: detr3d, fusion: spma}

Each run gets a folder named by the parameters that vary across the sweep
(``sampler=lrps,fusion=spma``) holding ``output.ipynb`` (the executed notebook),
``metrics.json`` (written by the notebook itself, see :mod:`t2s.notebook_params`) and
``status.json`` (ok / failed with the notebook's error). Finished runs are skipped when the
sweep is started again; a failed run is recorded and the others go on. ``results.csv``,
``results.md`` and ``results.json`` in the sweep folder collect every run.

Parallel runs (``jobs > 1``) each get their own process and kernel. Kernel start-up is
serialised with a file lock held until the new kernel has bound its ports, so two kernels
never pick the same ZMQ port; a kernel that still fails to start is retried.
"""
from __future__ import annotations

import contextlib
import csv
import datetime as _dt
import fcntl
import io
import itertools
import json
import multiprocessing
import os
import random
import socket
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from t2s.io import atomic_write_json, atomic_write_text, flatten_dict
from t2s.notebook_params import (METRICS_FILE, check_type, declared_parameters, slug)

STATUS_FILE = "status.json"
OUTPUT_NOTEBOOK = "output.ipynb"
LOCK_ENV = "T2S_SWEEP_KERNEL_LOCK"
START_ATTEMPTS = 3


# --------------------------------------------------------------------------------------
# Grid files
# --------------------------------------------------------------------------------------
@dataclass
class Run:
    name: str
    params: dict


@dataclass
class Grid:
    base: dict = field(default_factory=dict)
    grid: dict = field(default_factory=dict)
    runs: list = field(default_factory=list)
    table: str | None = None
    source: str = "<grid>"

    def expand(self, defaults: dict | None = None) -> list[Run]:
        """All parameter sets: product of ``grid`` lists, then explicit ``runs``; each merged
        over ``base`` (and over ``defaults``, the notebook's declared defaults, when given, so
        that a run spelling out a default equals one leaving it out); duplicates dropped;
        each named by the keys that vary across the sweep."""
        sets = []
        keys = list(self.grid)
        for combo in itertools.product(*(self.grid[k] for k in keys)) if keys else ():
            sets.append({**self.base, **dict(zip(keys, combo))})
        for r in self.runs:
            sets.append({**self.base, **r})
        if not sets:
            sets.append(dict(self.base))
        if defaults:
            sets = [{**s, **{k: v for k, v in defaults.items() if k not in s}} for s in sets]
        unique = []
        for s in sets:
            if s not in unique:
                unique.append(s)
        varying = []
        for s in unique:
            for k in s:
                if k not in varying and any(u.get(k, _MISSING) != s[k] for u in unique):
                    varying.append(k)
        runs = [Run(slug({k: s[k] for k in varying if k in s}) if varying else "single", s)
                for s in unique]
        names = [r.name for r in runs]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"{self.source}: runs {dup} get the same folder name")
        return runs


_MISSING = object()


def load_grid(path) -> Grid:
    """Read and check a grid YAML (clear errors naming the file and the key)."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except FileNotFoundError:
        raise FileNotFoundError(f"grid file not found: {path}") from None
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a mapping with base/grid/runs")
    extra = set(doc) - {"base", "grid", "runs", "table", "description"}
    if extra:
        raise ValueError(f"{path}: unknown key(s) {sorted(extra)}; allowed: base, grid, runs, "
                         f"table, description")
    base, grid, runs = doc.get("base") or {}, doc.get("grid") or {}, doc.get("runs") or []
    if not isinstance(base, dict):
        raise ValueError(f"{path}: 'base' must be a mapping of parameter -> value")
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise ValueError(f"{path}: 'grid' must map each parameter to a non-empty list")
    if not isinstance(runs, list) or not all(isinstance(r, dict) for r in runs):
        raise ValueError(f"{path}: 'runs' must be a list of mappings")
    return Grid(base=base, grid=grid, runs=runs, table=doc.get("table"), source=str(path))


def check_runs(runs: list[Run], notebook) -> None:
    """Every name must be a declared parameter of the notebook, with a value of its type,
    and the notebook must declare ``out_dir`` (the sweep points it at the run folder)."""
    declared = declared_parameters(notebook)
    if "out_dir" not in declared:
        raise ValueError(f"{notebook}: a sweep needs an 'out_dir: str' parameter")
    for r in runs:
        unknown = sorted(set(r.params) - set(declared))
        if unknown:
            raise ValueError(f"run {r.name}: {unknown} not declared in {notebook}; declared: "
                             f"{', '.join(declared)}")
        for k, v in r.params.items():
            try:
                check_type(k, declared[k]["annotation"], v)
            except TypeError as e:
                raise TypeError(f"run {r.name}: {e}") from None


# --------------------------------------------------------------------------------------
# One run
# --------------------------------------------------------------------------------------
def is_finished(run_dir: Path) -> bool:
    status = _read_json(run_dir / STATUS_FILE)
    return bool(status) and status.get("status") == "ok" and (run_dir / METRICS_FILE).exists()


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _ports_bound(km, timeout: float = 30.0) -> None:
    """Wait until the kernel listens on all its ports (so the lock can be released)."""
    ports = [km.shell_port, km.iopub_port, km.stdin_port, km.hb_port, km.control_port]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not km.has_kernel:
            return
        try:
            for p in ports:
                with socket.create_connection((km.ip or "127.0.0.1", p), timeout=0.5):
                    pass
            return
        except OSError:
            time.sleep(0.05)


def _locked_kernel_manager():
    """An AsyncKernelManager whose start-up holds the sweep's file lock (built lazily so
    importing this module does not import jupyter_client)."""
    from jupyter_client.manager import AsyncKernelManager

    class LockedKernelManager(AsyncKernelManager):
        async def start_kernel(self, **kw):  # noqa: D401 - same contract as the parent
            lock_path = os.environ.get(LOCK_ENV)
            if not lock_path:
                return await AsyncKernelManager.start_kernel(self, **kw)
            with open(lock_path, "a+") as fh:
                fcntl.flock(fh, fcntl.LOCK_EX)
                try:
                    await AsyncKernelManager.start_kernel(self, **kw)
                    _ports_bound(self)
                finally:
                    fcntl.flock(fh, fcntl.LOCK_UN)

    return LockedKernelManager


def execute_run(notebook: str, run_dir: str, params: dict, kernel_name: str | None = None,
                timeout: float | None = None, lock_path: str | None = None) -> dict:
    """Execute one run (in this process); returns and writes its status record."""
    import papermill as pm
    from papermill.exceptions import PapermillExecutionError

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if lock_path:
        os.environ[LOCK_ENV] = lock_path
    (run_dir / METRICS_FILE).unlink(missing_ok=True)
    injected = {**params, "out_dir": str(run_dir.resolve())}
    status = {"status": "running", "params": params, "notebook": str(notebook),
              "started": _now(), "attempts": 0}
    atomic_write_json(run_dir / STATUS_FILE, status)
    t0 = time.monotonic()
    for attempt in range(1, START_ATTEMPTS + 1):
        status["attempts"] = attempt
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                pm.execute_notebook(
                    str(notebook), str(run_dir / OUTPUT_NOTEBOOK), parameters=injected,
                    kernel_name=kernel_name, progress_bar=False, log_output=False,
                    cwd=str(Path(notebook).resolve().parent), execution_timeout=timeout,
                    kernel_manager_class=_locked_kernel_manager())
            if not (run_dir / METRICS_FILE).exists():
                status.update(status="failed", error={
                    "ename": "MissingMetrics",
                    "evalue": f"the notebook finished without writing {METRICS_FILE}"})
            else:
                status.update(status="ok", error=None)
            break
        except PapermillExecutionError as e:
            status.update(status="failed", error={
                "ename": e.ename, "evalue": e.evalue, "cell_index": e.cell_index,
                "traceback": _strip_ansi("\n".join(e.traceback))[-4000:]})
            break
        except Exception as e:  # kernel start-up problems (port clash, dead kernel): retry
            status.update(status="failed", error={
                "ename": type(e).__name__, "evalue": str(e),
                "traceback": traceback.format_exc()[-4000:]})
            if attempt < START_ATTEMPTS:
                time.sleep(0.5 + random.random())
    status["duration_s"] = round(time.monotonic() - t0, 2)
    status["finished"] = _now()
    atomic_write_json(run_dir / STATUS_FILE, status)
    return status


def _strip_ansi(text: str) -> str:
    import re
    return re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", text)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# --------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------
def run_sweep(notebook, grid, out, jobs: int = 1, kernel_name: str | None = None,
              timeout: float | None = None, log=print) -> dict:
    """Run every parameter set of ``grid`` (a path or :class:`Grid`) into folder ``out``.

    Returns the collected results (see :func:`collect`). ``log`` gets one line per run.
    """
    notebook = Path(notebook)
    grid = grid if isinstance(grid, Grid) else load_grid(grid)
    declared = declared_parameters(notebook)
    runs = grid.expand({k: d["default"] for k, d in declared.items() if k != "out_dir"})
    check_runs(runs, notebook)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "sweep.json", {
        "notebook": str(notebook), "grid": grid.source, "table": grid.table,
        "base": grid.base, "axes": grid.grid, "runs": [r.__dict__ for r in runs]})
    todo = []
    for r in runs:
        if is_finished(out / r.name):
            log(f"[sweep] skip {r.name} (finished)")
        else:
            todo.append(r)
    log(f"[sweep] {len(runs)} runs, {len(runs) - len(todo)} finished, {len(todo)} to run, "
        f"jobs={jobs}")
    lock = str((out / ".kernel-start.lock").resolve())
    done = 0

    def report(r, st):
        nonlocal done
        done += 1
        msg = st["status"]
        if st.get("error"):
            msg += f": {st['error']['ename']}: {str(st['error']['evalue'])[:200]}"
        log(f"[sweep] {done}/{len(todo)} {r.name} {msg} ({st.get('duration_s', 0):.1f} s)")

    if jobs <= 1 or len(todo) <= 1:
        for r in todo:
            report(r, execute_run(str(notebook), str(out / r.name), r.params, kernel_name,
                                  timeout, lock))
    else:
        ctx = multiprocessing.get_context("spawn")
        threads = os.environ.get("OMP_NUM_THREADS") or str(max(1, (os.cpu_count() or 1) // jobs))
        os.environ.setdefault("OMP_NUM_THREADS", threads)
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futs = {pool.submit(execute_run, str(notebook), str(out / r.name), r.params,
                                kernel_name, timeout, lock): r for r in todo}
            for f in as_completed(futs):
                r = futs[f]
                try:
                    st = f.result()
                except Exception as e:  # the worker process itself died
                    st = {"status": "failed", "params": r.params,
                          "error": {"ename": type(e).__name__, "evalue": str(e)}}
                    atomic_write_json(out / r.name / STATUS_FILE, st)
                report(r, st)
    results = collect(out, runs)
    log(f"[sweep] results: {out / 'results.csv'} and {out / 'results.md'}")
    return results


def collect(out, runs: list[Run] | None = None) -> dict:
    """Gather every run folder of a sweep into ``results.{csv,md,json}``.

    Rows: ``run``, ``status``, the parameters, ``duration_s``, the flattened metrics
    (``metrics.json``'s ``metrics`` dict) and ``error``. Returns {"columns", "rows", "table"}.
    """
    out = Path(out)
    meta = _read_json(out / "sweep.json") or {}
    if runs is None:
        runs = [Run(r["name"], r["params"]) for r in meta.get("runs", [])]
        if not runs:
            runs = [Run(p.parent.name, (_read_json(p) or {}).get("params", {}))
                    for p in sorted(out.glob(f"*/{STATUS_FILE}"))]
    rows = []
    for r in runs:
        st = _read_json(out / r.name / STATUS_FILE) or {"status": "missing"}
        m = _read_json(out / r.name / METRICS_FILE) or {}
        row = {"run": r.name, "status": st.get("status", "missing"), **r.params,
               "duration_s": st.get("duration_s")}
        row.update(flatten_dict(m.get("metrics", {})))
        err = st.get("error")
        row["error"] = f"{err['ename']}: {err['evalue']}" if err else ""
        rows.append(row)
    columns = []
    for row in rows:
        for k in row:
            if k not in columns:
                columns.append(k)
    columns = [c for c in columns if c != "error"] + ["error"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: _cell(row.get(k)) for k in columns})
    atomic_write_text(out / "results.csv", buf.getvalue())
    atomic_write_text(out / "results.md", markdown_table(columns, rows))
    doc = {"table": meta.get("table"), "notebook": meta.get("notebook"), "columns": columns,
           "rows": rows}
    atomic_write_json(out / "results.json", doc)
    return doc


def _cell(v):
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return "" if v is None else v


def markdown_table(columns: list[str], rows: list[dict]) -> str:
    """A GitHub Markdown table; floats with 3 decimals, ``|`` escaped."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}"
        text = str(_cell(v))
        return text.replace("|", "\\|").replace("\n", " ")
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"
