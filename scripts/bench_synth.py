#!/usr/bin/env python3
"""Benchmark synthetic KITTI-sequence generation: prints frames/s (scene building and file writing included).

    PYTHONPATH=. python scripts/bench_synth.py --frames 100 --sensor hdl64 --style urban
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from hd2reg_ros.data.synthetic.world import SyntheticWorld, generate_sequence


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--sensor", default="hdl64")
    parser.add_argument("--style", default="urban", choices=["urban", "suburban", "road"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--flat-ground", action="store_true")
    args = parser.parse_args()

    # Break-down: scene build and per-scan ray casting, measured apart from the end-to-end run.
    t0 = time.perf_counter()
    world = SyntheticWorld(args.seed, args.style, args.sensor, args.flat_ground,
                           SyntheticWorld.length_for_frames(args.frames))
    t_build = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed)
    poses, _ = world.trajectory(min(args.frames, 20), rng)
    t0 = time.perf_counter()
    points = [len(world.scan(T, rng)[0]) for T in poses]
    t_scan = (time.perf_counter() - t0) / len(poses)
    print(f"scene: {world.scene.n_triangles} triangles, built in {t_build * 1e3:.0f} ms; "
          f"scan: {t_scan * 1e3:.1f} ms, {np.mean(points):.0f} points")

    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        generate_sequence(out, frames=args.frames, seed=args.seed, sensor=args.sensor, style=args.style,
                          flat_ground=args.flat_ground, progress=False)
        total = time.perf_counter() - t0
    print(f"generate_sequence: {args.frames} frames {args.sensor}/{args.style} in {total:.2f} s "
          f"-> {args.frames / total:.1f} frames/s")


if __name__ == "__main__":
    main()
