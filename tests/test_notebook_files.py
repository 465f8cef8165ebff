"""The committed notebooks are in the form JupyterLab keeps unchanged when it opens them.

On open JupyterLab writes the kernel's kernel_info ``language_info`` and the kernel spec's
``kernelspec`` into the notebook metadata; a saved file that differs is shown as modified
before the reader touches it. ``scripts/normalize_notebooks.py`` writes that form.
"""
from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
FIX = "run: .venv/bin/python scripts/normalize_notebooks.py"


def _normalizer():
    spec = importlib.util.spec_from_file_location(
        "normalize_notebooks", REPO / "scripts" / "normalize_notebooks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


norm = _normalizer()


def _minor(obj):
    """Python's patch version left out: it differs between machines of one Python (3.11),
    and JupyterLab on another patch release marks the notebook modified whatever we store."""
    text = obj if isinstance(obj, str) else json.dumps(obj, sort_keys=True)
    return re.sub(r'("version": "\d+\.\d+)\.[^"]*"', r'\1"', text)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_metadata_is_what_jupyterlab_sets_on_open(path):
    meta = json.loads(path.read_text(encoding="utf-8"))["metadata"]
    want = norm.expected_metadata(meta)
    for key in ("kernelspec", "language_info"):
        got = meta.get(key)
        assert _minor(got) == _minor(want[key]), (
            f"{path.name}: metadata.{key} is {json.dumps(got)}, the kernel reports "
            f"{json.dumps(want[key])} (JupyterLab marks the notebook modified on open); {FIX}")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_file_is_in_the_layout_jupyter_saves(path):
    assert _minor(path.read_text(encoding="utf-8")) == _minor(norm.normalized_text(path)), (
        f"{path.name}: not in nbformat's canonical layout with the kernel's metadata; {FIX}")


def _toy(tmp_path, metadata, source=("x = 1\n", "x")):
    nb = {"cells": [{"cell_type": "code", "execution_count": None, "id": "c0", "metadata": {},
                     "outputs": [], "source": list(source)}],
          "metadata": metadata, "nbformat": 4, "nbformat_minor": 5}
    path = tmp_path / "toy.ipynb"
    path.write_text(json.dumps(nb, indent=2))  # not the canonical layout
    return path


def test_normalizer_fills_kernel_metadata_and_keeps_cells(tmp_path):
    path = _toy(tmp_path, {"language_info": {"name": "python"}, "custom": {"a": 1}})
    before = json.loads(path.read_text())
    assert norm.main(["--check", str(path)]) == 1
    assert json.loads(path.read_text()) == before  # --check writes nothing
    assert norm.main([str(path)]) == 0
    after = json.loads(path.read_text())
    assert after["cells"] == before["cells"]
    assert after["metadata"]["custom"] == {"a": 1}
    assert after["metadata"]["language_info"] == norm.kernel_language_info()
    assert after["metadata"]["language_info"]["version"]  # the field JupyterLab fills in
    assert after["metadata"]["kernelspec"]["name"] == "python3"
    assert norm.main(["--check", str(path)]) == 0  # idempotent
    assert path.read_text().endswith("}\n")


def test_normalizer_names_the_file_it_cannot_read(tmp_path, capsys):
    bad = tmp_path / "broken.ipynb"
    bad.write_text("{not json")
    assert norm.main([str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("normalize_notebooks: ") and "broken.ipynb" in err
    assert len(err.splitlines()) == 1
    assert norm.main([str(tmp_path / "missing.ipynb")]) == 2
    assert "missing.ipynb: no such notebook" in capsys.readouterr().err
