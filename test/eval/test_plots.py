"""Trajectory plots render to PNG headless."""

import numpy as np

from hd2reg_ros.eval.plots import plot_trajectory


def test_plot_trajectory_writes_png(tmp_path):
    t = np.linspace(0.0, 2 * np.pi, 50)
    gt = np.tile(np.eye(4), (50, 1, 1))
    gt[:, 0, 3], gt[:, 1, 3] = 10 * np.cos(t), 10 * np.sin(t)
    est = gt.copy()
    est[:, 0, 3] += 0.1 * t
    out = plot_trajectory(tmp_path / "plots" / "traj.png", est, gt, title="loop")
    assert out == tmp_path / "plots" / "traj.png"
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    only_est = plot_trajectory(tmp_path / "est.png", est)
    assert only_est.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
