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
``status.json`` (running / ok / failed with the notebook's error / interrupted). Finished runs
are skipped when the sweep is started again; a failed run is recorded and the others go on.
``results.csv``, ``results.md`` and ``results.json`` in the sweep folder collect every run.

Ctrl-C (SIGINT) or SIGTERM stops the sweep: the runs in progress are marked ``interrupted``
(their kernels shut down) and :class:`SweepInterrupted` is raised (the command prints one line
and exits 130 / 143). Started again, the sweep reruns interrupted and failed runs, and runs
left ``running`` by a process that is gone (killed); a run whose process still runs (another
sweep into the same folder) is left to it. Problems with the grid file, the notebook or a
parameter raise :class:`SweepError`, one line naming the file.

Parallel runs (``jobs > 1``) each get their own process and kernel. Kernel start-up is
serialised with a file lock held until the new kernel has bound its ports, so two kernels
never pick the same ZMQ port; a kernel that still fails to start is retried.

Threads: ``threads`` is each run's torch thread count (given to the notebook's ``threads``
parameter unless the grid sets that itself, and as ``OMP_NUM_THREADS``).  The command's
default is :func:`default_concurrency`: one thread per run and as many runs at once as there
are cores (at most 8), because small models use a second thread poorly -- on 2 cores two
``lite`` runs of one thread each make more steps in total than one run of two threads
(measured by ``benchmarks/train_speed.py --concurrency 1x2,2x1``, benchmarks/RESULTS.md).
"""
from __future__ import annotations

import contextlib
import csv
import datetime as _dt
import difflib
import fcntl
import gc
import io
import itertools
import json
import logging
import multiprocessing
import os
import random
import signal
import socket
import threading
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
KERNEL_LOG = "kernel.log"
LOCK_ENV = "T2S_SWEEP_KERNEL_LOCK"
START_ATTEMPTS = 3


class SweepError(ValueError):
    """A bad grid file, notebook or parameter; the one-line message names the file."""


class SweepTypeError(SweepError, TypeError):
    """A parameter value of the wrong type for the notebook's annotation."""


class SweepInterrupted(KeyboardInterrupt):
    """The sweep was stopped by ``signum`` (SIGINT / SIGTERM); ``runs``: the runs it marked
    interrupted."""

    def __init__(self, signum: int = signal.SIGINT, runs=()):
        self.signum, self.runs = int(signum), list(runs)
        super().__init__(f"interrupted by {self.signame}")

    @property
    def signame(self) -> str:
        return signal.Signals(self.signum).name

    def __reduce__(self):  # sent back from pool workers
        return type(self), (self.signum, self.runs)


