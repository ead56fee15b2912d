#!/usr/bin/env python3
"""Time one KPConv layer (N = 20k, H = 35, K = 15, 64 -> 128) and the pyramid of two 20k-point clouds on this CPU.

Clouds: frames 0 and 1 of a KITTI-layout folder given with --kitti (KITTI 00: about 20k points each at 0.3 m),
else a synthetic LiDAR-like scan (ground, walls, poles sampled with range-dependent density) voxelised at 0.3 m.
Both are trimmed or kept to exactly --points points.

    .venv/bin/python scripts/bench_kpconv.py [--threads 2] [--repeat 5] [--kitti ../shared/data/real/kitti00_frames0-1]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from hd2reg_ros.data.cloud_io import read_points
from hd2reg_ros.geometry.neighbors import stacked_radius_neighbors
from hd2reg_ros.geometry.subsample import grid_subsample
from hd2reg_ros.model.kernel_points import scaled_kernel_points
from hd2reg_ros.model.kpconv import KPConv
from hd2reg_ros.model.pyramid import build_pyramid, calibrate_neighbor_limits

VOXEL, CONV_RADIUS, KP_EXTENT, NUM_LAYERS = 0.30, 4.25, 2.0, 4


def synthetic_scan(rng: np.random.Generator, n_raw: int = 150_000) -> np.ndarray:
    """(n, 3) LiDAR-like points around a sensor at 1.73 m: density ~ 1/range on the ground, walls and poles."""
    rng_ground = 3.0 + rng.exponential(12.0, n_raw // 2)
    az = rng.uniform(0, 2 * np.pi, n_raw // 2)
    ground = np.c_[rng_ground * np.cos(az), rng_ground * np.sin(az), rng.normal(-1.73, 0.03, n_raw // 2)]
    walls = []
    for y in (-9.0, 11.0):
        n = n_raw // 6
        x = rng.standard_cauchy(n) * 8.0
        x = x[np.abs(x) < 60]
        walls.append(np.c_[x, np.full(len(x), y) + rng.normal(0, 0.03, len(x)), rng.uniform(-1.73, 4, len(x))])
    poles = []
    for cx, cy in rng.uniform(-30, 30, (25, 2)):
        n = int(4000 / (1 + np.hypot(cx, cy) / 10))
        a = rng.uniform(0, 2 * np.pi, n)
        poles.append(np.c_[cx + 0.2 * np.cos(a), cy + 0.2 * np.sin(a), rng.uniform(-1.73, 3, n)])
    return np.vstack([ground, *walls, *poles])


def load_clouds(n_points: int, kitti: str | None, rng: np.random.Generator) -> tuple[list[np.ndarray], str]:
    if kitti:
        raw = [read_points(Path(kitti) / f"{i:06d}.bin")[0] for i in (0, 1)]
        source = "KITTI 00 frames 0-1"
    else:
        raw = [synthetic_scan(rng) for _ in range(2)]
        source = "synthetic LiDAR-like scan"
    clouds = [grid_subsample(c, VOXEL) for c in raw]
    clouds = [c[np.sort(rng.choice(len(c), n_points, replace=False))] if len(c) > n_points else c for c in clouds]
    return clouds, source


def timed(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    """(median, min) wall seconds over ``repeat`` runs after one warm-up."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--neighbors", type=int, default=35)
    parser.add_argument("--kitti", default=None, help="KITTI-layout folder with 000000.bin and 000001.bin "
                                                      "(default: synthetic scans)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    (src, tgt), source = load_clouds(args.points, args.kitti, rng)
    print(f"clouds: {source}, voxel {VOXEL} m -> {len(src)} + {len(tgt)} points; torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")

    # KPConv layer on the source cloud at layer 0 with exactly H columns.
    r0 = CONV_RADIUS * VOXEL
    nbr = stacked_radius_neighbors(src, src, [len(src)], [len(src)], r0, args.neighbors)
    valid = (nbr < len(src)).sum(1)
    print(f"layer-0 neighbours (r = {r0:.3f} m, H = {args.neighbors}): mean valid {valid.mean():.1f}, "
          f"{np.mean(valid == args.neighbors) * 100:.0f} % rows full")
    pts = torch.from_numpy(src.astype(np.float32))
    nbr_t = torch.from_numpy(nbr)
    conv = KPConv(64, 128, scaled_kernel_points(r0, seed=0), sigma=KP_EXTENT * VOXEL)
    x = torch.rand(len(src), 64)

    def forward() -> None:
        with torch.no_grad():
            conv(pts, pts, nbr_t, x)

    def forward_backward() -> None:
        xg = x.clone().requires_grad_(True)
        conv.zero_grad(set_to_none=True)
        conv(pts, pts, nbr_t, xg).sum().backward()

    med, best = timed(forward, args.repeat)
    print(f"KPConv N={len(src)} H={args.neighbors} K=15 64->128 forward (no grad): median {med:.3f} s, "
          f"min {best:.3f} s")
    med, best = timed(forward_backward, args.repeat)
    print(f"KPConv forward+backward: median {med:.3f} s, min {best:.3f} s")

    t0 = time.perf_counter()
    limits = calibrate_neighbor_limits([(src, tgt)], NUM_LAYERS, VOXEL, CONV_RADIUS, samples_threshold=0)
    print(f"calibrate_neighbor_limits on this pair: {limits} ({time.perf_counter() - t0:.3f} s)")
    for name, lim in (("calibrated", limits), ("H=35", [args.neighbors] * NUM_LAYERS)):
        pyr = build_pyramid(src, tgt, NUM_LAYERS, VOXEL, CONV_RADIUS, lim)
        med, best = timed(lambda: build_pyramid(src, tgt, NUM_LAYERS, VOXEL, CONV_RADIUS, lim), args.repeat)
        sizes = [pyr.num_points(layer) for layer in range(NUM_LAYERS)]
        print(f"build_pyramid 2 x {args.points} points, {NUM_LAYERS} layers, limits {lim} ({name}): "
              f"median {med:.3f} s, min {best:.3f} s; layer sizes {sizes}")


if __name__ == "__main__":
    main()
