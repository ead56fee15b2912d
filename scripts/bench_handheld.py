#!/usr/bin/env python3
"""Hand-held odometry (issue 15): walks with the sensor in hand (``hd2reg synth --motion handheld``: 0.8-1.8 m/s,
looking around in fast turns of up to 60 deg off the path, swaying by up to 8 deg) through held-out worlds, tracked
by the odometry under the default (vehicle) motion bounds and under ``config/handheld.yaml``, beside KISS-ICP on
the same frames in the same run.

Seeds 984-987 belong to no training or validation set (``config/train_*.yaml``: 100-159, 900-903) nor to the other
benchmarks (980-983 ``bench_sensors.py``, 990-995 ``hd2reg benchmark``); the style follows the seed (984 campus,
985 urban, 986 suburban, 987 campus).

    .venv/bin/python scripts/bench_handheld.py [--sensors avia mid360 vlp16] [--seeds 984 985 986]
        [--frames 200] [--motion-distortion] [--checkpoint P] [--work results/handheld]
        [--methods config/handheld.yaml ...] [--before results/x.json --before-label L]
        [--json results/handheld.json] [--md docs/HANDHELD.md]

Per run: KITTI-devkit drift over the walk's segments, ATE, mean per-frame RPE, "bad" steps (published as measured
yet > 0.5 m or 2 deg off the ground truth between the frame and its anchor), frames per status/path, registrar
calls and ms per frame.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hd2reg_ros.eval.report_files import add_report_arguments, measure_or_load, read_json, write_page

ROOT = Path(__file__).resolve().parents[1]
STYLES = {984: "campus", 985: "urban", 986: "suburban", 987: "campus"}


def sequence(work: Path, sensor: str, seed: int, frames: int, distortion: bool) -> Path:
    from hd2reg_ros.data.synthetic.world import generate_sequence

    name = f"{sensor}_{seed}{'_distorted' if distortion else ''}"
    seq_dir = work / "kitti" / "sequences" / name
    if not (seq_dir / "times.txt").exists() or len((seq_dir / "times.txt").read_text().split()) != frames:
        generate_sequence(work / "kitti", frames=frames, seed=seed, sequence=name, sensor=sensor,
                          style=STYLES.get(seed, "campus"), motion="handheld", motion_distortion=distortion,
                          progress=False)
    return seq_dir


def run_ours(seq, config, registrar) -> dict:
    from hd2reg_ros.eval.benchmark import CountingRegistrar
    from hd2reg_ros.eval.odometry_feeds import bad_steps
    from hd2reg_ros.odometry.factory import make_odometry
    from hd2reg_ros.odometry.odometry import run_sequence

    counting = CountingRegistrar(registrar)
    frames = ((int(seq.times_ns[i]), seq.scan(i)[0], seq.point_times_ns(i)) for i in range(len(seq)))
    odom = make_odometry(counting, config)
    try:
        run = run_sequence(odom, frames, total=len(seq), progress=False)
    finally:
        odom.close()
    used = np.arange(len(seq))[run.kept]
    bad = bad_steps(run.stamps_ns, run.poses, seq.poses_lidar, used, run.statuses, run.anchors_ns)
    return {"stamps": run.stamps_ns, "poses": run.poses, "ms": run.frame_ms, "used": used, "bad": len(bad),
            "calls": counting.calls, "status": run.status_counts(with_path=True)}


def run_kiss(seq) -> dict:
    from hd2reg_ros.eval.odometry_feeds import bad_steps
    from hd2reg_ros.eval.peers import KissIcpOdometry, run_frame_odometry

    stamps, poses, ms = run_frame_odometry(KissIcpOdometry(), ((int(seq.times_ns[i]), seq.scan(i)[0])
                                                               for i in range(len(seq))))
    used = np.arange(len(seq))
    return {"stamps": stamps, "poses": poses, "ms": ms, "used": used, "calls": None, "status": {},
            "bad": len(bad_steps(stamps, poses, seq.poses_lidar, used))}


def run(args) -> dict:
    from tqdm import tqdm

    from hd2reg_ros.config import Config, load_config
    from hd2reg_ros.data.kitti import KittiSequence
    from hd2reg_ros.eval.odometry_report import write_odometry_outputs
    from hd2reg_ros.geometry.se3 import invert
    from hd2reg_ros.registration.factory import make_registrar

    work = Path(args.work)
    overrides = dict(kv.split("=", 1) for kv in args.set)
    if args.checkpoint:
        overrides["hd2reg.checkpoint"] = args.checkpoint
    configs = {"vehicle bounds (defaults)": Config().with_overrides(overrides),
               "config/handheld.yaml": load_config(ROOT / "config" / "handheld.yaml").with_overrides(overrides)}
    registrar = make_registrar(configs["config/handheld.yaml"])  # the registrar keys are the same in both
    out: dict = {"seeds": args.seeds, "frames": args.frames, "motion_distortion": args.motion_distortion,
                 "checkpoint": args.checkpoint, "set": args.set, "rows": []}
    cases = [(sensor, seed) for sensor in args.sensors for seed in args.seeds]
    for sensor, seed in tqdm(cases, desc="hand-held walks", unit="walk"):
        seq = KittiSequence(sequence(work, sensor, seed, args.frames, args.motion_distortion))
        methods = {name: (lambda c=c: run_ours(seq, c, registrar)) for name, c in configs.items()}
        methods["KISS-ICP"] = lambda: run_kiss(seq)
        if args.methods:
            methods = {name: fn for name, fn in methods.items() if name in args.methods}
        for name, fn in methods.items():
            r = fn()
            gt = invert(seq.poses_lidar[r["used"][0]]) @ seq.poses_lidar[r["used"]]
            slug = "".join(ch if ch.isalnum() else "_" for ch in name.lower()).strip("_")
            m = write_odometry_outputs(work / "out" / f"{sensor}_{seed}" / slug, r["stamps"], r["poses"], gt, None,
                                       r["ms"], extra={"backend": name})
            row = {"sensor": sensor, "seed": seed, "style": STYLES.get(seed, "campus"), "method": name,
                   "frames": len(seq), "posed": len(r["used"]), "bad_steps": r["bad"], "registrar_calls": r["calls"],
                   "status": r["status"], **{k: m.get(k) for k in ("drift_t_pct", "drift_r_deg_per_100m", "ate_m",
                                                                    "rpe_t_m", "rpe_r_deg", "length_m", "mean_ms")}}
            out["rows"].append(row)
            print(json.dumps(row), flush=True)
    return out


def with_before(out: dict, before: dict | None, label: str) -> dict:
    """``out`` with the rows of an earlier run (``--before``) added, their method named with ``label``."""
    if not before:
        return out
    rows = [{**r, "method": f"{r['method']}, {label}"} for r in before["rows"]]
    return {**out, "rows": sorted(out["rows"] + rows, key=lambda r: (r["sensor"], r["seed"]))}


def markdown(out: dict, command: str) -> str:
    from hd2reg_ros.eval.benchmark import machine

    fmt = (lambda v, f: f.format(v) if v is not None else "-")
    lines = ["# Hand-held odometry, measured", "", f"Generated by `{command}` on {machine()}.", "",
             f"Walks of {out['frames']} frames (10 Hz) with the sensor in hand through held-out worlds (seeds "
             f"{', '.join(map(str, out['seeds']))}; no training or validation set uses them)"
             + (", recorded with motion distortion (per-point times; the odometry deskews)"
                if out["motion_distortion"] else ", scans without motion distortion")
             + (f", HD2Reg model `{out['checkpoint']}`" if out["checkpoint"] else ", the default HD2Reg model")
             + ". *bad*: steps published as measured yet > 0.5 m or 2 deg off the ground truth; status: frames per "
             "status/path (`ok/track`: the local map, `ok/register`: the registrar, `bridged/predict`: the motion "
             "model's prediction).", "",
             "| sensor | seed (style) | method | drift % | drift deg/100 m | ATE m | RPE deg/frame | bad | "
             "registrar calls | ms/frame | status |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in out["rows"]:
        status = ", ".join(f"{k} {v}" for k, v in sorted(r["status"].items())) or "-"
        lines.append(f"| {r['sensor']} | {r['seed']} ({r['style']}) | {r['method']} | "
                     f"{fmt(r['drift_t_pct'], '{:.2f}')} | {fmt(r['drift_r_deg_per_100m'], '{:.2f}')} | "
                     f"{fmt(r['ate_m'], '{:.3f}')} | {fmt(r['rpe_r_deg'], '{:.2f}')} | {r['bad_steps']} | "
                     f"{fmt(r['registrar_calls'], '{}')} | {fmt(r['mean_ms'], '{:.0f}')} | {status} |")
    lines += ["", "Means per method over the walks:", "", "| method | drift % | ATE m | bad | registrar calls | "
              "ms/frame |", "|---|---|---|---|---|---|"]
    for name in dict.fromkeys(r["method"] for r in out["rows"]):
        rows = [r for r in out["rows"] if r["method"] == name]
        mean = (lambda k: float(np.mean([r[k] for r in rows if r[k] is not None]))
                if any(r[k] is not None for r in rows) else None)
        lines.append(f"| {name} | {fmt(mean('drift_t_pct'), '{:.2f}')} | {fmt(mean('ate_m'), '{:.3f}')} | "
                     f"{sum(r['bad_steps'] for r in rows)} | {fmt(mean('registrar_calls'), '{:.1f}')} | "
                     f"{fmt(mean('mean_ms'), '{:.0f}')} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sensors", nargs="*", default=["avia", "mid360", "vlp16"])
    p.add_argument("--seeds", type=int, nargs="*", default=[984, 985, 986])
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--motion-distortion", action="store_true", help="walks recorded with per-point times")
    p.add_argument("--checkpoint", default="", help="HD2Reg model (default: the shipped one)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides of both configurations")
    p.add_argument("--work", default="results/handheld")
    p.add_argument("--methods", nargs="*", default=[], help="run only these methods (names as in the table)")
    p.add_argument("--before", default="", help="an earlier --json on the same walks whose rows join the table")
    p.add_argument("--before-label", default="before", help="what --before measured")
    add_report_arguments(p, "docs/HANDHELD.md")
    args = p.parse_args()
    out = measure_or_load(args, run)
    page = with_before(out, read_json(args.before), args.before_label)
    write_page(args, "scripts/bench_handheld.py", lambda command: markdown(page, command), out)


if __name__ == "__main__":
    main()
