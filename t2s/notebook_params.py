"""Helpers every notebook calls in the cell right after its ``parameters`` cell.

The contract of a t2s notebook (REFERENCE.md §7, DESIGN.md "Notebooks"):

* exactly one code cell is tagged ``parameters``; it holds only *annotated* assignments of
  literal values with a comment each, e.g. ``epochs: int = 2  # training epochs``; nothing is
  derived in it (papermill injects its overrides in a new cell *after* it, so a value derived
  inside the parameters cell would silently keep its default);
* the next cell calls :func:`load` which

  - reads the declared names, types and defaults back from the parameters cell,
  - finds the values papermill injected (cell starting with ``# Parameters``) and rejects
    names that were not declared (papermill itself only warns),
  - checks every value against its annotation,
  - returns a :class:`Params` (a dict with attribute access) and the run folder named by the
    parameters;
* metrics go to ``<run folder>/metrics.json`` through :func:`write_metrics` (atomic).

Relative paths in parameters are relative to the project root (not to the notebook's folder),
so the same parameter file works from JupyterLab, papermill, nbval and the CLI.
"""
from __future__ import annotations

import ast
import datetime as _dt
import difflib
import hashlib
import json
import math
import re
from pathlib import Path
from typing import Any

from t2s.io import atomic_write_bytes, atomic_write_json, atomic_write_text
from t2s.viz.canvas import png_output, to_png

#: the comment papermill writes at the top of the cell it injects (papermill's default)
INJECTED_HEADER = "# Parameters"
#: parameters that say *where* to write, not *what* to compute: never part of a run name
LOCATION_PARAMS = ("out_dir", "runs_root")
METRICS_FILE = "metrics.json"
#: names of :class:`Params` attributes and dict methods, which a parameter would shadow
RESERVED = frozenset({"run_dir", "notebook", "declared", "changed"} | set(dir(dict)))


def repo_root() -> Path:
    """The project root (the folder holding the ``t2s`` package)."""
    return Path(__file__).resolve().parents[1]


def resolve(path) -> Path:
    """A parameter path: absolute as given, relative ones against the project root."""
    p = Path(str(path)).expanduser()
    return p if p.is_absolute() else repo_root() / p


# --------------------------------------------------------------------------------------
# Declared parameters: parsed from the source of the parameters cell
# --------------------------------------------------------------------------------------
class Declared(dict):
    """name -> dict(annotation=str, default=value, comment=str), in declaration order."""


def parse_parameters_source(source: str, where: str = "parameters cell") -> Declared:
    """Parse a parameters cell: only ``name: type = literal  # comment`` lines are allowed.

    Raises ValueError naming the line when a statement is not an annotated assignment of a
    literal (that is the "derive nothing here" rule) or when a name is declared twice.
    """
    try:
        tree = ast.parse(source)
    except SyntaxError as e:
        raise ValueError(f"{where}: syntax error on line {e.lineno}: {e.msg}") from None
    lines = source.splitlines()
    out = Declared()
    for node in tree.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and node.value is not None):
            raise ValueError(f"{where}, line {node.lineno}: only typed assignments "
                             f"'name: type = value  # comment' belong in the parameters cell; "
                             f"derive values in the next cell")
        name = node.target.id
        try:
            default = ast.literal_eval(node.value)
        except ValueError:
            raise ValueError(f"{where}, line {node.lineno}: default of {name!r} must be a "
                             f"literal (derive values in the next cell)") from None
        if name in out:
            raise ValueError(f"{where}, line {node.lineno}: parameter {name!r} declared twice")
        if name in RESERVED:
            raise ValueError(f"{where}, line {node.lineno}: {name!r} is reserved (an attribute "
                             f"of the bound parameters); choose another name")
        line = lines[node.lineno - 1]
        annotation = ast.unparse(node.annotation)
        # keep the cell readable by ``papermill --help-notebook`` (one '=' a line, simple
        # annotations): its parser skips other lines with only a warning
        if node.end_lineno == node.lineno and line.count("=") != 1:
            raise ValueError(f"{where}, line {node.lineno}: exactly one '=' per parameter "
                             f"line (no '=' in the comment), or papermill cannot read it")
        if not re.fullmatch(r"\w[\w\[\],\s]*", annotation):
            raise ValueError(f"{where}, line {node.lineno}: annotation {annotation!r} of "
                             f"{name!r}: use names like int, str, list[str], Optional[int] "
                             f"(papermill cannot read '|')")
        comment = line.split("#", 1)[1].strip() if "#" in line[node.value.end_col_offset:] else ""
        out[name] = {"annotation": annotation, "default": default,
                     "comment": comment}
    if not out:
        raise ValueError(f"{where}: no parameters declared")
    return out


def _read_notebook(path) -> dict:
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"notebook not found: {path}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a notebook (JSON error: {e})") from None


def _source(cell) -> str:
    src = cell.get("source", "")
    return "".join(src) if isinstance(src, list) else src


