"""Plotly views written as HTML open in a browser without network access: plotly.js is
embedded in the file, never loaded from a CDN."""
from __future__ import annotations

import re

import numpy as np
import pytest

SCRIPT_SRC = re.compile(r"<script\b[^>]*\bsrc\s*=\s*[\"']?([^\"' >]+)", re.I)


def _view():
    from t2s.viz.scene3d import box_lineset, point_cloud, to_plotly
    pts = np.random.default_rng(0).uniform(-5, 5, (200, 4))
    return to_plotly({"LiDAR": point_cloud(pts),
                      "ground truth": box_lineset([[10, 0, -1, 4, 2, 1.5, 0.3]])}, title="t")


def test_save_figure_embeds_plotly_js(tmp_path):
    pytest.importorskip("plotly")
    from t2s import notebook_params as nbp
    P = nbp.Params({"x": 1})
    P.run_dir = str(tmp_path)
    path = nbp.save_figure(P, _view(), "view_3d.html")
    assert path == tmp_path / "view_3d.html"
    html = path.read_text(encoding="utf-8")
    assert SCRIPT_SRC.findall(html) == []              # no external script at all (no CDN)
    assert re.search(r"plotly\.js v\d+\.\d+", html)    # the library's own banner ...
    assert "Plotly.newPlot" in html and len(html) > 2_000_000   # ... whole, and the figure
    assert '"LiDAR (200)"' in html                     # the view's own traces


def test_no_view_is_written_with_a_cdn(tmp_path):
    """Nothing in t2s writes plotly HTML that loads the library from elsewhere."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "t2s"
    for py in root.rglob("*.py"):
        src = py.read_text(encoding="utf-8")
        assert "include_plotlyjs=\"cdn\"" not in src and "include_plotlyjs='cdn'" not in src, py
