"""Measure the HD2Reg registration: the settings that have a default to choose, and where the time goes.

1. ``--sweep``: KITTI-protocol pairs (~10 m apart) of the held-out benchmark sequences (seeds 990/991, the same ones
   ``hd2reg benchmark`` uses) for each keypoint count x RANSAC implementation: RR, mean/median RRE and RTE, time
   per pair and the time of the global stage alone.
2. ``--odometry``: time per frame of consecutive-frame odometry with and without the per-frame encoder reuse
   (``norm: cloud_instance`` lets a frame be encoded once; the stacked ``instance`` norm cannot), with the stage
   breakdown. The reuse is a timing question, so the same weights run with both norms.
3. ``--stages``: the stage breakdown of no-init pairs (the same held-out KITTI-protocol pairs; HD2Reg and Open3D
   FPFH + RANSAC + ICP alternating pair by pair in the same run), every_frame odometry ms/frame, and
   ``hd2reg register SRC TGT`` from the shell (wall time and peak RSS of the process). ``--stages-json`` keeps
   the numbers; ``--before OLD.json`` puts an earlier run (e.g. the previous commit, same machine) beside them in
   ``--md``.

    .venv/bin/python scripts/bench_registration.py --sweep --odometry [--checkpoint P] [--max-pairs 40]
    .venv/bin/python scripts/bench_registration.py --stages --stages-json results/stages.json \
        [--before results/stages_before.json] --md docs/PERFORMANCE.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def held_out_sequences(work: Path, frames: int) -> list[Path]:
    from hd2reg_ros.data.synthetic.world import generate_sequence
    from hd2reg_ros.eval.benchmark import HELD_OUT

    out = []
    for k, (seed, style, flat) in enumerate(HELD_OUT):
        seq = work / "kitti" / "sequences" / f"{k:02d}"
        if not (seq / "times.txt").exists() or len(list((seq / "velodyne").glob("*.bin"))) != frames:
            generate_sequence(work / "kitti", frames=frames, seed=seed, sequence=f"{k:02d}", sensor="hdl64",
                              style=style, flat_ground=flat)
        out.append(seq)
    return out


def sweep(sequences: list[Path], checkpoint: str, keypoints: list[int], ransacs: list[str], max_pairs: int,
          seeds: int, overrides: dict | None = None) -> list:
    from hd2reg_ros.config import Config
    from hd2reg_ros.data.kitti import KittiSequence
    from hd2reg_ros.eval.pair_protocol import kitti_pair_indices
    from hd2reg_ros.eval.registration_metrics import kitti_registration_summary, pair_errors
    from hd2reg_ros.geometry.se3 import invert
    from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar
    from hd2reg_ros.registration.preprocess import clean_cloud

    base = HD2RegRegistrar(Config().with_overrides({"hd2reg.checkpoint": checkpoint}))
    # Network outputs do not depend on the matching settings: compute them once per pair.
    cases = []
    for seq_dir in sequences:
        seq = KittiSequence(seq_dir)
        cam = seq.Tr @ seq.poses_lidar @ invert(seq.Tr)
        for i, j in kitti_pair_indices(cam[:, :3, 3])[:max_pairs]:
            clouds = [clean_cloud(seq.scan(k)[0], Config().preprocess).xyz for k in (j, i)]
            t0 = time.perf_counter()  # a pair's network time includes preparing both frames (pyramid, encoder)
            src, tgt = (base.prepare(c) for c in clouds)
            fs, ft, _ = base.features(src, tgt)
            net_ms = (time.perf_counter() - t0) * 1e3
            cases.append((src.points, tgt.points, fs, ft, invert(seq.poses_lidar[i]) @ seq.poses_lidar[j], net_ms))
    rows = []
    for ransac in ransacs:
        for k in keypoints:
            rre, rte, ms, global_ms = [], [], [], []
            # Keypoint sampling and RANSAC are random: every pair is registered under several seeds.
            for seed, (src, tgt, fs, ft, T_gt, net_ms) in ((r, c) for r in range(seeds) for c in cases):
                # The GICP stage is off unless --set turns it on: the sweep judges the global/local matching.
                reg = HD2RegRegistrar(Config().with_overrides({"hd2reg.refine": "none", **(overrides or {}),
                                                               "hd2reg.keypoints": k,
                                                               "hd2reg.ransac": ransac, "registration.seed": seed}),
                                      model_config=base.model_config)
                t0 = time.perf_counter()
                r = reg.register_features(src, tgt, fs, ft)
                ms.append(net_ms + (time.perf_counter() - t0) * 1e3)
                global_ms.append(r.timings_ms.get("global", float("nan")))
                e = pair_errors(r.T_target_source, T_gt)
                rre.append(e[0] if r.success else np.inf)
                rte.append(e[1] if r.success else np.inf)
            summary = kitti_registration_summary(np.array(rre), np.array(rte))
            rows.append({"ransac": ransac, "keypoints": k, **summary, "trials": summary["pairs"],
                         "pairs": len(cases), "seeds": seeds,
                         "ms_per_pair": float(np.mean(ms)), "global_ms": float(np.mean(global_ms))})
            print(json.dumps(rows[-1]))
    return rows


def odometry_timing(sequence: Path, checkpoint: str, frames: int) -> list:
    from hd2reg_ros.config import Config
    from hd2reg_ros.data.kitti import KittiSequence
    from hd2reg_ros.model.checkpoint import load_checkpoint, model_from_checkpoint
    from hd2reg_ros.odometry import Odometry
    from hd2reg_ros.model.packaged import resolve_checkpoint
    from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar

    seq = KittiSequence(sequence)
    scans = [(int(seq.times_ns[i]), seq.scan(i)[0]) for i in range(frames)]
    rows = []
    for norm in ("instance", "cloud_instance"):
        data = load_checkpoint(resolve_checkpoint(checkpoint))  # the norms hold no weights: any norm loads
        data["model_config"] = {**data["model_config"], "norm": norm}
        model, mc = model_from_checkpoint(data, "cpu")
        odo = Odometry(HD2RegRegistrar(Config(), model=model, model_config=mc), Config())
        ms, stages = [], {}
        for stamp, xyz in scans:
            step = odo.add(stamp, xyz)
            ms.append(step.processing_ms)
            if step.result is not None:
                for k, v in step.result.timings_ms.items():
                    stages.setdefault(k, []).append(v)
        row = {"norm": norm, "encoder_reused": model.encoder_is_per_cloud, "frames": frames,
               "ms_per_frame_median": float(np.median(ms[1:])), "ms_per_frame_mean": float(np.mean(ms[1:])),
               "stages_ms_median": {k: round(float(np.median(v)), 1) for k, v in stages.items()}}
        rows.append(row)
        print(json.dumps(row))
    return rows


PAIR_STAGES = ("prepare", "pyramid", "encoder", "network", "normals", "matching", "global", "local", "refine",
               "acceptance")


def _stats(values: list[float]) -> dict:
    v = np.asarray(values, dtype=float)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p95": float(np.percentile(v, 95))}


def stages(sequences: list[Path], checkpoint: str, max_pairs: int, odometry_frames: int,
           overrides: dict | None = None) -> dict:
    """Stage breakdown of no-init pairs (HD2Reg beside FPFH), every_frame odometry, the shell command (``checkpoint``
    and ``overrides`` apply to all three; the shell command reads the run's configuration from a YAML file,
    ``--config``)."""
    import resource
    import subprocess

    from hd2reg_ros.config import Config
    from hd2reg_ros.data.kitti import KittiSequence
    from hd2reg_ros.eval.pair_protocol import kitti_protocol_pairs
    from hd2reg_ros.eval.registration_metrics import kitti_registration_summary, pair_errors
    from hd2reg_ros.geometry.se3 import invert
    from hd2reg_ros.odometry import make_odometry
    from hd2reg_ros.registration.fpfh import FpfhRegistrar
    from hd2reg_ros.registration.hd2reg_registrar import HD2RegRegistrar

    config = Config().with_overrides({**({"hd2reg.checkpoint": checkpoint} if checkpoint else {}),
                                      **(overrides or {})})
    methods = {"HD2Reg + GICP": HD2RegRegistrar(config), "FPFH + RANSAC + ICP": FpfhRegistrar(config)}
    cases = []
    for seq_dir in sequences:
        seq = KittiSequence(seq_dir)
        clouds, pairs = kitti_protocol_pairs(seq, max_pairs)
        cases += [(clouds[j], clouds[i], invert(seq.poses_lidar[i]) @ seq.poses_lidar[j]) for i, j in pairs]
    for reg in methods.values():  # lazy initialisation (torch, Open3D) is start-up, not a pair's time
        reg.register(cases[0][0], cases[0][1])
    runs = {name: {"wall": [], "stages": {}, "rre": [], "rte": []} for name in methods}
    for src, tgt, T_gt in cases:
        for name, reg in methods.items():  # alternating: the machine's noise falls on both
            t0 = time.perf_counter()
            r = reg.register(src, tgt)
            runs[name]["wall"].append((time.perf_counter() - t0) * 1e3)
            for k, v in r.timings_ms.items():
                runs[name]["stages"].setdefault(k, []).append(v)
            rre, rte = pair_errors(r.T_target_source, T_gt)
            runs[name]["rre"].append(rre if r.success else np.inf)
            runs[name]["rte"].append(rte if r.success else np.inf)
    out = {"revision": revision(), "pairs": len(cases), "points_per_cloud": float(np.mean([len(c[0]) for c in cases])),
           "device": str(methods["HD2Reg + GICP"].device), "methods": {}}
    for name, run in runs.items():
        summary = kitti_registration_summary(np.array(run["rre"]), np.array(run["rte"]))
        out["methods"][name] = {"wall_ms": _stats(run["wall"]), "rr": summary["rr"],
                                "rre_deg_mean": summary["rre_deg_mean"], "rte_m_mean": summary["rte_m_mean"],
                                "stages_ms_mean": {k: float(np.mean(v)) for k, v in run["stages"].items()}}
        print(json.dumps({name: out["methods"][name]}), flush=True)
    # every_frame odometry on the first held-out sequence
    seq = KittiSequence(sequences[0])
    odom = make_odometry(methods["HD2Reg + GICP"], config.with_overrides({"odometry.strategy": "every_frame"}))
    ms = []
    for i in range(min(odometry_frames, len(seq))):
        step = odom.add(int(seq.times_ns[i]), seq.scan(i)[0])
        if i:
            ms.append(step.processing_ms)
    odom.close()
    out["every_frame_ms"] = _stats(ms)
    out["every_frame_frames"] = len(ms)
    print(json.dumps({"every_frame_ms": out["every_frame_ms"]}), flush=True)
    # The shell command on one pair (its own process: start-up, model loading, registration, output).
    i, j = kitti_pair_indices_first(seq)
    exe = str(Path(sys.executable).parent / "hd2reg")
    command = [exe, "register", str(seq.scan_paths[j]), str(seq.scan_paths[i])]
    if overrides or checkpoint:  # the run's validated configuration, as the command's YAML
        import tempfile

        import yaml

        with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
            yaml.safe_dump(config.model_dump(), f)
        command += ["--config", f.name]
    walls, rss = [], []
    for _ in range(3):
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        t0 = time.perf_counter()
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
        walls.append(time.perf_counter() - t0)
        rss.append(max(before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024.0)
    out["cli_register_s"] = _stats(walls)
    out["cli_peak_rss_mb"] = float(max(rss))
    print(json.dumps({"cli_register_s": out["cli_register_s"], "cli_peak_rss_mb": out["cli_peak_rss_mb"]}))
    return out


def revision() -> str:
    """The code measured: this checkout's commit, '+changes' when the package or config differ from it."""
    import subprocess

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True).stdout.strip()

    rev = git("rev-parse", "--short", "HEAD") or "unknown"
    return rev + ("+changes" if git("status", "--porcelain", "--untracked-files=no", "--", "hd2reg_ros", "config")
                  else "")


