"""``hd2reg replay BAG``: play a bag's clouds over DDS into a running ``register_node`` and record its odometry.

Clouds go out as ROS 2 CDR bytes (``Publisher.publish(bytes)``): a ROS 2 bag's bytes as stored, never
re-serialised; a ROS 1 bag's clouds re-serialised once as CDR (:func:`hd2reg_ros.data.bag.iter_raw`). Each
cloud's header stamp is read from its first 12 CDR bytes, not by decoding the points, and the bag is streamed,
not held in memory. ``--as-fast-as-processed`` publishes the next cloud when the node has answered the previous
one (or after ``--frame-timeout``, the frame then counts as unanswered); ``--rate R`` keeps the bag's timing
scaled by R. What the node publishes is written in the same files as ``hd2reg odometry`` (poses, metrics.json
with the bag's ground truth, trajectory.png). ``--spawn-node`` starts the node itself (poses of the LiDAR frame)
with its output in ``OUT/register_node.log`` (a file, so a long replay can never fill a pipe and stall the node):
lock-step in offline mode (reliable, keep-all input, nothing dropped); with ``--rate`` as its parameters say (the
default config: live mode, best-effort input, the oldest queued frame dropped), i.e. as behind a live sensor.

Besides the odometry metrics, metrics.json holds what a live run needs: ``clouds_sent``, ``odometry_received``,
``answered_pct``, the end-to-end latency at the client (cloud published -> its odometry received:
``latency_ms_mean``, ``latency_ms_p50``, ``latency_ms_max``) and the node's last ``/diagnostics`` values
(``node_diagnostics``: its own receive -> publish latency, drops, queue peak, rejects, resets).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


NODE_LOG = "register_node.log"
# The node's /diagnostics values kept in metrics.json (``node_diagnostics``) and printed.
_NODE_DIAG_KEYS = ("received", "processed", "dropped", "rejected", "resets", "queue_peak", "latency_ms_mean",
                   "latency_ms_max", "processing_ms")


def _start_node(params_file: str | None, backend: str, checkpoint: str | None, topic: str,
                log_path: Path, offline: bool = True) -> subprocess.Popen:
    """Start register_node with stdout and stderr written to ``log_path`` (the parent keeps no pipe).

    offline: force ``node.offline`` (reliable, keep-all input); False leaves the mode to the parameters."""
    exe = Path(sys.executable).parent / "register_node"
    args = [str(exe), "--ros-args"]
    if params_file:
        args += ["--params-file", params_file]
    if offline:
        args += ["-p", "node.offline:=true"]
    args += ["-p", "node.base_frame:=''", "-p", f"node.input_topic:={topic}", "-p", f"registration.backend:={backend}"]
    if checkpoint:
        args += ["-p", f"hd2reg.checkpoint:={checkpoint}"]
    with open(log_path, "wb") as log:  # the child keeps its own descriptor; ours closes right after the fork
        return subprocess.Popen(args, env=dict(os.environ), stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT)


def _log_tail(log_path: Path, lines: int = 20) -> str:
    try:
        return "\n".join(log_path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def stop_node(node_proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGINT a spawned node, then kill it after ``timeout`` seconds."""
    if node_proc.poll() is not None:
        return
    node_proc.send_signal(signal.SIGINT)
    try:
        node_proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        node_proc.kill()
        node_proc.wait()


