"""Registration across sensors: HD2Reg beside Open3D FPFH + RANSAC + ICP on held-out worlds of every synthetic
sensor, under the protocol that fits the sensor.

- spinning sensors (``hdl64``, ``vlp32``, ``vlp16``, ``os1_64``, ...): KITTI-protocol pairs (~10 m apart along a
  drive); the #15 target is RR 100 % and >= 90 % of the pairs within 0.2 m / 0.5 deg for 16 and 32 beams.
- Livox-style sensors (``avia``, ``mid360``): the Livox protocol of :mod:`hd2reg_ros.eval.sensor_pairs` (2-7 m,
  turned up to 60 deg, >= 30 % overlap); the #15 target is RR >= 95 % with FPFH + RANSAC as the reference to beat.

Seeds default to 980-983, used by no training or validation set (``config/train_*.yaml``: 100-159, 900-903)
nor by ``hd2reg benchmark`` (990-995). Both methods register the same pairs in the same run, alternating pair by
pair, with the configuration defaults (``--set`` overrides both, e.g. ``fpfh.ransac_max_iterations=1000000``).

    .venv/bin/python scripts/bench_sensors.py [--sensors vlp16 vlp32 avia mid360] [--seeds 980 981 982]
        [--pairs 8] [--checkpoint '' runs/x/best.pt ...] [--skip-fpfh] [--json results/sensors.json]
        [--md docs/SENSORS.md]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from hd2reg_ros.eval.report_files import add_report_arguments, measure_or_load, read_json, write_page

LIVOX_PATTERNS = ("rosette", "oscillating")
PRECISE_DEG, PRECISE_M = 0.5, 0.2


def sensor_pairs(sensor: str, seed: int, pairs: int, frames: int, preprocess) -> list:
    """The held-out pairs of one sensor and seed (world style drawn from the seed)."""
    from hd2reg_ros.data.synthetic.scene import STYLES
    from hd2reg_ros.data.synthetic.sensor import get_sensor
    from hd2reg_ros.data.synthetic.world import SyntheticWorld
    from hd2reg_ros.eval.sensor_pairs import drive_pairs, turned_pairs

    rng = np.random.default_rng([seed, 15])
    style = STYLES[seed % len(STYLES)]  # 980 urban, 981 suburban, 982 road, 983 campus
    world = SyntheticWorld(seed, style, sensor, flat_ground=False, length_m=SyntheticWorld.length_for_frames(frames))
    poses, _ = world.trajectory(frames, rng)
    if get_sensor(sensor).pattern in LIVOX_PATTERNS:
        return turned_pairs(world, poses, rng, preprocess, pairs)
    return drive_pairs(world, poses, rng, preprocess, max_pairs=pairs)


def summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["success"] and r["rre_deg"] < 5.0 and r["rte_m"] < 2.0]
    precise = [r for r in ok if r["rre_deg"] < PRECISE_DEG and r["rte_m"] < PRECISE_M]
    n = max(len(rows), 1)
    return {"pairs": len(rows), "rr": len(ok) / n, "precise": len(precise) / n,
            "reported_failures": sum(not r["success"] for r in rows),
            "wrong_accepted": sum(r["success"] and not (r["rre_deg"] < 5.0 and r["rte_m"] < 2.0) for r in rows),
            "rre_deg_mean": float(np.mean([r["rre_deg"] for r in ok])) if ok else None,
            "rte_m_mean": float(np.mean([r["rte_m"] for r in ok])) if ok else None,
            "ms_mean": float(np.mean([r["ms"] for r in rows])) if rows else None}


def run(args) -> dict:
    from tqdm import tqdm

    from hd2reg_ros.config import Config
    from hd2reg_ros.geometry.se3 import rre_deg, rte_m
    from hd2reg_ros.model.packaged import DEFAULT_MODEL
    from hd2reg_ros.registration.fpfh import FpfhRegistrar
    from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar

    config = Config().with_overrides(dict(kv.split("=", 1) for kv in args.set))
    checkpoints = args.checkpoint or [""]
    methods = {}
    pipeline = "HD2Reg + GICP" if config.hd2reg.refine == "gicp" else "HD2Reg (paper: SVD)"
    for ckpt in checkpoints:  # one HD2Reg row per model; a label when several are compared
        label = "" if len(checkpoints) == 1 else f" [{ckpt or 'default: ' + DEFAULT_MODEL}]"
        methods[f"{pipeline}{label}"] = HD2RegRegistrar(config.with_overrides({"hd2reg.checkpoint": ckpt}))
    if not args.skip_fpfh:
        methods["FPFH + RANSAC + ICP"] = FpfhRegistrar(config)
    out: dict = {"seeds": args.seeds, "set": args.set, "sensors": {}}
    for sensor in args.sensors:
        cases = []
        for seed in args.seeds:
            cases += sensor_pairs(sensor, seed, args.pairs, args.frames, config.preprocess)
        rows: dict[str, list[dict]] = {name: [] for name in methods}
        for case in tqdm(cases, desc=sensor, unit="pair"):
            for name, reg in methods.items():  # alternating: the machine's noise falls on both
                t0 = time.perf_counter()
                r = reg.register(case.source, case.target)
                ms = (time.perf_counter() - t0) * 1e3
                rows[name].append({"pair": case.label, "distance_m": case.distance_m, "angle_deg": case.angle_deg,
                                   "overlap": case.overlap, "success": bool(r.success), "reason": r.reason,
                                   "rre_deg": rre_deg(r.T_target_source, case.T_target_source),
                                   "rte_m": rte_m(r.T_target_source, case.T_target_source), "ms": ms,
                                   "evidence": r.evidence, "T": r.T_target_source.tolist(),
                                   "T_gt": case.T_target_source.tolist()})
        out["sensors"][sensor] = {
            "protocol": "Livox (2-7 m, turned <= 60 deg, overlap >= 0.3)"
            if any(c.label.count("turned") for c in cases) else "KITTI (~10 m along the drive)",
            "points_per_cloud": float(np.mean([len(c.source) for c in cases])) if cases else 0.0,
            "distance_m": [float(min(c.distance_m for c in cases)), float(max(c.distance_m for c in cases))]
            if cases else [],
            "angle_deg_max": float(max(c.angle_deg for c in cases)) if cases else 0.0,
            "overlap_min": float(min(c.overlap for c in cases)) if cases else 0.0,
            "methods": {name: {"summary": summary(r), "rows": r} for name, r in rows.items()}}
        print(json.dumps({sensor: {k: v["summary"] for k, v in out["sensors"][sensor]["methods"].items()}}),
              flush=True)
    return out


def markdown(out: dict, command: str, before: dict | None = None, before_label: str = "") -> str:
    """The table of a run; with ``before`` (another run on the same pairs, e.g. the previous defaults through
    ``--set``) its RR and precise rates beside them."""
    from hd2reg_ros.eval.benchmark import machine

    lines = ["# Registration across sensors, measured", "",
             f"Generated by `{command}` on {machine()}.", "",
             f"Held-out worlds (seeds {', '.join(map(str, out['seeds']))}; no training or validation set uses them), "
             "one world per seed and sensor, the two methods on the same pairs in the same run with the "
             "configuration defaults" + (f" and `--set {' '.join(out['set'])}`" if out["set"] else "") + ". "
             f"RR: a result reported as a success with RRE < 5 deg and RTE < 2 m; precise: RRE < {PRECISE_DEG} deg "
             f"and RTE < {PRECISE_M} m; wrong accepted: a success outside RR (the acceptance test's miss).", "",
             *([f"*before*: the same pairs with {before_label or '`--set ' + ' '.join(before['set']) + '`'}.", ""]
               if before else []),
             "| sensor | protocol | pairs | points/cloud | method | RR | precise | "
             + ("RR before | precise before | " if before else "")
             + "reported failures | wrong accepted | RRE deg | RTE m | ms/pair |",
             "|---|---|---|---|---|---|---|" + ("---|---|" if before else "") + "---|---|---|---|---|"]
    for sensor, block in out["sensors"].items():
        for name, m in block["methods"].items():
            s = m["summary"]
            fmt = (lambda v, f: f.format(v) if v is not None else "-")
            was = ""
            if before:
                b = before["sensors"].get(sensor, {}).get("methods", {}).get(name, {}).get("summary")
                was = f"{b['rr']:.3f} | {b['precise']:.3f} | " if b else "- | - | "
            lines.append(f"| {sensor} | {block['protocol']} | {s['pairs']} | {block['points_per_cloud'] / 1000:.1f}k | "
                         f"{name} | {s['rr']:.3f} | {s['precise']:.3f} | {was}{s['reported_failures']} | "
                         f"{s['wrong_accepted']} | {fmt(s['rre_deg_mean'], '{:.3f}')} | "
                         f"{fmt(s['rte_m_mean'], '{:.3f}')} | {fmt(s['ms_mean'], '{:.0f}')} |")
    lines += ["", "Pair ranges: " + "; ".join(
        f"{sensor} {b['distance_m'][0]:.1f}-{b['distance_m'][1]:.1f} m, up to {b['angle_deg_max']:.0f} deg, "
        f"overlap >= {b['overlap_min']:.2f}" for sensor, b in out["sensors"].items() if b["distance_m"]) + ".", ""]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sensors", nargs="*", default=["vlp16", "vlp32", "avia", "mid360"])
    p.add_argument("--seeds", type=int, nargs="*", default=[980, 981, 982, 983])
    p.add_argument("--pairs", type=int, default=8, help="pairs per seed and sensor")
    p.add_argument("--frames", type=int, default=120, help="frames of each held-out drive")
    p.add_argument("--checkpoint", nargs="*", default=[],
                   help="models: checkpoint files, '' for the shipped one; one HD2Reg row each (default: the shipped one)")
    p.add_argument("--skip-fpfh", action="store_true", help="HD2Reg rows only (model selection on dev seeds)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="configuration overrides")
    add_report_arguments(p, "docs/SENSORS.md")
    p.add_argument("--before", default="", help="an earlier --json on the same pairs to show beside this one")
    p.add_argument("--before-label", default="", help="what --before measured (default: its --set)")
    args = p.parse_args()
    out = measure_or_load(args, run)
    write_page(args, "scripts/bench_sensors.py",
               lambda command: markdown(out, command, read_json(args.before), args.before_label), out)


if __name__ == "__main__":
    main()
