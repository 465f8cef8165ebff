"""Figures without pyplot's global state.

Every figure t2s draws is a :class:`matplotlib.figure.Figure` of its own, never registered
with pyplot: no backend switch (``matplotlib.use``) can hide it from a notebook, no
``plt.show()`` is needed, and a widget callback on one kernel thread cannot redraw a figure
that another thread is drawing (pyplot's figure manager is the only shared state, and these
figures are not in it). A figure reaches the reader as PNG bytes: :func:`to_png` renders it,
:func:`png_output` wraps the bytes as an IPython display object, the same bytes the
notebooks write to disk (``t2s.notebook_params.show_figure``).
"""
from __future__ import annotations

import io

from matplotlib.figure import Figure


def new_figure(figsize=(6.4, 4.8), dpi: float = 100) -> Figure:
    """An empty Figure that pyplot does not know about (renders with the Agg canvas)."""
    return Figure(figsize=figsize, dpi=dpi)


def subplots(nrows: int = 1, ncols: int = 1, figsize=(6.4, 4.8), dpi: float = 100, **kw):
    """``pyplot.subplots`` without pyplot: ``(Figure, Axes or array of Axes)``."""
    fig = new_figure(figsize, dpi)
    return fig, fig.subplots(nrows, ncols, **kw)


def to_png(fig: Figure, dpi: float | None = None, tight: bool = True) -> bytes:
    """The figure rendered as PNG bytes (white background; ``tight`` trims the margins)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi or fig.dpi, facecolor="white",
                bbox_inches="tight" if tight else None)
    return buf.getvalue()


def png_output(data: bytes):
    """PNG bytes as an object IPython displays as an image (``image/png`` output), whatever
    matplotlib backend the kernel runs."""
    from IPython.display import Image  # lazy: IPython is only needed inside notebooks
    return Image(data=data, format="png")
