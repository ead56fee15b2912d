#!/usr/bin/env python3
"""Soak test of ``register_node``: lock-step clouds for N minutes, the node's RSS sampled, printed, plotted.

    .venv/bin/python scripts/soak_node.py --minutes 30 --out results/soak
    .venv/bin/python scripts/soak_node.py --minutes 8 --backend fpfh -p node.diagnostics_period_sec:=2.0

Spawns the node like ``hd2reg replay --spawn-node`` and the DDS tests do (random ROS_DOMAIN_ID, localhost
discovery, ROS_LOG_DIR and the node's output under OUT), in offline mode (reliable, keep-all input). The clouds are
a synthetic sequence (``hd2reg synth`` + ``hd2reg bag``, cached under --work) or --bag, played forward and back
(ping-pong, so the motion stays continuous) with header stamps re-written to keep increasing; each cloud is sent
when the node has answered the previous one (or after --frame-timeout). Every --sample-sec the node's VmRSS
(/proc/PID/status) is sampled. Prints the series and a summary: RSS after warm-up (--warmup-clouds answered) vs
the end, as +-% (the target: within 10 %), both resting (window minimum) and in-frame peak (window maximum) of
equal windows, since RSS swings within each frame; the run's highest sample against the first window's peak
(reported: a maximum over the whole run); and the slope in MB per 100 clouds. Writes OUT/soak.json and
OUT/soak_rss.png. ``--summarise OUT/soak.json`` recomputes the summary and the plot of a finished run.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def prepare_clouds(args) -> tuple[list[bytes], int]:
    """The raw CDR clouds of the sequence and its frame period [ns]."""
    from hd2reg_ros.cli import main as hd2reg
    from hd2reg_ros.data.bag import cdr_header_stamp_ns, iter_raw
    from hd2reg_ros.data.sequence_source import open_sequence

    bag = Path(args.bag) if args.bag else Path(args.work) / f"bag_{args.sensor}_{args.frames}_s{args.seed}"
    if not args.bag and not bag.exists():
        kitti = Path(args.work) / f"kitti_{args.sensor}_{args.frames}_s{args.seed}"
        if not kitti.exists():
            assert hd2reg(["synth", str(kitti), "--frames", str(args.frames), "--seed", str(args.seed),
                           "--sensor", args.sensor, "--quiet"]) == 0
        assert hd2reg(["bag", str(kitti / "sequences" / "00"), str(bag), "--storage", "mcap"]) == 0
    source = open_sequence(bag, None)
    clouds = [bytes(data) for _, data, _ in iter_raw(bag, source.topic)]
    stamps = np.array([cdr_header_stamp_ns(c) for c in clouds], dtype=np.int64)
    period = int(np.median(np.diff(stamps))) if len(stamps) > 1 else 100_000_000
    return clouds, period


def restamp(cdr: bytes, stamp_ns: int) -> bytes:
    """The same message with header.stamp = stamp_ns (bytes 4..12 after the CDR encapsulation)."""
    from hd2reg_ros.data.bag import _PLAIN_CDR

    order = _PLAIN_CDR[struct.unpack_from(">H", cdr, 0)[0]]
    out = bytearray(cdr)
    struct.pack_into(f"{order}iI", out, 4, *divmod(int(stamp_ns), 1_000_000_000))
    return bytes(out)


def ping_pong(n: int):
    """0, 1, ..., n-1, n-2, ..., 1, 0, 1, ... forever."""
    order = list(range(n)) + list(range(n - 2, 0, -1)) if n > 1 else [0]
    while True:
        yield from order


def summarise(series: list[dict], warmup_clouds: int, window: int = 12) -> dict:
    """RSS after warm-up vs the end. Within a frame RSS swings (the frame's buffers, then malloc_trim), so
    consecutive samples are grouped in windows of ``window`` samples: the window minimum is the resting RSS,
    the maximum the in-frame peak; the first full window after warm-up is compared with the last one."""
    after = [s for s in series if s["answered"] >= warmup_clouds and np.isfinite(s["rss_mb"])]
    if len(after) < 2:
        return {"warmup_clouds": warmup_clouds, "samples_after_warmup": len(after)}
    window = max(1, min(window, len(after) // 2))
    first, last = after[:window], after[-window:]
    lo0, hi0 = min(s["rss_mb"] for s in first), max(s["rss_mb"] for s in first)
    lo1, hi1 = min(s["rss_mb"] for s in last), max(s["rss_mb"] for s in last)
    peak = max(s["rss_mb"] for s in after)
    x = np.array([s["answered"] for s in after], dtype=float)
    y = np.array([s["rss_mb"] for s in after])
    slope = float(np.polyfit(x, y, 1)[0] * 100) if np.ptp(x) > 0 else 0.0
    pct = lambda a, b: round((b - a) / a * 100, 2)  # noqa: E731
    return {"warmup_clouds": warmup_clouds, "samples_after_warmup": len(after), "window_samples": window,
            "at_clouds": first[0]["answered"], "end_clouds": last[-1]["answered"],
            "rest_after_warmup_mb": round(lo0, 1), "rest_end_mb": round(lo1, 1), "rest_change_pct": pct(lo0, lo1),
            "peak_after_warmup_mb": round(hi0, 1), "peak_end_mb": round(hi1, 1), "peak_change_pct": pct(hi0, hi1),
            "max_after_warmup_mb": round(peak, 1), "max_change_pct": pct(hi0, peak),
            "slope_mb_per_100_clouds": round(slope, 2),
            # Equal windows at both ends: the run's single highest sample is a maximum over every window against
            # one over the first, which grows with the run's length even when nothing does (reported, not judged).
            "within_10pct": bool(abs(pct(lo0, lo1)) <= 10 and abs(pct(hi0, hi1)) <= 10)}


def plot(series: list[dict], summary: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot([s["answered"] for s in series], [s["rss_mb"] for s in series], ".-", ms=3)
    if "peak_after_warmup_mb" in summary:
        for key, colour, label in (("rest_after_warmup_mb", "b", "resting RSS after warm-up"),
                                   ("peak_after_warmup_mb", "r", "in-frame peak after warm-up")):
            ax.axhspan(summary[key] * 0.9, summary[key] * 1.1, color=colour, alpha=0.08, label=f"{label} +-10 %")
        ax.axvline(summary["at_clouds"], color="g", ls=":", lw=1)
        ax.legend(loc="lower right", fontsize=8)
    ax.set_xlabel("clouds answered")
    ax.set_ylabel("register_node RSS [MB]")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="how long to publish")
    ap.add_argument("--out", default="results/soak", help="soak.json, soak_rss.png, register_node.log")
    ap.add_argument("--work", default="results/soak_data", help="cache of the synthetic sequence and bag")
    ap.add_argument("--bag", default=None, help="play this bag's clouds instead of a synthetic sequence")
    ap.add_argument("--frames", type=int, default=50, help="frames of the synthetic sequence (looped)")
    ap.add_argument("--sensor", default="hdl64", help="a preset of hd2reg_ros.data.synthetic.sensor")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--backend", choices=["hd2reg", "fpfh"], default="hd2reg")
    ap.add_argument("--params-file", default=str(REPO / "config" / "register_node.yaml"))
    ap.add_argument("-p", dest="params", action="append", default=[], metavar="KEY:=VALUE",
                    help="extra node parameter (repeatable)")
    ap.add_argument("--node-exe", default=str(Path(sys.executable).parent / "register_node"),
                    help="the node's executable (e.g. another build, to compare)")
    ap.add_argument("--sample-sec", type=float, default=5.0, help="RSS sampling period")
    ap.add_argument("--warmup-clouds", type=int, default=300,
                    help="RSS reference: the first sample after this (the local map fills over the first passes)")
    ap.add_argument("--dds-profile", default=str(REPO / "config" / "fastdds_large_clouds.xml"),
                    help="Fast DDS profile for both ends ('' = the defaults)")
    ap.add_argument("--frame-timeout", type=float, default=60.0, help="seconds to wait for one answer")
    ap.add_argument("--summarise", default=None, metavar="SOAK_JSON", help="only re-summarise a finished run")
    args = ap.parse_args(argv)

    if args.summarise:
        path = Path(args.summarise)
        data = json.loads(path.read_text())
        summary = {**data["summary"], **summarise(data["series"], args.warmup_clouds)}
        for stale in ("rss_after_warmup_mb", "rss_end_mb", "rss_peak_after_warmup_mb", "change_pct"):
            summary.pop(stale, None)
        path.write_text(json.dumps({**data, "summary": summary}, indent=1))
        plot(data["series"], summary, path.with_name("soak_rss.png"),
             f"register_node ({summary.get('backend')}) RSS, lock-step soak, after warm-up -> end: resting "
             f"{summary.get('rest_change_pct', 'n/a')} %, peak {summary.get('peak_change_pct', 'n/a')} %")
        print(json.dumps(summary, indent=1))
        return 0 if summary.get("within_10pct") else 1

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    clouds, period = prepare_clouds(args)
    print(f"{len(clouds)} clouds ({len(clouds[0]) / 2 ** 20:.1f} MB each), period {period / 1e6:.0f} ms, "
          f"ping-pong, lock-step, {args.minutes:g} min", flush=True)

    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(1, 200)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_LOG_DIR=str((out / "ros_log").resolve()))
    if args.dds_profile:
        # Reliable 2 MB clouds over Fast DDS's default transports stall on fragment retransmissions (heartbeat
        # period): the node then answers ~1 cloud/s with 3 s latency peaks, a DDS figure, not the node's.
        env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(Path(args.dds_profile).resolve()))
    keys = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR", "FASTRTPS_DEFAULT_PROFILES_FILE")
    os.environ.update({k: env[k] for k in keys if k in env})
    topic = "soak_points"
    cmd = [args.node_exe, "--ros-args"]
    if args.params_file:
        cmd += ["--params-file", args.params_file]
    for p in ["node.offline:=true", "node.base_frame:=''", f"node.input_topic:={topic}",
              f"registration.backend:={args.backend}", *args.params]:
        cmd += ["-p", p]
    log_path = out / "register_node.log"
    with open(log_path, "wb") as log:
        node = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    from hd2reg_ros.ros.register_node import rss_mb
    from hd2reg_ros.ros.replay import stop_node
    from nav_msgs.msg import Odometry as OdometryMsg
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    series: list[dict] = []
    answered: set[int] = set()
    diag: dict[str, str] = {}
    stop = threading.Event()
    t0 = time.monotonic()

    def sample() -> None:
        while not stop.wait(args.sample_sec):
            s = {"t_s": round(time.monotonic() - t0, 1), "answered": len(answered), "rss_mb": rss_mb(node.pid)}
            series.append(s)
            print(f"t={s['t_s']:7.1f} s  clouds={s['answered']:5d}  rss={s['rss_mb']:7.1f} MB", flush=True)

    sent = unanswered = 0
    rclpy.init()
    try:
        client = rclpy.create_node("hd2reg_soak")
        pub = client.create_publisher(PointCloud2, topic, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        client.create_subscription(OdometryMsg, "odom", lambda m: answered.add(
            m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec), 50)
        client.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diag.update(
            {kv.key: kv.value for st in m.status for kv in st.values}), 10)
        deadline = time.monotonic() + 120
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline and node.poll() is None:
            rclpy.spin_once(client, timeout_sec=0.1)
        if pub.get_subscription_count() == 0:
            raise RuntimeError(f"the node did not subscribe; see {log_path}")
        sampler = threading.Thread(target=sample, daemon=True)
        t0 = time.monotonic()
        sampler.start()
        end = t0 + args.minutes * 60
        stamp = 1_700_000_000_000_000_000
        for i in ping_pong(len(clouds)):
            if time.monotonic() >= end or node.poll() is not None:
                break
            stamp += period
            pub.publish(restamp(clouds[i], stamp))
            sent += 1
            limit = time.monotonic() + args.frame_timeout
            while stamp not in answered and time.monotonic() < limit:
                rclpy.spin_once(client, timeout_sec=0.05)
            unanswered += stamp not in answered
        spin_until = time.monotonic() + 2.5  # one more diagnostics message
        while time.monotonic() < spin_until:
            rclpy.spin_once(client, timeout_sec=0.05)
        stop.set()
        sampler.join()
        series.append({"t_s": round(time.monotonic() - t0, 1), "answered": len(answered),
                       "rss_mb": rss_mb(node.pid)})
        client.destroy_node()
    finally:
        stop.set()
        rclpy.try_shutdown()
        stop_node(node, timeout=15)

    summary = summarise(series, args.warmup_clouds)
    summary.update(clouds_sent=sent, unanswered=unanswered, minutes=round((series[-1]["t_s"] if series else 0) / 60, 2),
                   backend=args.backend, node_exit_code=node.returncode,
                   node_diagnostics={k: diag.get(k) for k in ("processing_ms", "latency_ms_mean", "latency_ms_max",
                                                              "queue_peak", "dropped", "rejected", "resets",
                                                              "rss_mb") if k in diag})
    (out / "soak.json").write_text(json.dumps({"summary": summary, "series": series, "command": cmd}, indent=1))
    plot(series, summary, out / "soak_rss.png",
         f"register_node ({args.backend}) RSS, lock-step soak, after warm-up -> end: resting "
         f"{summary.get('rest_change_pct', 'n/a')} %, peak {summary.get('peak_change_pct', 'n/a')} %")
    print(json.dumps(summary, indent=1))
    print(f"wrote {(out / 'soak.json').resolve()} and {(out / 'soak_rss.png').resolve()}")
    return 0 if summary.get("within_10pct") and not unanswered else 1


if __name__ == "__main__":
    sys.exit(main())