class _Interrupts:
    """While active (main thread only; nestable), the first SIGINT / SIGTERM raises
    :class:`SweepInterrupted` and later ones are ignored until the outermost context ends,
    so that the statuses of the interrupted runs are written whole."""

    depth, fired, previous, quieted = 0, None, {}, None

    def __enter__(self):
        cls = type(self)
        if threading.current_thread() is not threading.main_thread():
            return self
        if cls.depth == 0:
            cls.fired = None
            cls.previous = {s: signal.signal(s, cls._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        cls.depth += 1
        return self

    def __exit__(self, *exc):
        cls = type(self)
        if threading.current_thread() is not threading.main_thread():
            return False
        cls.depth -= 1
        if cls.depth == 0:
            for s, handler in cls.previous.items():
                signal.signal(s, handler)
            cls.previous = {}
            if cls.quieted is not None:
                logging.getLogger("papermill").setLevel(cls.quieted)
                cls.quieted = None
        return False

    @classmethod
    def _handle(cls, signum, frame):
        if cls.fired is None:
            cls.fired = signum
            # papermill logs the kernel it shuts down as an error ("Kernel died ..."): the
            # interrupted run is reported once, by the sweep
            cls.quieted = logging.getLogger("papermill").level
            logging.getLogger("papermill").setLevel(logging.CRITICAL)
            raise SweepInterrupted(signum)


#: seconds a terminated worker has to stop its run (kernel included) before it is killed
STOP_GRACE_S = 60


def _ignore_sigint() -> None:
    """Pool workers leave Ctrl-C to the sweep process, which stops them with SIGTERM."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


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
            raise SweepError(f"{self.source}: runs {dup} get the same folder name")
        return runs


_MISSING = object()


def load_grid(path) -> Grid:
    """Read and check a grid YAML (clear errors naming the file and the key)."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except FileNotFoundError:
        raise SweepError(f"{path}: grid file not found (--grid)") from None
    except IsADirectoryError:
        raise SweepError(f"{path}: is a folder, not a grid file (--grid)") from None
    except UnicodeDecodeError:
        raise SweepError(f"{path}: not a text (YAML) file (--grid)") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        what = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise SweepError(f"{path}: not valid YAML ({where}{what})") from None
    if not isinstance(doc, dict):
        raise SweepError(f"{path}: expected a mapping with base/grid/runs")
    extra = set(doc) - {"base", "grid", "runs", "table", "description"}
    if extra:
        close = [c for k in sorted(extra) for c in difflib.get_close_matches(
            str(k), ["base", "grid", "runs", "table", "description"], n=1)]
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise SweepError(f"{path}: unknown key(s) {sorted(extra)}{hint}; allowed: base, grid, "
                         f"runs, table, description")
    base, grid, runs = doc.get("base") or {}, doc.get("grid") or {}, doc.get("runs") or []
    if not isinstance(base, dict):
        raise SweepError(f"{path}: 'base' must be a mapping of parameter -> value")
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise SweepError(f"{path}: 'grid' must map each parameter to a non-empty list")
    if not isinstance(runs, list) or not all(isinstance(r, dict) for r in runs):
        raise SweepError(f"{path}: 'runs' must be a list of mappings")
    return Grid(base=base, grid=grid, runs=runs, table=doc.get("table"), source=str(path))


def notebook_parameters(notebook):
    """The notebook's declared parameters; :class:`SweepError` for a missing or bad notebook
    (a missing one with the closest notebook beside it)."""
    notebook = Path(notebook)
    if not notebook.is_file():
        folder = notebook.parent if notebook.parent.is_dir() else Path("notebooks")
        names = sorted(str(p) for p in folder.glob("*.ipynb")) if folder.is_dir() else []
        close = difflib.get_close_matches(str(notebook), names, n=1, cutoff=0.5)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise SweepError(f"{notebook}: notebook not found (NOTEBOOK argument){hint}")
    try:
        return declared_parameters(notebook)
    except (OSError, ValueError) as e:
        raise SweepError(" ".join(str(e).split())) from None


def check_runs(runs: list[Run], notebook, source: str | None = None) -> None:
    """Every name must be a declared parameter of the notebook, with a value of its type,
    and the notebook must declare ``out_dir`` (the sweep points it at the run folder).
    ``source`` (the grid file) is named in the errors."""
    declared = notebook_parameters(notebook)
    where = f"{source}: " if source else ""
    if "out_dir" not in declared:
        raise SweepError(f"{notebook}: a sweep needs an 'out_dir: str' parameter")
    for r in runs:
        unknown = sorted(set(r.params) - set(declared))
        if unknown:
            close = difflib.get_close_matches(unknown[0], list(declared), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise SweepError(f"{where}run {r.name}: {unknown} not declared in {notebook}{hint}; "
                             f"declared: {', '.join(declared)}")
        for k, v in r.params.items():
            try:
                check_type(k, declared[k]["annotation"], v)
            except TypeError as e:
                raise SweepTypeError(f"{where}run {r.name}: {e}") from None


# --------------------------------------------------------------------------------------
# One run
# --------------------------------------------------------------------------------------
def is_finished(run_dir: Path) -> bool:
    status = _read_json(run_dir / STATUS_FILE)
    return bool(status) and status.get("status") == "ok" and (run_dir / METRICS_FILE).exists()


def _process_start(pid: int):
    """Start time of process ``pid`` (clock ticks since boot, Linux) or None."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _this_process() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(), "pid_start": _process_start(os.getpid())}


def process_alive(status: dict) -> bool:
    """Whether the process a ``running`` status names still runs (a process on another host
    cannot be checked and counts as running)."""
    proc = status.get("process") or {}
    pid = proc.get("pid")
    if not pid:
        return False
    if proc.get("host") != socket.gethostname():
        return True
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    started = proc.get("pid_start")
    return started is None or _process_start(int(pid)) in (None, started)


def run_status(run_dir: Path) -> dict:
    """``status.json`` of a run ({"status": "missing"} if none); a ``running`` run whose
    process is gone reads as ``interrupted`` (its process was killed)."""
    st = _read_json(Path(run_dir) / STATUS_FILE) or {"status": "missing"}
    if st.get("status") == "running" and not process_alive(st):
        pid = (st.get("process") or {}).get("pid")
        st = {**st, "status": "interrupted", "error": st.get("error") or {
            "ename": "ProcessGone",
            "evalue": f"left 'running' by process {pid}, which is gone (killed?)"}}
    return st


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


def _locked_kernel_manager(log_path: Path | None = None):
    """An AsyncKernelManager whose start-up holds the sweep's file lock (built lazily so
    importing this module does not import jupyter_client); the kernel's own output (its
    log) goes to ``log_path`` when given, not to the sweep's terminal."""
    from jupyter_client.manager import AsyncKernelManager

    class LockedKernelManager(AsyncKernelManager):
        async def start_kernel(self, **kw):  # noqa: D401 - same contract as the parent
            _KERNEL_MANAGERS.append(self)
            if log_path is not None and "stderr" not in kw:
                self.log_file = open(log_path, "ab")  # noqa: SIM115 - open as long as the kernel
                kw.update(stdout=self.log_file, stderr=self.log_file)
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
    """Execute one run (in this process); returns and writes its status record. SIGINT /
    SIGTERM mark it ``interrupted`` and raise :class:`SweepInterrupted`."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if lock_path:
        os.environ[LOCK_ENV] = lock_path
    (run_dir / METRICS_FILE).unlink(missing_ok=True)
    injected = {**params, "out_dir": str(run_dir.resolve())}
    status = {"status": "running", "params": params, "notebook": str(notebook),
              "started": _now(), "attempts": 0, "process": _this_process()}
    t0 = time.monotonic()
    with _Interrupts():
        atomic_write_json(run_dir / STATUS_FILE, status)
        signum = None
        try:
            _execute_attempts(notebook, run_dir, injected, kernel_name, timeout, status)
        except KeyboardInterrupt as e:  # SweepInterrupted, or a Ctrl-C without our handler
            signum = getattr(e, "signum", signal.SIGINT)
        if signum is not None:  # (out of the except clause: papermill's frames are released)
            _shutdown_kernels()
            status.update(status="interrupted", error={
                "ename": "Interrupted", "evalue": f"the sweep was stopped by "
                                                  f"{signal.Signals(signum).name}"})
            _finish(run_dir, status, t0)
            raise SweepInterrupted(signum, [run_dir.name])
        _finish(run_dir, status, t0)
    return status


def _finish(run_dir: Path, status: dict, t0: float) -> None:
    status["duration_s"] = round(time.monotonic() - t0, 2)
    status["finished"] = _now()
    atomic_write_json(run_dir / STATUS_FILE, status)


# kernel managers started by this process (so that an interrupted run can shut its kernel down)
_KERNEL_MANAGERS: list = []


def _shutdown_kernels() -> None:
    """Stop the kernels this process started and still holds (after an interrupted run), and
    let go of the interrupted papermill client quietly (asyncio would report its unfinished
    cell task as an error when it is collected)."""
    asyncio_log = logging.getLogger("asyncio")
    level = asyncio_log.level
    asyncio_log.setLevel(logging.CRITICAL)
    try:
        gc.collect()
    finally:
        asyncio_log.setLevel(level)
    while _KERNEL_MANAGERS:
        km = _KERNEL_MANAGERS.pop()
        try:
            if not km.has_kernel:
                continue
            # killed outright (its own session: a process group of its own); the interrupted
            # event loop of papermill is not run again to ask it politely
            pgid = getattr(km.provisioner, "pgid", None)
            if pgid:
                os.killpg(pgid, signal.SIGKILL)
            km.cleanup_connection_file()
        except Exception:  # noqa: BLE001 - the kernel also exits with this process
            pass


def _execute_attempts(notebook, run_dir: Path, injected: dict, kernel_name, timeout,
                      status: dict) -> None:
    """papermill, retried when the kernel fails to start; fills ``status``."""
    import papermill as pm
    from papermill.exceptions import PapermillExecutionError

    _KERNEL_MANAGERS.clear()  # one run at a time per process: those of earlier runs are done
    for attempt in range(1, START_ATTEMPTS + 1):
        status["attempts"] = attempt
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                pm.execute_notebook(
                    str(notebook), str(run_dir / OUTPUT_NOTEBOOK), parameters=injected,
                    kernel_name=kernel_name, progress_bar=False, log_output=False,
                    cwd=str(Path(notebook).resolve().parent), execution_timeout=timeout,
                    kernel_manager_class=_locked_kernel_manager(run_dir / KERNEL_LOG))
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


def _strip_ansi(text: str) -> str:
    import re
    return re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", text)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# --------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------
def default_concurrency() -> tuple[int, int]:
    """(runs at once, threads per run) of ``python -m t2s sweep`` on this machine: one thread
    per run, one run per usable core, at most 8 runs (memory), the rest of the cores shared
    out as threads."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    jobs = max(1, min(cores, 8))
    return jobs, max(1, cores // jobs)


@contextlib.contextmanager
def _omp_threads(threads: int | None):
    """``OMP_NUM_THREADS`` of the kernels started inside (None: left as it is)."""
    old = os.environ.get("OMP_NUM_THREADS")
    if threads is not None:
        os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        yield
    finally:
        if threads is not None:
            if old is None:
                os.environ.pop("OMP_NUM_THREADS", None)
            else:
                os.environ["OMP_NUM_THREADS"] = old


def run_sweep(notebook, grid, out, jobs: int = 1, kernel_name: str | None = None,
              timeout: float | None = None, log=print, threads: int | None = None) -> dict:
    """Run every parameter set of ``grid`` (a path or :class:`Grid`) into folder ``out``.

    ``threads``: torch threads of every run (the notebook's ``threads`` parameter where it
    declares one and the grid leaves it unset; ``OMP_NUM_THREADS`` of the kernels); None
    keeps the notebook's own default.
    Returns the collected results (see :func:`collect`). ``log`` gets one line per run.
    SIGINT / SIGTERM mark the runs in progress ``interrupted`` and raise
    :class:`SweepInterrupted` (after rebuilding the results).
    """
    notebook = Path(notebook)
    grid = grid if isinstance(grid, Grid) else load_grid(grid)
    declared = notebook_parameters(notebook)
    runs = grid.expand({k: d["default"] for k, d in declared.items() if k != "out_dir"})
    if threads is not None:
        threads = int(threads)
        if threads < 1:
            raise SweepError(f"threads per run must be >= 1, got {threads}")
        set_by_grid = "threads" in grid.base or "threads" in grid.grid or \
            any("threads" in r for r in grid.runs)
        if "threads" in declared and not set_by_grid:
            for r in runs:
                r.params["threads"] = threads
    check_runs(runs, notebook, grid.source)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "sweep.json", {
        "notebook": str(notebook), "grid": grid.source, "table": grid.table,
        "base": grid.base, "axes": grid.grid, "runs": [r.__dict__ for r in runs]})
    todo, elsewhere = [], []
    for r in runs:
        st = _read_json(out / r.name / STATUS_FILE) or {}
        proc = st.get("process") or {}
        if is_finished(out / r.name):
            log(f"[sweep] skip {r.name} (finished)")
        elif st.get("status") == "running" and process_alive(st):
            log(f"[sweep] skip {r.name} (running in process {proc.get('pid')} on "
                f"{proc.get('host')})")
            elsewhere.append(r)
        else:
            if st.get("status") == "interrupted":
                log(f"[sweep] rerun {r.name} (interrupted)")
            elif st.get("status") == "running":
                log(f"[sweep] rerun {r.name} (left 'running' by process {proc.get('pid')}, "
                    f"which is gone)")
            todo.append(r)
    busy = f", {len(elsewhere)} running elsewhere" if elsewhere else ""
    log(f"[sweep] {len(runs)} runs, {len(runs) - len(todo) - len(elsewhere)} finished{busy}, "
        f"{len(todo)} to run, jobs={jobs}" + (f", threads={threads}" if threads else ""))
    lock = str((out / ".kernel-start.lock").resolve())
    done, started = 0, _now()

    def report(r, st):
        nonlocal done
        done += 1
        msg = st["status"]
        if st.get("error"):
            msg += f": {st['error']['ename']}: {str(st['error']['evalue'])[:200]}"
        log(f"[sweep] {done}/{len(todo)} {r.name} {msg} ({st.get('duration_s', 0):.1f} s)")

    with _Interrupts(), _omp_threads(threads):
        try:
            if jobs <= 1 or len(todo) <= 1:
                for r in todo:
                    report(r, execute_run(str(notebook), str(out / r.name), r.params,
                                          kernel_name, timeout, lock))
            else:
                _run_parallel(notebook, out, todo, jobs, kernel_name, timeout, lock, report)
        except SweepInterrupted as e:
            names = _mark_interrupted(out, todo, e.signum, since=started)
            collect(out, runs)
            raise SweepInterrupted(e.signum, names) from None
    results = collect(out, runs)
    log(f"[sweep] results: {out / 'results.csv'} and {out / 'results.md'}")
    return results


def _run_parallel(notebook, out: Path, todo: list, jobs: int, kernel_name, timeout, lock,
                  report) -> None:
    """The runs in ``jobs`` worker processes; on SweepInterrupted the workers are stopped
    (SIGTERM: a worker's run in progress marks itself interrupted) before it propagates."""
    ctx = multiprocessing.get_context("spawn")
    threads = os.environ.get("OMP_NUM_THREADS") or str(max(1, (os.cpu_count() or 1) // jobs))
    os.environ.setdefault("OMP_NUM_THREADS", threads)
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_ignore_sigint)
    try:
        futs = {pool.submit(execute_run, str(notebook), str(out / r.name), r.params,
                            kernel_name, timeout, lock): r for r in todo}
        for f in as_completed(futs):
            r = futs[f]
            try:
                st = f.result()
            except SweepInterrupted:  # a signal to this worker alone: the others go on
                st = run_status(out / r.name)
            except Exception as e:  # the worker process itself died
                st = {"status": "failed", "params": r.params,
                      "error": {"ename": type(e).__name__, "evalue": str(e)}}
                atomic_write_json(out / r.name / STATUS_FILE, st)
            report(r, st)
    except KeyboardInterrupt:
        workers = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for w in workers:
            if w.is_alive():
                w.terminate()
        deadline = time.monotonic() + STOP_GRACE_S
        for w in workers:
            w.join(max(0.1, deadline - time.monotonic()))
            if w.is_alive():
                w.kill()
        raise
    pool.shutdown()


def _mark_interrupted(out: Path, todo: list, signum: int, since: str) -> list:
    """Mark as interrupted the runs still ``running`` in this process or in one that is gone;
    returns the names of the runs this sweep started that are now interrupted."""
    names = []
    for r in todo:
        path = out / r.name / STATUS_FILE
        st = _read_json(path) or {}
        pid = (st.get("process") or {}).get("pid")
        if st.get("status") == "running" and (pid == os.getpid() or not process_alive(st)):
            st.update(status="interrupted", finished=_now(), error={
                "ename": "Interrupted",
                "evalue": f"the sweep was stopped by {signal.Signals(signum).name}"})
            atomic_write_json(path, st)
        if st.get("status") == "interrupted" and str(st.get("started", "")) >= since:
            names.append(r.name)
    return names


#: the training summary's entries (``metrics.json``'s ``train``) collected as columns
TRAIN_COLUMNS = ("step", "epoch", "train_time_s")


def collect(out, runs: list[Run] | None = None) -> dict:
    """Gather every run folder of a sweep into ``results.{csv,md,json}``.

    Rows: ``run``, ``status``, the parameters, ``duration_s``, the flattened metrics
    (``metrics.json``'s ``metrics`` dict), ``train.step`` / ``train.epoch`` /
    ``train.train_time_s`` (its ``train`` summary, when written) and ``error``. Returns
    {"columns", "rows", "table", "params" (the parameter names, for t2s.eval.compare)}.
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
        st = run_status(out / r.name)
        m = _read_json(out / r.name / METRICS_FILE) or {}
        row = {"run": r.name, "status": st.get("status", "missing"), **r.params,
               "duration_s": st.get("duration_s")}
        row.update(flatten_dict(m.get("metrics", {})))
        train = m.get("train") if isinstance(m.get("train"), dict) else {}
        row.update({f"train.{k}": train[k] for k in TRAIN_COLUMNS if k in train})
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
           "rows": rows, "params": list(dict.fromkeys(k for r in runs for k in r.params))}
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
