"""Trajectory plots written straight to PNG through the Agg canvas (no display, no pyplot global state)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def plot_trajectory(path_png: str | Path, est: np.ndarray, gt: np.ndarray | None = None,
                    title: str = "") -> Path:
    """Top view (world x-y) of (N, 4, 4) estimated poses, optionally over (M, 4, 4) ground truth.

    Equal aspect, legend, a start marker per trajectory. Parent folders are created.

    Returns:
        The path of the written PNG.
    """
    est = np.asarray(est, dtype=np.float64).reshape(-1, 4, 4)
    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(6.0, 6.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if gt is not None:
        gt = np.asarray(gt, dtype=np.float64).reshape(-1, 4, 4)
        ax.plot(gt[:, 0, 3], gt[:, 1, 3], "-", color="0.4", lw=1.5, label="ground truth")
        if len(gt):
            ax.plot(gt[0, 0, 3], gt[0, 1, 3], "o", color="0.4", ms=7, mfc="none")
    ax.plot(est[:, 0, 3], est[:, 1, 3], "-", color="tab:blue", lw=1.2, label="estimate")
    if len(est):
        ax.plot(est[0, 0, 3], est[0, 1, 3], "o", color="tab:green", ms=6, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path