def kitti_pair_indices_first(seq) -> tuple[int, int]:
    """The first KITTI-protocol pair (target i, source j) of a sequence."""
    from hd2reg_ros.eval.pair_protocol import kitti_pair_indices
    from hd2reg_ros.geometry.se3 import invert

    cam = seq.Tr @ seq.poses_lidar @ invert(seq.Tr)
    return kitti_pair_indices(cam[:, :3, 3])[0]


def stages_markdown(now: dict, before: dict | None) -> list[str]:
    """The stage table (mean ms per pair), with an earlier run beside it when given."""
    runs = [(f"before ({before.get('revision', '?')})", before), (f"now ({now.get('revision', '?')})", now)] \
        if before else [(f"now ({now.get('revision', '?')})", now)]
    name = "HD2Reg + GICP"
    lines = [f"## No-init pairs: where the time goes ({now['pairs']} KITTI-protocol pairs of the held-out "
             f"sequences, ~{now['points_per_cloud'] / 1000:.0f}k points per cleaned cloud)", "",
             "Mean ms per pair; a pair prepares both of its clouds (prepare = voxelise, pyramid, encoder are per "
             "cloud, summed). HD2Reg and FPFH alternate pair by pair in the same run."
             + (" The `before` column is this script's `--stages-json` run just before, in a checkout of that "
                "revision (`git worktree add /tmp/before REV`, this script copied in, `PYTHONPATH=/tmp/before`): "
                "compare the columns through the FPFH row, timed in each run." if before else ""), "",
             "| stage | " + " | ".join(label for label, _ in runs) + " |", "|---|" + "---|" * len(runs)]
    for stage in PAIR_STAGES:
        cells = []
        for _, run in runs:
            v = run["methods"][name]["stages_ms_mean"].get(stage)
            cells.append(f"{v:.0f}" if v is not None else "-")
        lines.append(f"| {stage} | " + " | ".join(cells) + " |")
    for metric, key, fmt in (("**wall per pair, mean**", "mean", "{:.0f}"), ("wall per pair, p95", "p95", "{:.0f}")):
        lines.append(f"| {metric} | " + " | ".join(fmt.format(run["methods"][name]["wall_ms"][key])
                                                     for _, run in runs) + " |")
    fp = "FPFH + RANSAC + ICP"
    lines.append("| FPFH + RANSAC + ICP wall, mean (same run) | " +
                 " | ".join(f"{run['methods'][fp]['wall_ms']['mean']:.0f}" for _, run in runs) + " |")
    lines.append("| HD2Reg / FPFH time | " + " | ".join(
        f"{run['methods'][name]['wall_ms']['mean'] / run['methods'][fp]['wall_ms']['mean']:.2f}" for _, run in runs)
        + " |")
    lines.append("| RR HD2Reg / FPFH | " + " | ".join(
        f"{run['methods'][name]['rr']:.3f} / {run['methods'][fp]['rr']:.3f}" for _, run in runs) + " |")
    lines.append("| RRE deg / RTE m, HD2Reg mean | " + " | ".join(
        f"{run['methods'][name]['rre_deg_mean']:.3f} / {run['methods'][name]['rte_m_mean']:.3f}" for _, run in runs)
        + " |")
    lines.append("| every_frame odometry ms/frame, mean | " + " | ".join(
        f"{run['every_frame_ms']['mean']:.0f}" for _, run in runs) + " |")
    lines.append("| `hd2reg register SRC TGT` wall s, median of 3 | " + " | ".join(
        f"{run['cli_register_s']['median']:.2f}" for _, run in runs) + " |")
    lines.append("| `hd2reg register` peak RSS MB | " + " | ".join(
        f"{run['cli_peak_rss_mb']:.0f}" for _, run in runs) + " |")
    lines += ["", "RR: RRE < 5 deg and RTE < 2 m. Stage keys are `RegistrationResult.timings_ms`: matching (keypoint "
              "sampling and F^H nearest neighbours) is part of global (matching + coarse RANSAC); normals holds "
              "the clouds' surfaces (normals, and since e795f57 the GICP covariances of the same small_gicp pass, "
              "which refine held before); '-' where that run did not time the stage.", ""]
    return lines