def replay(bag: str | Path, out: str | Path, *, topic: str | None = None, node_topic: str = "points",
           odom_topic: str = "odom", rate: float | None = None, frame_timeout: float = 30.0,
           spawn_node: bool = False, params_file: str | None = None, backend: str = "hd2reg",
           checkpoint: str | None = None, progress: bool = True, offline: bool | None = None) -> dict:
    """offline: mode of a spawned node; None = offline for a lock-step replay (``rate`` None), else the node's
    parameters decide (live by default)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry as OdometryMsg
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from tqdm import tqdm

    from ..data.bag import cdr_header_stamp_ns, iter_raw
    from ..data.sequence_source import open_sequence
    from ..eval.odometry_report import format_metrics_table, write_odometry_outputs
    from ..geometry.se3 import invert, transform_from_pose

    source = open_sequence(bag, topic)
    if source.kind != "bag":
        raise ValueError(f"{bag}: replay needs a bag (ROS 1 .bag, ROS 2 folder, .mcap or .db3), not a KITTI folder")
    messages = iter_raw(bag, source.topic)  # checked now, streamed during the replay
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    node_log = out / NODE_LOG if spawn_node else None
    if offline is None:
        offline = not rate
    node_proc = _start_node(params_file, backend, checkpoint, node_topic, node_log, offline) if spawn_node else None
    stamps: list[int] = []
    node_diag: dict[str, str] = {}
    received: dict[int, np.ndarray] = {}
    latency_ms: dict[int, float] = {}
    sent_at: dict[int, float] = {}
    try:
        rclpy.init()  # inside the try: a failure here still stops the spawned node
        client = rclpy.create_node("hd2reg_replay")

        def on_odom(msg: OdometryMsg) -> None:
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            received[stamp] = transform_from_pose([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
            if stamp in sent_at:
                latency_ms[stamp] = (time.monotonic() - sent_at[stamp]) * 1e3

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pub = client.create_publisher(PointCloud2, node_topic, qos)
        client.create_subscription(OdometryMsg, odom_topic, on_odom, 50)
        client.create_subscription(DiagnosticArray, "/diagnostics", lambda m: node_diag.update(
            {kv.key: kv.value for st in m.status if "register" in st.name for kv in st.values}), 10)
        deadline = time.monotonic() + 60.0
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            if node_proc is not None and node_proc.poll() is not None:
                raise RuntimeError(f"register_node exited with code {node_proc.returncode} before subscribing; "
                                   f"{node_log}:\n{_log_tail(node_log)}")
            rclpy.spin_once(client, timeout_sec=0.1)
        if pub.get_subscription_count() == 0:
            raise RuntimeError(f"no register_node subscribed to {node_topic!r} within 60 s")
        t_start, bag_start = time.monotonic(), None
        for _, data, _ in tqdm(messages, total=source.n_frames, disable=not progress, unit="cloud", desc="replay"):
            stamp = cdr_header_stamp_ns(data)  # header stamp: what the node stamps its odometry with
            stamps.append(stamp)
            if bag_start is None:
                bag_start = stamp
            if rate:
                wait_until = t_start + (stamp - bag_start) * 1e-9 / rate
                while time.monotonic() < wait_until:
                    rclpy.spin_once(client, timeout_sec=max(0.0, min(0.05, wait_until - time.monotonic())))
            sent_at[stamp] = time.monotonic()
            pub.publish(data)
            if not rate:  # lock-step: wait for the answer to this cloud
                limit = time.monotonic() + frame_timeout
                while stamp not in received and time.monotonic() < limit:
                    rclpy.spin_once(client, timeout_sec=0.05)
        limit = time.monotonic() + frame_timeout
        while len(received) < len(stamps) and time.monotonic() < limit and rate:
            rclpy.spin_once(client, timeout_sec=0.05)
            if node_diag.get("queue_depth") == "0" and node_diag.get("processed") == node_diag.get("received") \
                    and node_diag.get("received") == str(len(stamps)):
                break  # the node has finished every cloud it received (live mode dropped the rest)
        diag_until = time.monotonic() + 1.5  # the node's diagnostics after its last output
        while time.monotonic() < diag_until and spawn_node:
            rclpy.spin_once(client, timeout_sec=0.05)
        client.destroy_node()
    finally:
        rclpy.try_shutdown()
        if node_proc is not None:
            stop_node(node_proc)

    kept = [i for i, s in enumerate(stamps) if s in received]
    if not kept:
        where = f"; node output in {node_log}" if node_log is not None else ""
        raise RuntimeError(f"the node published no odometry for the replayed clouds{where}")
    poses = np.array([received[stamps[i]] for i in kept])
    poses = invert(poses[0]) @ poses
    gt = None
    if source.gt_poses_lidar is not None:
        gt = source.gt_poses_lidar[kept]
        gt = invert(gt[0]) @ gt
    lat = np.array([latency_ms[stamps[i]] for i in kept if stamps[i] in latency_ms])
    extra = {"backend": f"register_node ({backend}) over DDS", "input": str(bag), "clouds_sent": len(stamps),
             "odometry_received": len(kept), "answered_pct": round(100.0 * len(kept) / len(stamps), 1),
             "replay": f"rate {rate:g}" if rate else "lock-step",
             "latency_ms_mean": float(lat.mean()) if len(lat) else None,
             "latency_ms_p50": float(np.median(lat)) if len(lat) else None,
             "latency_ms_max": float(lat.max()) if len(lat) else None,
             "node_diagnostics": {k: node_diag[k] for k in _NODE_DIAG_KEYS if k in node_diag}}
    if spawn_node:
        extra["node_mode"] = "offline" if offline else "as configured"
    if node_log is not None:
        extra["node_log"] = str(node_log.resolve())
    metrics = write_odometry_outputs(out, np.array([stamps[i] for i in kept], dtype=np.int64), poses, gt, None,
                                     np.array([latency_ms.get(stamps[i], np.nan) for i in kept]), extra=extra)
    if progress:
        print(format_metrics_table(metrics))
        print(f"{len(kept)}/{len(stamps)} clouds answered ({extra['replay']}); wrote {out.resolve()}")
        if len(lat):
            print(f"latency (cloud published -> odometry received): mean {lat.mean():.0f} ms, median "
                  f"{np.median(lat):.0f} ms, max {lat.max():.0f} ms")
        nd = extra["node_diagnostics"]
        if nd:
            print("node: " + ", ".join(f"{k} {nd[k]}" for k in _NODE_DIAG_KEYS if k in nd))
        if node_log is not None:
            print(f"register_node output: {node_log.resolve()}")
    return metrics