def declared_parameters(notebook_path) -> Declared:
    """Declared parameters of a notebook file (its one cell tagged ``parameters``)."""
    nb = _read_notebook(notebook_path)
    cells = [c for c in nb.get("cells", [])
             if "parameters" in c.get("metadata", {}).get("tags", [])]
    if len(cells) != 1:
        raise ValueError(f"{notebook_path}: expected exactly one cell tagged 'parameters', "
                         f"found {len(cells)}")
    return parse_parameters_source(_source(cells[0]), where=f"{notebook_path} parameters cell")


# --------------------------------------------------------------------------------------
# Type checks against the annotation text
# --------------------------------------------------------------------------------------
_SIMPLE = {"int": int, "float": (int, float), "str": str, "bool": bool, "list": list,
           "dict": dict, "tuple": (tuple, list)}


def _matches(node: ast.AST, value) -> bool | None:
    """True/False when the annotation can be checked, None when it is not understood."""
    if isinstance(node, ast.Constant) and node.value is None:
        return value is None
    if isinstance(node, ast.Name):
        if node.id == "Any":
            return True
        if node.id not in _SIMPLE:
            return None
        if isinstance(value, bool) and node.id in ("int", "float"):
            return False
        return isinstance(value, _SIMPLE[node.id])
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitOr):
        a, b = _matches(node.left, value), _matches(node.right, value)
        if a or b:
            return True
        return None if (a is None or b is None) else False
    if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name):
        outer = node.value.id
        args = node.slice.elts if isinstance(node.slice, ast.Tuple) else [node.slice]
        if outer == "Optional":
            return True if value is None else _matches(args[0], value)
        if outer in ("list", "tuple") and len(args) >= 1:
            if not isinstance(value, (list, tuple)):
                return False
            inner = [_matches(args[0], v) for v in value]
            return None if None in inner else all(inner)
        if outer == "dict" and len(args) == 2:
            if not isinstance(value, dict):
                return False
            inner = [_matches(args[0], k) for k in value] + [_matches(args[1], v)
                                                             for v in value.values()]
            return None if None in inner else all(inner)
    return None


def check_type(name: str, annotation: str, value) -> None:
    """Raise TypeError when ``value`` does not fit the annotation text (e.g. ``int | None``)."""
    ok = _matches(ast.parse(annotation, mode="eval").body, value)
    if ok is False:
        raise TypeError(f"parameter {name!r} must be {annotation}, got {value!r} "
                        f"({type(value).__name__})")


# --------------------------------------------------------------------------------------
# The bound parameters of one run
# --------------------------------------------------------------------------------------
class Params(dict):
    """Parameter values with attribute access; ``.declared`` keeps the declarations."""

    declared: Declared
    notebook: str

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(f"no parameter {name!r}") from None

    def changed(self) -> dict:
        """Parameters whose value differs from the declared default."""
        return {k: v for k, v in self.items() if v != self.declared[k]["default"]}


def validate(declared: Declared, values: dict, injected: dict | None = None) -> Params:
    """Bind ``values`` (current values of the declared names) and check ``injected`` names.

    ``injected``: the names papermill assigned; any not declared is an error with a
    suggestion of the closest declared name.
    """
    unknown = sorted(set(injected or {}) - set(declared))
    if unknown:
        hints = []
        for u in unknown:
            close = difflib.get_close_matches(u, list(declared), n=1)
            hints.append(f"{u!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        raise ValueError(f"unknown parameter(s) {', '.join(hints)}; declared: "
                         f"{', '.join(declared)}")
    params = Params()
    for name, d in declared.items():
        value = values.get(name, d["default"])
        check_type(name, d["annotation"], value)
        params[name] = value
    params.declared = declared
    return params


def _injected_from_source(source: str) -> dict:
    tree = ast.parse(source)
    out = {}
    for node in tree.body:
        if isinstance(node, ast.Assign):
            for t in node.targets:
                if isinstance(t, ast.Name):
                    out[t.id] = True
    return out


def _is_parameters_source(source: str) -> bool:
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return False
    return bool(tree.body) and all(isinstance(n, ast.AnnAssign) and n.value is not None
                                   for n in tree.body)


