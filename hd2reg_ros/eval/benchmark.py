"""``hd2reg benchmark``: ours against the peers on the same data in one run, written to docs/BENCHMARKS.md.

Data: held-out synthetic sequences (seeds never used for training or validation) as odometry (every frame and
every 5th frame) and as KITTI-protocol pairs (~10 m apart), plus, when a folder of real scans is given
(``--real-data``), its cases: ``velodyne_pair/`` (two .pcd scans and a small_gicp reference transform) and
``kitti00_frames0-1/`` (a KITTI-layout sequence, scored against its poses, loose).
Methods: HD2Reg (ours), Open3D FPFH + RANSAC + ICP (the project's ``fpfh`` backend), KISS-ICP and small_gicp.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import Config
from ..data.json_strict import dumps_strict
from ..data.kitti import KittiSequence
from ..data.synthetic.world import generate_sequence
from ..geometry.se3 import invert, rre_deg, rte_m
from ..odometry import make_odometry, run_sequence
from ..registration.factory import make_registrar
from ..registration.hd2reg_registrar import HD2RegRegistrar
from ..registration.preprocess import clean_cloud
from .frame_record import write_frames_csv
from .odometry_feeds import bad_steps, feed_indices
from .odometry_report import write_odometry_outputs
from .pair_protocol import kitti_protocol_pairs, registrar_function, run_pair_protocol, summarise_pairs
from .peers import KissIcpOdometry, SmallGicpOdometry, run_frame_odometry, small_gicp_pair

# (seed, style, flat ground); never in training (100-159) or validation (900-903).
HELD_OUT = ((990, "urban", False), (991, "suburban", True))  # odometry and pairs
HELD_OUT_PAIRS = ((992, "urban", False), (993, "suburban", False), (994, "road", False),
                  (995, "urban", True))  # pairs only: more pairs make the RR figure finer than 1/17
# A world that moves and is not flat (``hd2reg synth --traffic --terrain rough --vegetation dense --vibration``):
# (seed, style, sensor), odometry (every frame, every 5th) and pairs, the default strategy beside the peers.
HELD_OUT_DYNAMIC = ((996, "urban", "hdl64"), (997, "suburban", "vlp32"), (998, "road", "vlp16"))
DYNAMIC_WORLD = dict(traffic=True, terrain="rough", vegetation="dense", vibration=True)
DYNAMIC_FEEDS = ("every frame", "every 5th")
ALL_DYNAMIC_PAIRS = "all traffic+relief pairs"
OURS, OURS_REFINED = "HD2Reg (paper: SVD)", "HD2Reg + GICP (default)"
HD2REG_METHODS = (OURS, OURS_REFINED)  # the rows that depend on the model (--hd2reg-only)
FPFH = "FPFH+RANSAC+ICP"
PEERS = {"KISS-ICP": KissIcpOdometry, "small_gicp": SmallGicpOdometry}
ODOMETRY_FEEDS = ("every frame", "every 5th", "drops + 2 s hole")


class CountingRegistrar:
    """A registrar that counts its registrations (the benchmark's "registrar calls" column)."""

    def __init__(self, registrar):
        self.registrar, self.calls = registrar, 0

    def prepare(self, xyz: np.ndarray):
        return self.registrar.prepare(xyz)

    def register_prepared(self, source, target, initial_guess: np.ndarray | None = None):
        self.calls += 1
        return self.registrar.register_prepared(source, target, initial_guess)
ALL_PAIRS = "all held-out"


def machine(device: str = "cpu") -> str:
    """The machine in one line; ``device``: where the model ran (a CUDA device is named)."""
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo", encoding="utf-8"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    gpu = f"GPU {torch.cuda.get_device_name(0)} ({device} runs)" if device != "cpu" and torch.cuda.is_available() \
        else "no GPU used"
    return (f"{cpu}, {os.cpu_count()} cores visible, torch {torch.__version__} ({torch.get_num_threads()} threads), "
            f"Python {platform.python_version()}, {gpu}")


def _fmt(v, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


@dataclass
class BenchmarkTables:
    """The rows a run produced (what ``benchmark.json`` stores) and their markdown."""

    odometry_rows: list[dict] = field(default_factory=list)
    pair_rows: list[dict] = field(default_factory=list)
    real_rows: list[dict] = field(default_factory=list)
    pair_frames: int = 200

    @classmethod
    def from_json(cls, path: str | Path) -> "BenchmarkTables":
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        return cls(data["odometry"], data["pairs"], data["real"], data.get("pair_frames", 200))

    def to_json(self, path: str | Path) -> None:
        Path(path).write_text(dumps_strict({"pair_frames": self.pair_frames, "odometry": self.odometry_rows,
                                            "pairs": self.pair_rows, "real": self.real_rows}, indent=2, default=str),
                              encoding="utf-8")

    def markdown(self, command: str, acceptance: str = "") -> str:
        """The tables; ``acceptance``: the false-accept / false-reject section of docs/ACCEPTANCE.md, embedded."""
        lines = ["# Benchmarks", "", f"Generated by `{command}` on {time.strftime('%Y-%m-%d')}.", "",
                 f"Machine: {machine()}.", "",
                 "Synthetic sequences are held out (seeds 990-995 are used neither for training, 100-159, nor "
                 "for validation, 900-903), 10 Hz HDL-64-like scans; 990/991 serve odometry and pairs, 992-995 "
                 f"({self.pair_frames} frames each) pairs only. Drift is the KITTI devkit's translational error "
                 "(segments as listed: 100-800 m, or 10-80 m when a sequence is shorter than 100 m), in the "
                 "camera-0 convention like KITTI. Times are per frame / per pair on this machine.", "",
                 "Traffic + relief (seeds 996-998, `hd2reg synth --traffic --terrain rough --vegetation dense "
                 "--vibration`; HDL-64, VLP-32 and VLP-16): moving cars both ways, a lead car, crossing traffic, "
                 "pedestrians and cyclists, terrain with metres of relief, dense vegetation and body vibration; "
                 "the default configuration (`tracked`) beside KISS-ICP and small_gicp on every frame and every "
                 "5th, and the pairs of every method.", "",
                 f"{OURS}: the paper's pipeline, global RANSAC on F^H keypoints then local F^L matching and a "
                 f"weighted SVD. {OURS_REFINED}: the same plus small_gicp GICP from that result "
                 "(`hd2reg.refine: gicp`, the configuration default).", "",
                 "## Odometry", "",
                 "Feeds: every frame (10 Hz), every 5th frame (0.5 s apart) and 30 % of the frames dropped at "
                 "random plus a 2 s hole (hd2reg_ros/eval/odometry_feeds.py). Strategy `tracked` (the default): "
                 "local-map tracking with HD2Reg + GICP at start-up, on rejections and at keyframes; "
                 "`every_frame`: the registrar on every consecutive pair. Bad steps: `ok` poses more than 0.5 m "
                 "or 2 deg off the ground truth from the frame they were measured from (peers: from the previous "
                 "output); *any status*: every published pose (bridged and lost too) against its predecessor's "
                 "true motion. Registrar calls: registrations run (HD2Reg or FPFH). Times: lock-step, one frame after "
                 "the other, the keyframe checks' time included.", "",
                 "| sequence | feed | method | strategy | drift % | rot. drift deg/100 m | segments m | ATE m | "
                 "ms/frame | p95 ms | bad steps | bad steps, any status | registrar calls | frame status |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in self.odometry_rows:
            seg = r.get("drift_lengths_m") or []
            seg = f"{seg[0]}-{seg[-1]}" if len(seg) > 1 else (str(seg[0]) if seg else "n/a")
            calls = r.get("registrar_calls")
            lines.append(f"| {r['sequence']} | {r['feed']} | {r['method']} | {r.get('strategy') or '-'} | "
                         f"{_fmt(r.get('drift_t_pct'), '.2f')} | {_fmt(r.get('drift_r_deg_per_100m'), '.3f')} | "
                         f"{seg} | {_fmt(r.get('ate_m'), '.3f')} | {_fmt(r.get('mean_ms'), '.0f')} | "
                         f"{_fmt(r.get('p95_ms'), '.0f')} | {r.get('bad_steps', 'n/a')} | "
                         f"{r.get('bad_steps_any', 'n/a')} | "
                         f"{'-' if calls is None else calls} | {r.get('status', '')} |")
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
            lines += ["## Real scans", "", "| case | method | RRE deg | RTE m | ms | success |",
                      "|---|---|---|---|---|---|"]
            for r in self.real_rows:
                lines.append(f"| {r['case']} | {r['method']} | {r['rre_deg']:.3f} | {r['rte_m']:.3f} | "
                             f"{r['ms']:.0f} | {r['success']}{' (' + r['reason'] + ')' if r['reason'] else ''} |")
            lines.append("")
        if acceptance:
            lines += ["## Acceptance: false accepts / false rejects", "",
                      "Embedded from [ACCEPTANCE.md](ACCEPTANCE.md) (`scripts/calibrate_acceptance.py`; thresholds, "
                      "closest calls and the real pairs there). On this run's held-out KITTI-protocol pairs above, "
                      "`reported failures` are the right pairs the acceptance rejected.", "", acceptance, ""]
        return "\n".join(lines)


class Benchmark:
    """Runs every method on the held-out data into :class:`BenchmarkTables`."""

    def __init__(self, work: Path, checkpoint: str | None, frames: int, max_pairs: int, progress: bool,
                 pair_frames: int = 200, real_data: str | Path | None = None, hd2reg_only: bool = False,
                 dynamic_frames: int = 200):
        self.work, self.frames, self.max_pairs, self.progress = Path(work), frames, max_pairs, progress
        self.dynamic_frames = dynamic_frames
        self.real_data = Path(real_data) if real_data else None
        self.tables = BenchmarkTables(pair_frames=pair_frames)
        base = Config()
        ours = {"registration.backend": "hd2reg"}
        if checkpoint:
            ours["hd2reg.checkpoint"] = checkpoint
        self.configs = {OURS: base.with_overrides({**ours, "hd2reg.refine": "none"}),
                        OURS_REFINED: base.with_overrides({**ours, "hd2reg.refine": "gicp"}),
                        FPFH: base.with_overrides({"registration.backend": "fpfh"})}
        plain = make_registrar(self.configs[OURS])
        # The refined variant shares the plain one's network (one model loaded, the same weights).
        self.registrars = {OURS: plain,
                           OURS_REFINED: HD2RegRegistrar(self.configs[OURS_REFINED], model=plain.model,
                                                         model_config=plain.model_config),
                           FPFH: make_registrar(self.configs[FPFH])}
        # (registrar, strategy) pairs; peers have no strategy. Tracking with HD2Reg + GICP is the default.
        self.odometry_methods = [(OURS_REFINED, "tracked"), (OURS_REFINED, "every_frame"), (OURS, "every_frame"),
                                 (FPFH, "every_frame"), ("KISS-ICP", ""), ("small_gicp", "")]
        # Judging a model: the peers' rows do not depend on it, so they can be left out (their time is most of
        # the run's).
        self.hd2reg_only = hd2reg_only
        if hd2reg_only:
            self.odometry_methods = [(n, s) for n, s in self.odometry_methods if n in HD2REG_METHODS]
        self._pair_results: dict[tuple[str, str], list] = {}  # (total row, method) -> PairRows, for the totals

    @property
    def pair_frames(self) -> int:
        return self.tables.pair_frames

    def sequences(self, pairs_only: bool = False) -> list[tuple[str, Path, int]]:
        """Generate (once) and list the held-out sequences (label, folder, seed): odometry ones, or the pair-only
        ones."""
        recipes, frames, first = (HELD_OUT_PAIRS, self.pair_frames, len(HELD_OUT)) if pairs_only else \
            (HELD_OUT, self.frames, 0)
        return [(f"seed {seed} {style}{' flat' if flat else ''}",
                 self._sequence(k, frames, seed=seed, sensor="hdl64", style=style, flat_ground=flat), seed)
                for k, (seed, style, flat) in enumerate(recipes, start=first)]

    def dynamic_sequences(self) -> list[tuple[str, Path, int]]:
        """The traffic + rough-terrain sequences (``HELD_OUT_DYNAMIC``), ``dynamic_frames`` each."""
        first = len(HELD_OUT) + len(HELD_OUT_PAIRS)
        return [(f"seed {seed} {style} {sensor} traffic+relief",
                 self._sequence(k, self.dynamic_frames, seed=seed, sensor=sensor, style=style, **DYNAMIC_WORLD),
                 seed)
                for k, (seed, style, sensor) in enumerate(HELD_OUT_DYNAMIC, start=first)]

    def _sequence(self, k: int, frames: int, **world) -> Path:
        seq = self.work / "kitti" / "sequences" / f"{k:02d}"
        if not (seq / "times.txt").exists() or len(list((seq / "velodyne").glob("*.bin"))) != frames:
            generate_sequence(self.work / "kitti", frames=frames, sequence=f"{k:02d}", progress=self.progress,
                              **world)
        return seq

    def odometry(self, label: str, seq_dir: Path, seed: int, feeds: tuple[str, ...] = ODOMETRY_FEEDS,
                 methods: list[tuple[str, str]] | None = None) -> None:
        """Every odometry method (or ``methods``) on every feed of one sequence, one row each."""
        seq = KittiSequence(seq_dir)
        for feed, idx in feed_indices(len(seq), seed).items():
            if feed not in feeds:
                continue

            def frames():
                for i in idx:
                    yield int(seq.times_ns[i]), seq.scan(i)[0]

            for name, strategy in methods or self.odometry_methods:
                slug = "".join(ch if ch.isalnum() else "_" for ch in f"{name} {strategy}".lower()).strip("_")
                out = self.work / "odometry" / seq_dir.name / feed.replace(" ", "_").replace("+", "") / slug
                if strategy:
                    counting = CountingRegistrar(self.registrars[name])
                    config = self.configs[name].with_overrides({"odometry.strategy": strategy})
                    run = run_sequence(make_odometry(counting, config), frames(), total=len(idx),
                                       progress=self.progress)
                    write_frames_csv(out / "frames.csv", run.steps, idx)
                    stamps, poses, ms, frames_used = run.stamps_ns, run.poses, run.frame_ms, np.asarray(idx)[run.kept]
                    status = run.status_counts(with_path=True)
                    bad = bad_steps(stamps, poses, seq.poses_lidar, frames_used, run.statuses, run.anchors_ns)
                    bad_any = bad_steps(stamps, poses, seq.poses_lidar, frames_used)
                    calls = counting.calls
                else:
                    stamps, poses, ms = run_frame_odometry(PEERS[name](), frames())
                    frames_used, status, calls = np.asarray(idx), {}, None
                    bad = bad_any = bad_steps(stamps, poses, seq.poses_lidar, frames_used)
                gt = invert(seq.poses_lidar[frames_used[0]]) @ seq.poses_lidar[frames_used]
                m = write_odometry_outputs(out, stamps, poses, gt, seq.Tr, ms, extra={"backend": name,
                                                                                     "strategy": strategy})
                self.tables.odometry_rows.append({
                    "sequence": label, "feed": feed, "method": name, "strategy": strategy, **m,
                    "p95_ms": float(np.percentile(ms, 95)), "bad_steps": len(bad), "bad_steps_any": len(bad_any),
                    "registrar_calls": calls,
                    "status": ", ".join(f"{k} {v}" for k, v in sorted(status.items()))})

    def pair_functions(self) -> dict:
        """Method name -> ``(source, target) -> (T, ok, reason)`` for the pair and real-scan tables."""
        functions = {name: registrar_function(r) for name, r in self.registrars.items()
                     if not self.hd2reg_only or name in HD2REG_METHODS}
        if not self.hd2reg_only:
            functions["small_gicp (from identity)"] = lambda s, t: (small_gicp_pair(s, t), True, "")
        return functions

    def pairs(self, label: str, seq_dir: Path, total: str = "") -> None:
        """Every pair method on one sequence's KITTI-protocol pairs; ``total``: the total row they count in
        (default ``ALL_PAIRS``)."""
        seq = KittiSequence(seq_dir)
        clouds, pairs = kitti_protocol_pairs(seq, self.max_pairs)
        for name, fn in self.pair_functions().items():
            rows, m = run_pair_protocol(fn, clouds, seq.poses_lidar, pairs, progress=self.progress)
            self.tables.pair_rows.append({"sequence": label, "method": name, **m})
            self._pair_results.setdefault((total or ALL_PAIRS, name), []).extend(rows)

    def pair_totals(self) -> None:
        """One row per method over the pairs of every held-out sequence."""
        for (total, name), rows in self._pair_results.items():
            self.tables.pair_rows.append({"sequence": total, "method": name, **summarise_pairs(rows)})

    def real(self) -> None:
        cases = []
        if self.real_data is None:
            return
        if not self.real_data.is_dir():
            raise FileNotFoundError(f"real-data folder {self.real_data} does not exist")
        vp = self.real_data / "velodyne_pair"
        if vp.is_dir():
            from ..data.cloud_io import read_points

            cases.append(("Velodyne pair (small_gicp reference)", read_points(vp / "251371071.pcd")[0],
                          read_points(vp / "251370668.pcd")[0],
                          np.loadtxt(vp / "small_gicp_variant" / "T_target_source.txt")))
        k0 = self.real_data / "kitti00_frames0-1"
        if k0.is_dir():
            seq = KittiSequence(k0)
            cases.append(("KITTI 00 frames 1->0 (poses, ~0.2 m loose)", seq.scan(1)[0], seq.scan(0)[0],
                          invert(seq.poses_lidar[0]) @ seq.poses_lidar[1]))
        functions = self.pair_functions()
        for label, src, tgt, T_ref in cases:
            src, tgt = (clean_cloud(x, Config().preprocess).xyz for x in (src, tgt))
            for name, fn in functions.items():
                t0 = time.perf_counter()
                T, ok, reason = fn(src, tgt)
                ms = (time.perf_counter() - t0) * 1e3
                self.tables.real_rows.append({"case": label, "method": name, "rre_deg": rre_deg(T, T_ref),
                                       "rte_m": rte_m(T, T_ref), "ms": ms, "success": ok, "reason": reason})

def acceptance_section(docs_dir: str | Path) -> str:
    """The false-accept / false-reject section of ``docs_dir/ACCEPTANCE.md`` without its heading ('' if absent)."""
    path = Path(docs_dir) / "ACCEPTANCE.md"
    if not path.is_file():
        return ""
    text = path.read_text(encoding="utf-8")
    start = text.find("## False accepts / false rejects")
    if start < 0:
        return ""
    body = text[start:].split("\n", 1)[1]
    end = body.find("\n## ")
    return (body if end < 0 else body[:end]).strip()


def render(results_json: str | Path, out_md: str | Path, command: str) -> Path:
    """Rewrite the markdown from a finished run's ``benchmark.json`` (no recomputation)."""
    out_md = Path(out_md)
    tables = BenchmarkTables.from_json(results_json)
    out_md.write_text(tables.markdown(command, acceptance_section(out_md.parent)) + "\n", encoding="utf-8")
    return out_md


def run_benchmark(out_md: str | Path, work: str | Path, checkpoint: str | None = None, frames: int = 100,
                  max_pairs: int = 0, feeds: tuple[str, ...] = ODOMETRY_FEEDS, progress: bool = True,
                  command: str = "hd2reg benchmark", pair_frames: int = 200,
                  real_data: str | Path | None = None, hd2reg_only: bool = False, dynamic_frames: int = 200,
                  parts: tuple[str, ...] = ("static", "dynamic")) -> Path:
    """``parts``: ``static`` (today's held-out worlds and the real scans), ``dynamic`` (traffic + relief: the
    default strategy beside the peers on every frame and every 5th, and the pairs)."""
    bench = Benchmark(Path(work), checkpoint, frames, max_pairs, progress, pair_frames, real_data, hd2reg_only,
                      dynamic_frames)
    if "static" in parts:
        for label, seq, seed in bench.sequences():
            bench.odometry(label, seq, seed, feeds)
            bench.pairs(label, seq)
        for label, seq, _ in bench.sequences(pairs_only=True):
            bench.pairs(label, seq)
    if "dynamic" in parts:
        methods = [(n, s) for n, s in bench.odometry_methods if (n, s) == (OURS_REFINED, "tracked") or not s]
        for label, seq, seed in bench.dynamic_sequences():
            bench.odometry(label, seq, seed, DYNAMIC_FEEDS, methods)
            bench.pairs(label, seq, total=ALL_DYNAMIC_PAIRS)
    bench.pair_totals()
    if "static" in parts:
        bench.real()
    out_md = Path(out_md)
    out_md.parent.mkdir(parents=True, exist_ok=True)
    bench.tables.to_json(Path(work) / "benchmark.json")
    out_md.write_text(bench.tables.markdown(command, acceptance_section(out_md.parent)) + "\n", encoding="utf-8")
    return out_md
