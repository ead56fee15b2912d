#!/usr/bin/env python3
"""Motion distortion benchmark (issue 15): KITTI drift of the offline odometry with deskew off vs on, on a
motion-distorted synthetic drive at a constant 15 m/s (held-out seed 995, urban, HDL-64-like, 10 Hz), and on the
same drive recorded without distortion as the reference. Every run is the ``hd2reg odometry`` command line with
the default configuration (tracked strategy, shipped HD2Reg model) and only ``--deskew`` changed; per-point times
come from the KITTI folder's ``point_times/``.

    .venv/bin/python scripts/bench_deskew.py [--frames 200] [--seed 995] [--speed 15] [--work /tmp/bench_deskew] \\
        [--strategy tracked|every_frame]

Prints one row per run (drift t % and r deg/100 m over the devkit's segments, ATE, ms per frame, status and
deskew counts) and the drift ratio off / on; writes ``WORK/summary.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from hd2reg_ros.cli import main as hd2reg
from hd2reg_ros.data.synthetic.world import generate_sequence


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--seed", type=int, default=995)
    p.add_argument("--speed", type=float, default=15.0)
    p.add_argument("--style", default="urban")
    p.add_argument("--sensor", default="hdl64")
    p.add_argument("--strategy", choices=["tracked", "every_frame"], default="tracked")
    p.add_argument("--work", default="/tmp/bench_deskew")
    args = p.parse_args()
    work = Path(args.work)
    sequences = {}
    for k, distorted in enumerate((True, False)):
        seq_dir = work / "kitti" / "sequences" / f"{k:02d}"
        if not (seq_dir / "velodyne").is_dir() or len(list((seq_dir / "velodyne").glob("*.bin"))) != args.frames:
            generate_sequence(work / "kitti", frames=args.frames, seed=args.seed, sequence=f"{k:02d}",
                              sensor=args.sensor, style=args.style, motion_distortion=distorted, speed=args.speed)
        sequences[distorted] = seq_dir
    runs = [("distorted, deskew off", True, "off"), ("distorted, deskew on", True, "on"),
            ("undistorted (reference)", False, "auto")]
    summary = {"frames": args.frames, "seed": args.seed, "speed_mps": args.speed, "style": args.style,
               "sensor": args.sensor, "strategy": args.strategy, "runs": {}}
    for label, distorted, mode in runs:
        out = work / "out" / label.split(" (")[0].replace(", ", "_").replace(" ", "_")
        t0 = time.perf_counter()
        assert hd2reg(["odometry", str(sequences[distorted]), "--out", str(out), "--deskew", mode,
                       "--strategy", args.strategy, "--quiet"]) == 0
        m = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
        summary["runs"][label] = m
        print(f"{label:24s} | drift {m['drift_t_pct']:.3f} % / {m['drift_r_deg_per_100m']:.3f} deg/100m "
              f"({m['drift_lengths_m'][0]}-{m['drift_lengths_m'][-1]} m) | ATE {m['ate_m']:.3f} m | "
              f"{m['mean_ms']:.0f} ms/frame | {m['path_counts']} | deskew {m['deskew']} | "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    off, on = (summary["runs"][r[0]] for r in runs[:2])
    ratio_t = off["drift_t_pct"] / max(on["drift_t_pct"], 1e-9)
    ratio_r = off["drift_r_deg_per_100m"] / max(on["drift_r_deg_per_100m"], 1e-9)
    summary["drift_ratio_off_on"] = {"t": ratio_t, "r": ratio_r}
    print(f"drift off / on: translation {ratio_t:.2f}x, rotation {ratio_r:.2f}x")
    (work / "summary.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {work / 'summary.json'}")


if __name__ == "__main__":
    main()
