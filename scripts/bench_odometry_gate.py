#!/usr/bin/env python3
"""Does the odometry's gate keep its promise on data it has not seen? The real pipeline (shipped HD2Reg model,
default configuration) over the held-out synthetic sequences (hd2reg_ros.eval.benchmark.HELD_OUT: seeds 990
urban, 991 suburban flat ground), fed five ways:

- every frame (10 Hz), every 5th frame (0.5 s), every 10th frame (1 s: a node answering a 10 Hz sensor at ~1 Hz),
- frames dropped at random (30 %) plus a 2 s hole in the middle; bursts of 5 frames every 3 s (2.5 s gaps).

Prints per sequence and feed: accepted bad steps (``ok`` steps whose measured motion, from the frame it was
measured from, is > 0.5 m or > 2 deg off the ground truth), the worst ``ok`` step, status counts, drift
(KITTI devkit via hd2reg_ros.eval.odometry_report), ATE and ms per frame; writes ``WORK/summary.json``.

    .venv/bin/python scripts/bench_odometry_gate.py [--frames 100] [--work /tmp/bench_odometry_gate] \
        [--set odometry.strategy=every_frame ...]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from hd2reg_ros.config import Config
from hd2reg_ros.data.kitti import KittiSequence
from hd2reg_ros.data.synthetic.world import generate_sequence
from hd2reg_ros.eval.benchmark import HELD_OUT
from hd2reg_ros.eval.odometry_report import write_odometry_outputs
from hd2reg_ros.eval.odometry_feeds import BAD_DEG, BAD_M, feed_indices, step_errors
from hd2reg_ros.geometry.se3 import invert
from hd2reg_ros.odometry import make_odometry
from hd2reg_ros.registration.factory import make_registrar

def run_feed(seq: KittiSequence, idx: list[int], registrar, config: Config, out: Path) -> dict:
    odom = make_odometry(registrar, config)
    steps, used = [], []
    for i in idx:
        step = odom.add(int(seq.times_ns[i]), seq.scan(i)[0])
        if step.T_world_frame is not None:
            steps.append(step)
            used.append(i)
    odom.close()
    gt_all = seq.poses_lidar
    stamps = np.array([s.stamp_ns for s in steps])
    poses = np.array([s.T_world_frame for s in steps])
    reason = {s.stamp_ns: s.reason for s in steps}
    errors = step_errors(stamps, poses, gt_all, np.asarray(used), [s.status for s in steps],
                         [s.anchor_stamp_ns for s in steps])
    bad = [{**e, "reason": reason[int(seq.times_ns[e["frame"]])]} for e in errors
           if e["err_m"] > BAD_M or e["err_deg"] > BAD_DEG]
    counts: dict[str, int] = {}
    for s in steps:
        key = f"{s.status}/{s.path}" if s.path else s.status
        counts[key] = counts.get(key, 0) + 1
    if len(used) < len(idx):
        counts["rejected"] = len(idx) - len(used)
    gt = invert(gt_all[used[0]]) @ gt_all[used]
    m = write_odometry_outputs(out, stamps, poses, gt, seq.Tr,
                               np.array([s.processing_ms for s in steps]))
    return {"frames": len(idx), "accepted_bad_steps": len(bad), "bad": bad, "status_counts": counts,
            "worst_ok_m": max((e["err_m"] for e in errors), default=0.0),
            "worst_ok_deg": max((e["err_deg"] for e in errors), default=0.0),
            "drift_t_pct": m.get("drift_t_pct"), "drift_r_deg_per_100m": m.get("drift_r_deg_per_100m"),
            "drift_lengths_m": m.get("drift_lengths_m"), "ate_m": m.get("ate_m"), "mean_ms": m.get("mean_ms"),
            "p95_ms": float(np.percentile([s.processing_ms for s in steps], 95)),
            "counters": dict(getattr(odom, "counters", {})),
            "reasons": sorted({s.reason.split(":")[0][:80] for s in steps if s.reason})}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--work", default="/tmp/bench_odometry_gate")
    p.add_argument("--feeds", nargs="*", help="subset of the feeds (default: all)")
    p.add_argument("--seeds", nargs="*", type=int, help="subset of the HELD_OUT seeds (default: all)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="configuration overrides, e.g. odometry.strategy=every_frame")
    args = p.parse_args()
    work = Path(args.work)
    config = Config().with_overrides(dict(a.split("=", 1) for a in args.set))
    registrar = make_registrar(config)
    summary = {"config": config.odometry.model_dump(), "frames": args.frames, "sequences": {}}
    for k, (seed, style, flat) in enumerate(HELD_OUT):
        if args.seeds and seed not in args.seeds:
            continue
        seq_dir = work / "kitti" / "sequences" / f"{k:02d}"
        if not (seq_dir / "times.txt").exists() or len(list((seq_dir / "velodyne").glob("*.bin"))) != args.frames:
            generate_sequence(work / "kitti", frames=args.frames, seed=seed, sequence=f"{k:02d}", sensor="hdl64",
                              style=style, flat_ground=flat, progress=False)
        seq = KittiSequence(seq_dir)
        label = f"seed {seed} ({style}{', flat' if flat else ''})"
        for name, idx in feed_indices(len(seq), seed).items():
            if args.feeds and name not in args.feeds:
                continue
            t0 = time.perf_counter()
            r = run_feed(seq, idx, registrar, config, work / "out" / f"{k:02d}" / name.replace(" ", "_"))
            summary["sequences"].setdefault(label, {})[name] = r
            print(f"{label} | {name:17s} | frames {r['frames']:3d} | accepted bad steps {r['accepted_bad_steps']} "
                  f"| worst ok {r['worst_ok_m']:.3f} m / {r['worst_ok_deg']:.3f} deg | {r['status_counts']} | "
                  f"drift {r['drift_t_pct']:.2f} % / {r['drift_r_deg_per_100m']:.2f} deg/100m "
                  f"({r['drift_lengths_m'][0]}-{r['drift_lengths_m'][-1]} m) | ATE {r['ate_m']:.3f} m | "
                  f"{r['mean_ms']:.0f} ms/frame (p95 {r['p95_ms']:.0f}) | {r['counters']} | "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
            for b in r["bad"]:
                print(f"    BAD frame {b['frame']} from {b['from']}: {b['err_m']:.2f} m / {b['err_deg']:.2f} deg "
                      f"({b['reason']})", flush=True)
            for reason in r["reasons"]:
                print(f"    reason: {reason}", flush=True)
    out_name = "summary.json" if not (args.seeds or args.feeds) else "summary_partial.json"
    (work / out_name).write_text(json.dumps(summary, indent=1, default=float) + "\n", encoding="utf-8")
    print(f"wrote {work / out_name}")


if __name__ == "__main__":
    main()
