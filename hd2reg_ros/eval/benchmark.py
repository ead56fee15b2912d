"""``hd2reg benchmark``: ours against the peers on the same data in one run, written to docs/BENCHMARKS.md.

Data: held-out synthetic sequences (seeds never used for training or validation) as odometry (every frame and
every 5th frame) and as KITTI-protocol pairs (~10 m apart), plus the real scans in ../shared/data/real when present
(the Velodyne pair against its small_gicp reference; KITTI 00 frames 0-1 against the KITTI poses, loose).
Methods: HD2Reg (ours), Open3D FPFH + RANSAC + ICP (the project's ``fpfh`` backend), KISS-ICP and small_gicp.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from ..config import Config
from ..data.kitti import KittiSequence
from ..data.synthetic.world import generate_sequence
from ..geometry.se3 import invert, rre_deg, rte_m
from ..odometry import Odometry, run_sequence
from ..registration.factory import make_registrar
from ..registration.preprocess import clean_cloud
from .odometry_report import write_odometry_outputs
from .pair_protocol import kitti_protocol_pairs, registrar_function, run_pair_protocol, summarise_pairs
from .peers import KissIcpOdometry, SmallGicpOdometry, run_frame_odometry, small_gicp_pair

# (seed, style, flat ground); never in training (100-159) or validation (900-903).
HELD_OUT = ((990, "urban", False), (991, "suburban", True))  # odometry and pairs
HELD_OUT_PAIRS = ((992, "urban", False), (993, "suburban", False), (994, "road", False),
                  (995, "urban", True))  # pairs only: more pairs make the RR figure finer than 1/17
OURS, OURS_REFINED = "HD2Reg (paper: SVD)", "HD2Reg + GICP (default)"
ALL_PAIRS = "all held-out"
REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo", encoding="utf-8"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return (f"{cpu}, {os.cpu_count()} cores visible, torch {torch.__version__} ({torch.get_num_threads()} threads), "
            f"Python {platform.python_version()}, no GPU used")


def _fmt(v, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


class Benchmark:
    def __init__(self, work: Path, checkpoint: str | None, frames: int, max_pairs: int, progress: bool,
                 pair_frames: int = 200):
        self.work, self.frames, self.max_pairs, self.progress = Path(work), frames, max_pairs, progress
        self.pair_frames = pair_frames
        base = Config()
        ours = {"registration.backend": "hd2reg"}
        if checkpoint:
            ours["hd2reg.checkpoint"] = checkpoint
        self.configs = {OURS: base.with_overrides({**ours, "hd2reg.refine": "none"}),
                        OURS_REFINED: base.with_overrides({**ours, "hd2reg.refine": "gicp"}),
                        "FPFH+RANSAC+ICP": base.with_overrides({"registration.backend": "fpfh"})}
        self.registrars = {name: make_registrar(c) for name, c in self.configs.items()}
        # The refined variant shares the network with the plain one (one model in memory, same weights).
        plain, refined = self.registrars[OURS], self.registrars[OURS_REFINED]
        refined.model, refined.model_config = plain.model, plain.model_config
        self.odometry_rows: list[dict] = []
        self.pair_rows: list[dict] = []
        self._pair_results: dict[str, list] = {}  # method -> PairRows over every sequence, for the total row
        self.real_rows: list[dict] = []

    def sequences(self, pairs_only: bool = False) -> list[tuple[str, Path]]:
        """Generate (once) and list the held-out sequences: odometry ones, or the pair-only ones."""
        recipes, frames, first = (HELD_OUT_PAIRS, self.pair_frames, len(HELD_OUT)) if pairs_only else \
            (HELD_OUT, self.frames, 0)
        out = []
        for k, (seed, style, flat) in enumerate(recipes, start=first):
            seq = self.work / "kitti" / "sequences" / f"{k:02d}"
            if not (seq / "times.txt").exists() or len(list((seq / "velodyne").glob("*.bin"))) != frames:
                generate_sequence(self.work / "kitti", frames=frames, seed=seed, sequence=f"{k:02d}",
                                  sensor="hdl64", style=style, flat_ground=flat, progress=self.progress)
            out.append((f"seed {seed} {style}{' flat' if flat else ''}", seq))
        return out

    def odometry(self, label: str, seq_dir: Path, step: int) -> None:
        seq = KittiSequence(seq_dir)
        idx = list(range(0, len(seq), step))
        gt = seq.poses_lidar[idx]
        gt = invert(gt[0]) @ gt

        def frames():
            for i in idx:
                yield int(seq.times_ns[i]), seq.scan(i)[0]

        methods = {name: None for name in self.configs} | {"KISS-ICP": KissIcpOdometry,
                                                             "small_gicp": SmallGicpOdometry}
        for name, peer in methods.items():
            slug = "".join(ch if ch.isalnum() else "_" for ch in name.lower()).strip("_")
            out = self.work / "odometry" / seq_dir.name / f"{slug}_step{step}"
            if peer is None:
                config = self.configs[name].with_overrides({"odometry.step": step})
                run = run_sequence(Odometry(self.registrars[name], config), frames(), total=len(idx),
                                   progress=self.progress)
                stamps, poses, ms = run.stamps_ns, run.poses, run.frame_ms
                status = run.status_counts()
                if len(run.kept) != len(idx):
                    gt_used = invert(gt[run.kept[0]]) @ gt[run.kept]
                else:
                    gt_used = gt
            else:
                stamps, poses, ms = run_frame_odometry(peer(), frames())
                status, gt_used = {}, gt
            m = write_odometry_outputs(out, stamps, poses, gt_used, seq.Tr, ms, extra={"backend": name})
            self.odometry_rows.append({"sequence": label, "step": step, "method": name, **m,
                                       "status": ", ".join(f"{k} {v}" for k, v in sorted(status.items()))})

    def pairs(self, label: str, seq_dir: Path) -> None:
        seq = KittiSequence(seq_dir)
        clouds, pairs = kitti_protocol_pairs(seq, self.max_pairs)
        functions = {name: registrar_function(r) for name, r in self.registrars.items()}
        functions["small_gicp (from identity)"] = lambda s, t: (small_gicp_pair(s, t), True, "")
        for name, fn in functions.items():
            rows, m = run_pair_protocol(fn, clouds, seq.poses_lidar, pairs, progress=self.progress)
            self.pair_rows.append({"sequence": label, "method": name, **m})
            self._pair_results.setdefault(name, []).extend(rows)

    def pair_totals(self) -> None:
        """One row per method over the pairs of every held-out sequence."""
        for name, rows in self._pair_results.items():
            self.pair_rows.append({"sequence": ALL_PAIRS, "method": name, **summarise_pairs(rows)})

    def real(self) -> None:
        cases = []
        vp = REAL / "velodyne_pair"
        if vp.is_dir():
            from ..data.cloud_io import read_points

            cases.append(("Velodyne pair (small_gicp reference)", read_points(vp / "251371071.pcd")[0],
                          read_points(vp / "251370668.pcd")[0],
                          np.loadtxt(vp / "small_gicp_variant" / "T_target_source.txt")))
        k0 = REAL / "kitti00_frames0-1"
        if k0.is_dir():
            seq = KittiSequence(k0)
            cases.append(("KITTI 00 frames 1->0 (poses, ~0.2 m loose)", seq.scan(1)[0], seq.scan(0)[0],
                          invert(seq.poses_lidar[0]) @ seq.poses_lidar[1]))
        functions = {name: registrar_function(r) for name, r in self.registrars.items()}
        functions["small_gicp (from identity)"] = lambda s, t: (small_gicp_pair(s, t), True, "")
        for label, src, tgt, T_ref in cases:
            src, tgt = (clean_cloud(x, Config().preprocess).xyz for x in (src, tgt))
            for name, fn in functions.items():
                t0 = time.perf_counter()
                T, ok, reason = fn(src, tgt)
                ms = (time.perf_counter() - t0) * 1e3
                self.real_rows.append({"case": label, "method": name, "rre_deg": rre_deg(T, T_ref),
                                       "rte_m": rte_m(T, T_ref), "ms": ms, "success": ok, "reason": reason})

    def markdown(self, command: str) -> str:
        lines = ["# Benchmarks", "", f"Generated by `{command}` on {time.strftime('%Y-%m-%d')}.", "",
                 f"Machine: {machine()}.", "",
                 "Synthetic sequences are held out (seeds 990-995 are used neither for training, 100-159, nor "
                 "for validation, 900-903), 10 Hz HDL-64-like scans; 990/991 serve odometry and pairs, 992-995 "
                 f"({self.pair_frames} frames each) pairs only. Drift is the KITTI devkit's translational error "
                 "(segments as listed: 100-800 m, or 10-80 m when a sequence is shorter than 100 m), in the "
                 "camera-0 convention like KITTI. Times are per frame / per pair on this machine.", "",
                 f"{OURS}: the paper's pipeline, global RANSAC on F^H keypoints then local F^L matching and a "
                 f"weighted SVD. {OURS_REFINED}: the same plus small_gicp GICP from that result "
                 "(`hd2reg.refine: gicp`, the configuration default).", "",
                 "## Odometry", "",
                 "| sequence | step | method | drift % | rot. drift deg/100 m | segments m | ATE m | ms/frame | "
                 "frame status |", "|---|---|---|---|---|---|---|---|---|"]
        for r in self.odometry_rows:
            seg = r.get("drift_lengths_m") or []
            seg = f"{seg[0]}-{seg[-1]}" if len(seg) > 1 else (str(seg[0]) if seg else "n/a")
            lines.append(f"| {r['sequence']} | {r['step']} | {r['method']} | {_fmt(r.get('drift_t_pct'), '.2f')} | "
                         f"{_fmt(r.get('drift_r_deg_per_100m'), '.3f')} | {seg} | {_fmt(r.get('ate_m'), '.3f')} | "
                         f"{_fmt(r.get('mean_ms'), '.0f')} | {r.get('status', '')} |")
        lines += ["", "## KITTI-protocol pairs (~10 m apart)", "",
                  "| sequence | method | pairs | RR | RRE mean deg | RTE mean m | RRE median | RTE median | ms/pair | "
                  "reported failures |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in self.pair_rows:
            lines.append(f"| {r['sequence']} | {r['method']} | {r['pairs']} | {_fmt(r['rr'], '.3f')} | "
                         f"{_fmt(r['rre_deg_mean'], '.3f')} | {_fmt(r['rte_m_mean'], '.3f')} | "
                         f"{_fmt(r['rre_deg_median'], '.3f')} | {_fmt(r['rte_m_median'], '.3f')} | "
                         f"{_fmt(r['mean_ms'], '.0f')} | {r['failures_reported']} |")
        lines += ["", "RR: RRE < 5 deg and RTE < 2 m; a reported failure counts as a miss. Means/medians over the "
                      "successful pairs.", ""]
        if self.real_rows:
            lines += ["## Real scans (../shared/data/real)", "", "| case | method | RRE deg | RTE m | ms | success |",
                      "|---|---|---|---|---|---|"]
            for r in self.real_rows:
                lines.append(f"| {r['case']} | {r['method']} | {r['rre_deg']:.3f} | {r['rte_m']:.3f} | "
                             f"{r['ms']:.0f} | {r['success']}{' (' + r['reason'] + ')' if r['reason'] else ''} |")
            lines.append("")
        return "\n".join(lines)


def render(results_json: str | Path, out_md: str | Path, command: str) -> Path:
    """Rewrite the markdown from a finished run's ``benchmark.json`` (no recomputation)."""
    data = json.loads(Path(results_json).read_text(encoding="utf-8"))
    bench = Benchmark.__new__(Benchmark)
    bench.odometry_rows, bench.pair_rows, bench.real_rows = data["odometry"], data["pairs"], data["real"]
    bench.pair_frames = data.get("pair_frames", 200)
    out_md = Path(out_md)
    out_md.write_text(bench.markdown(command) + "\n", encoding="utf-8")
    return out_md


def run_benchmark(out_md: str | Path, work: str | Path, checkpoint: str | None = None, frames: int = 100,
                  max_pairs: int = 0, steps: tuple[int, ...] = (1, 5), progress: bool = True,
                  command: str = "hd2reg benchmark", pair_frames: int = 200) -> Path:
    bench = Benchmark(Path(work), checkpoint, frames, max_pairs, progress, pair_frames)
    for label, seq in bench.sequences():
        for step in steps:
            bench.odometry(label, seq, step)
        bench.pairs(label, seq)
    for label, seq in bench.sequences(pairs_only=True):
        bench.pairs(label, seq)
    bench.pair_totals()
    bench.real()
    out_md = Path(out_md)
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text(bench.markdown(command) + "\n", encoding="utf-8")
    with open(Path(work) / "benchmark.json", "w", encoding="utf-8") as f:
        json.dump({"pair_frames": bench.pair_frames, "odometry": bench.odometry_rows, "pairs": bench.pair_rows,
                   "real": bench.real_rows}, f, indent=2, default=str)
    return out_md
