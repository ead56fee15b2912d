"""Benchmark the HD2Reg network on this CPU: forward time and peak memory per pair, and one training step.

Uses KITTI 00 frames 0/1 given with ``--kitti DIR`` (a KITTI-layout folder, about 20k points per cloud after 0.3 m
voxels, the KITTI-size the issue asks for), otherwise two synthetic HDL-64 scans. Each width runs in its own
subprocess so the peak resident memory (VmHWM) belongs to that configuration alone.

    .venv/bin/python scripts/bench_model.py --kitti ../shared/data/real/kitti00_frames0-1   # light and reference widths
    .venv/bin/python scripts/bench_model.py --widths 32:64 64:128
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

def load_pair(voxel: float, kitti: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    from hd2reg_ros.data.kitti import KittiSequence
    from hd2reg_ros.geometry.se3 import invert
    from hd2reg_ros.geometry.subsample import grid_subsample

    if kitti:
        seq = KittiSequence(Path(kitti))
        src, tgt = seq.scan(1)[0], seq.scan(0)[0]
        T = invert(seq.poses_lidar[0]) @ seq.poses_lidar[1]
        name = "KITTI 00 frames 1->0"
    else:
        from hd2reg_ros.data.synthetic.world import SyntheticWorld

        world = SyntheticWorld(5, "urban", "hdl64")
        poses, _ = world.trajectory(20, np.random.default_rng(0))
        src, tgt = world.scan(poses[5], np.random.default_rng(1))[0], world.scan(poses[0], np.random.default_rng(2))[0]
        T = invert(poses[0]) @ poses[5]
        name = "synthetic HDL-64 urban"
    return grid_subsample(src, voxel), grid_subsample(tgt, voxel), T, name


def peak_rss_mb() -> float:
    for line in open("/proc/self/status", encoding="ascii"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def run_one(first: int, gnn: int, repeats: int, kitti: str | None) -> dict:
    import torch

    from hd2reg_ros.config import ModelConfig
    from hd2reg_ros.model.hd2reg import HD2RegNet, parameter_count
    from hd2reg_ros.model.losses import HD2RegLoss, LossConfig
    from hd2reg_ros.model.pyramid import build_pyramid, calibrate_neighbor_limits

    torch.manual_seed(0)
    cfg = ModelConfig.lidar(first_feats_dim=first, gnn_feats_dim=gnn)
    src, tgt, T, name = load_pair(cfg.first_voxel, kitti)
    limits = calibrate_neighbor_limits([(src, tgt)], cfg.num_layers, cfg.first_voxel, cfg.conv_radius)
    t0 = time.perf_counter()
    pyramid = build_pyramid(src, tgt, cfg.num_layers, cfg.first_voxel, cfg.conv_radius, limits)
    pyramid_s = time.perf_counter() - t0
    model = HD2RegNet(cfg.model_copy(update={"neighbor_limits": limits})).eval()
    rss_before = peak_rss_mb()
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(pyramid)
            times.append(time.perf_counter() - t0)
    rss_forward = peak_rss_mb()
    model.train()
    loss = HD2RegLoss(LossConfig.for_lidar(cfg.first_voxel))
    s = torch.as_tensor(src, dtype=torch.float32)
    t = torch.as_tensor(tgt, dtype=torch.float32)
    Tt = torch.as_tensor(T)
    step_times = []
    opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.98)
    for _ in range(2):
        t0 = time.perf_counter()
        out = model(pyramid)
        terms = loss(s, t, Tt, out, detector_weight=1.0, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        step_times.append(time.perf_counter() - t0)
    return {"pair": name, "points": [len(src), len(tgt)], "first_feats_dim": first, "gnn_feats_dim": gnn,
            "parameters": parameter_count(model), "neighbor_limits": limits, "pyramid_s": round(pyramid_s, 3),
            "forward_s_median": round(float(np.median(times)), 3), "forward_s_min": round(min(times), 3),
            "peak_rss_forward_mb": round(rss_forward, 1), "rss_before_forward_mb": round(rss_before, 1),
            "train_step_s": round(min(step_times), 3), "peak_rss_train_mb": round(peak_rss_mb(), 1),
            "threads": torch.get_num_threads()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--widths", nargs="*", default=["32:64", "256:256"], help="first_feats_dim:gnn_feats_dim")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--kitti", default=None, help="KITTI-layout folder whose frames 1 -> 0 are the pair "
                                                 "(default: two synthetic HDL-64 scans)")
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        f, g = map(int, args.one.split(":"))
        print(json.dumps(run_one(f, g, args.repeats, args.kitti)))
        return
    for w in args.widths:
        out = subprocess.run([sys.executable, __file__, "--one", w, "--repeats", str(args.repeats)]
                             + (["--kitti", args.kitti] if args.kitti else []),
                             capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{w}: failed\n{out.stderr[-2000:]}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"f={r['first_feats_dim']:>3} gnn={r['gnn_feats_dim']:>3} ({r['parameters']:,} params) on {r['pair']} "
              f"{r['points']} pts, limits {r['neighbor_limits']}: pyramid {r['pyramid_s']} s, forward "
              f"{r['forward_s_median']} s (min {r['forward_s_min']}), peak RSS {r['peak_rss_forward_mb']} MB; "
              f"train step {r['train_step_s']} s, peak RSS {r['peak_rss_train_mb']} MB; {r['threads']} threads")


if __name__ == "__main__":
    main()
