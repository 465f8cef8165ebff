"""A tiny notebook following the t2s notebook contract, written by the sweep/params tests."""
from __future__ import annotations

import nbformat

PARAMS = '''x: int = 1  # the input
scale: float = 2.0  # multiplier
fail: bool = False  # raise inside the notebook
out_dir: str = ""  # run folder (empty: runs/toy/<parameters>)
'''

BODY = '''from t2s import notebook_params as nbp
P = nbp.load(globals(), "toy")
if P.fail:
    raise RuntimeError("asked to fail")
nbp.write_metrics(P, {"y": P.x * P.scale, "nested": {"x": P.x}})
'''


def write_toy_notebook(path) -> None:
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    cell = nbformat.v4.new_code_cell(PARAMS)
    cell.metadata["tags"] = ["parameters"]
    nb.cells = [nbformat.v4.new_markdown_cell("# toy"), cell, nbformat.v4.new_code_cell(BODY)]
    nbformat.write(nb, str(path))
