"""Matplotlib without a display, and the finish every curve plot of the report shares."""

from __future__ import annotations

import pathlib
from typing import Any


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_curves(
    fig: Any, ax: Any, path: pathlib.Path, *, title: str, xlabel: str, ylabel: str
) -> None:
    """Labels, grid and legend, then writes ``path`` and closes the figure."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    pyplot().close(fig)