def markdown(out: dict, command: str) -> str:
    """The rows as the tables of docs/REGISTRATION_SETTINGS.md."""
    from hd2reg_ros.eval.benchmark import machine

    lines = ["# HD2Reg registration " + ("performance" if out.get("stages") else "settings") + ", measured", "",
             f"Generated by `{command}` on {machine(out.get('stages', {}).get('device', 'cpu'))}.", ""]
    if out.get("stages"):
        lines += stages_markdown(out["stages"], out.get("stages_before"))
    if out.get("sweep"):
        r0 = out["sweep"][0]
        lines += [f"## Keypoints x coarse RANSAC ({r0['pairs']} KITTI-protocol pairs of the held-out sequences x "
                  f"{r0['seeds']} registration seeds)", "",
                  "The SVD-last pipeline (`hd2reg.refine: none` unless `--set` says otherwise).", "",
                  "| RANSAC | keypoints | RR | RRE mean deg | RTE mean m | RRE median | RTE median | ms/pair | "
                  "global stage ms |", "|---|---|---|---|---|---|---|---|---|"]
        for r in out["sweep"]:
            lines.append(f"| {r['ransac']} | {r['keypoints']} | {r['rr']:.3f} | {r['rre_deg_mean']:.3f} | "
                         f"{r['rte_m_mean']:.3f} | {r['rre_deg_median']:.3f} | {r['rte_m_median']:.3f} | "
                         f"{r['ms_per_pair']:.0f} | {r['global_ms']:.0f} |")
        lines += ["", "RR: RRE < 5 deg and RTE < 2 m. ms/pair includes the network (computed once per pair and "
                  "shared by the settings).", ""]
    if out.get("odometry"):
        lines += ["## Odometry: per-frame encoder reuse", "",
                  "| norm | encoder reused | frames | ms/frame median | stages (median ms) |", "|---|---|---|---|---|"]
        for r in out["odometry"]:
            stages = ", ".join(f"{k} {v}" for k, v in r["stages_ms_median"].items())
            lines.append(f"| {r['norm']} | {r['encoder_reused']} | {r['frames']} | "
                         f"{r['ms_per_frame_median']:.0f} | {stages} |")
        lines += ["", "ms/frame is the wall time of `Odometry.add` per frame. The stage times of a pair count the "
                  "preparation (voxelise, pyramid, encoder) of both of its frames, although with reuse the previous "
                  "frame's was done one call earlier; 'network' is what ran for the pair itself.", ""]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="", help="model (default: the shipped one)")
    p.add_argument("--work", default=str(ROOT / "results" / "benchmark"), help="held-out sequences live here")
    p.add_argument("--frames", type=int, default=100, help="frames of each held-out sequence")
    p.add_argument("--sweep", action="store_true")
    p.add_argument("--keypoints", type=int, nargs="*", default=[250, 500, 1000, 2000])
    p.add_argument("--ransac", nargs="*", default=["numpy", "open3d"])
    p.add_argument("--max-pairs", type=int, default=40, help="pairs per sequence")
    p.add_argument("--seeds", type=int, default=5, help="registration seeds per pair in the sweep")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="configuration overrides of the sweep, e.g. hd2reg.ransac_confidence=0.999999")
    p.add_argument("--odometry", action="store_true")
    p.add_argument("--odometry-frames", type=int, default=20)
    p.add_argument("--stages", action="store_true")
    p.add_argument("--stages-json", default="", help="write the --stages numbers here")
    p.add_argument("--before", default="", help="an earlier --stages-json to show beside this run")
    p.add_argument("--from-json", default="", help="render --md from this --stages-json instead of measuring")
    p.add_argument("--out", default="", help="write all rows as JSON here")
    p.add_argument("--md", default="", help="write the tables as markdown here, e.g. docs/REGISTRATION_SETTINGS.md")
    args = p.parse_args()
    import torch

    print(f"torch threads {torch.get_num_threads()}")
    sequences = held_out_sequences(Path(args.work), args.frames)
    out = {}
    if args.sweep:
        out["sweep"] = sweep(sequences, args.checkpoint, args.keypoints, args.ransac, args.max_pairs, args.seeds,
                             dict(kv.split("=", 1) for kv in args.set))
    if args.odometry:
        out["odometry"] = odometry_timing(sequences[0], args.checkpoint, args.odometry_frames)
    if args.from_json:
        out["stages"] = json.loads(Path(args.from_json).read_text())
    elif args.stages:
        out["stages"] = stages(sequences, args.checkpoint, args.max_pairs, args.odometry_frames,
                               dict(kv.split("=", 1) for kv in args.set))
        out["stages"]["command"] = "python scripts/bench_registration.py " + " ".join(sys.argv[1:])
        if args.stages_json and not args.from_json:
            Path(args.stages_json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.stages_json).write_text(json.dumps(out["stages"], indent=1))
    if out.get("stages") and args.before:
        out["stages_before"] = json.loads(Path(args.before).read_text())
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    if args.md:
        command = out.get("stages", {}).get("command") or \
            "python scripts/bench_registration.py " + " ".join(sys.argv[1:])
        Path(args.md).write_text(markdown(out, command) + kept_history(Path(args.md)))


HISTORY_HEADING = "## Earlier runs"


def kept_history(md: Path) -> str:
    """The hand-written ``## Earlier runs`` section of an existing --md file (from its heading to the end), so
    that regenerating the tables keeps the record of earlier measurements; '' when there is none."""
    text = md.read_text() if md.exists() else ""
    at = text.find(HISTORY_HEADING)
    return "" if at < 0 else "\n" + text[at:]


if __name__ == "__main__":
    main()