def load(namespace: dict, notebook: str, declared: Declared | None = None) -> Params:
    """Validate this notebook's parameters; call as ``P = load(globals(), "02_train")``.

    The declarations come from, in this order: ``declared`` when given; the kernel's input
    history (``In``: the last executed cell made only of typed assignments, i.e. what this
    kernel really ran); the saved notebook ``notebooks/<notebook>.ipynb`` (kernels that keep
    no history, e.g. nbval's). Names papermill injected (its cell starting with
    ``# Parameters`` in the history) must be declared. Returns :class:`Params` with
    ``.run_dir`` set (see :func:`run_dir`) and created.
    """
    injected: dict = {}
    history = list(namespace.get("In", []) or [])
    if declared is None:
        idx = [i for i, s in enumerate(history) if _is_parameters_source(s)]
        if idx:
            declared = parse_parameters_source(history[idx[-1]])
            history = history[idx[-1] + 1:]
        else:
            path = repo_root() / "notebooks" / f"{notebook}.ipynb"
            if not path.exists():
                raise RuntimeError(f"no parameters cell in this kernel's history and no "
                                   f"{path}: run the cell tagged 'parameters' first (or pass "
                                   f"declared=)")
            declared = declared_parameters(path)
    for s in history:
        if s.lstrip().startswith(INJECTED_HEADER):
            injected.update(_injected_from_source(s))
    params = validate(declared, {k: namespace[k] for k in declared if k in namespace}, injected)
    params.notebook = notebook
    params.run_dir = run_dir(params, notebook)
    params.run_dir.mkdir(parents=True, exist_ok=True)
    return params


# --------------------------------------------------------------------------------------
# Run folders and metrics
# --------------------------------------------------------------------------------------
def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "+".join(_fmt(x) for x in v) or "none"
    if isinstance(v, dict):
        return "+".join(f"{k}-{_fmt(x)}" for k, x in sorted(v.items())) or "none"
    return str(v)


def slug(items: dict, max_len: int = 120) -> str:
    """``{"sensors": "C+L", "epochs": 2}`` -> ``sensors=C+L,epochs=2`` (filesystem-safe).

    Characters other than letters, digits and ``.+-=,_`` become ``-``; names longer than
    ``max_len`` are cut and end in a short hash of the full text so they stay unique.
    """
    text = ",".join(f"{k}={_fmt(v)}" for k, v in items.items())
    text = re.sub(r"[^A-Za-z0-9.+\-=,_]+", "-", text).strip("-") or "default"
    if len(text) > max_len:
        h = hashlib.sha1(text.encode()).hexdigest()[:8]
        text = text[: max_len - 9].rstrip("-,") + "-" + h
    return text


def run_dir(params: Params, notebook: str) -> Path:
    """The run folder: ``out_dir`` when given, else ``<runs_root>/<notebook>/<changed params>``.

    The name lists the parameters that differ from their defaults (location parameters
    excluded), ``default`` when none does.
    """
    if params.get("out_dir"):
        return resolve(params["out_dir"])
    named = {k: v for k, v in params.changed().items() if k not in LOCATION_PARAMS}
    return resolve(params.get("runs_root") or "runs") / notebook / slug(named)


def _jsonable(obj):
    """numpy/torch scalars and arrays -> Python; NaN/inf -> None; Paths -> str."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist") and callable(obj.tolist):  # numpy / torch
        return _jsonable(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    return str(obj)


def write_metrics(params: Params, metrics: dict, **extra) -> Path:
    """Atomically write ``<run_dir>/metrics.json``: {notebook, params, metrics, written, ...}."""
    path = Path(params.run_dir) / METRICS_FILE
    doc = {"notebook": params.notebook, "params": _jsonable(dict(params)),
           "metrics": _jsonable(metrics),
           "written": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    doc.update(_jsonable(extra))
    atomic_write_json(path, doc)
    return path


def read_metrics(run: Path) -> dict:
    """Read a run folder's metrics JSON (clear error naming the file)."""
    path = Path(run) / METRICS_FILE
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no metrics written (did the run finish?)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: broken metrics JSON ({e})") from None


def save_figure(params: Params, fig, name: str, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG or a plotly figure as HTML in ``<run_dir>/<name>``
    (atomically); returns the path. :func:`show_figure` also displays it.

    The HTML embeds plotly.js (about 4.7 MB a file) rather than loading it from a CDN, so
    the view opens in a browser without network access."""
    path = Path(params.run_dir) / name
    if hasattr(fig, "savefig"):
        atomic_write_bytes(path, to_png(fig, dpi=dpi))
    elif hasattr(fig, "to_html"):
        path = path.with_suffix(".html")
        atomic_write_text(path, fig.to_html(include_plotlyjs=True, full_html=True))
    else:
        raise TypeError(f"cannot save a {type(fig).__name__} as a figure")
    return path


def show_figure(params: Params, fig, name: str, dpi: int = 110) -> Path:
    """Write a matplotlib figure as ``<run_dir>/<name>`` and display the same PNG bytes.

    The figure reaches the notebook as an ``image/png`` output whatever backend the kernel
    runs (inline in JupyterLab, Agg under papermill or nbval with ``MPLBACKEND=Agg``), so the
    reader sees exactly the file that was written; no ``plt.show()`` is involved.
    """
    from IPython.display import display  # lazy: only notebooks display
    if not hasattr(fig, "savefig"):
        raise TypeError(f"show_figure draws matplotlib figures, not a {type(fig).__name__} "
                        f"(save plotly figures with save_figure and display them directly)")
    data = to_png(fig, dpi=dpi)
    path = Path(params.run_dir) / name
    atomic_write_bytes(path, data)
    display(png_output(data))
    return path
