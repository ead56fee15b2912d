"""``register_node``: LiDAR frames (consecutive or pairs) in, odometry / transforms out, from a worker thread.

Thin over the core: the subscription callback only decodes, validates and enqueues; one worker thread runs the
tracker of ``odometry.strategy`` (``make_odometry``: ``tracked`` by default, whose keyframe checks run on a thread
of their own, or ``every_frame``) and publishes; ``/diagnostics`` carries its path of the last frame
(``last_path``, e.g. ``ok/track``) and counters (``odometry_*``: tracked frames, registrar calls, keyframe checks
and disagreements); after each odometry frame a status of its own, ``<node>: frame``, carries that frame's record
(stamp_ns, status, path, reason, correction, ms, registrar_calls: the row ``hd2reg odometry`` writes to
``frames.csv``, :mod:`hd2reg_ros.eval.frame_record`). The ROS side spins a SingleThreadedExecutor (the
MultiThreadedExecutor's latency is erratic on this stack, see docs). Every parameter is declared from the core
schema (``hd2reg_ros.config``), named ``group.key``, so the YAML in ``config/`` is the same file the CLI reads.

Per-point times: the decoder reads a cloud's time field (``t``, ``time``, ``timestamp``, ``time_stamp``,
``offset_time``; :mod:`hd2reg_ros.data.pointcloud2` normalises it to ns relative to the header stamp) and the worker
passes the times to the odometry, which deskews per ``preprocess.deskew`` (``deskew_*`` counters in the
diagnostics; a field that cannot be read is counted as ``per-point times not read``). Pair mode ignores them.

Input QoS, queueing and the offline guarantee:
- No callback ever blocks the executor: it decodes the cloud (xyz float32, 12 B per point) and appends it to the
  work queue, so ``~/reset``, ``/diagnostics`` and parameter services answer while a backlog is processed.
- Live mode (default): subscription ``node.qos_reliability`` / ``node.qos_depth`` (best effort, depth 5: sensor
  data); the work queue holds ``node.queue_size`` frames and drops the OLDEST when full (``dropped``).
- Offline mode (``node.offline: true``): the subscription is RELIABLE + KEEP_ALL whatever ``node.qos_*`` say, and
  the work queue is unbounded: every cloud any reliable publisher sends is answered, at the node's own pace. Memory
  is the backlog: 12 B per point of each queued cloud (1.4 MB for a 120k-point HDL-64 scan; ``queue_mb`` in the
  diagnostics). A best-effort publisher does not match a reliable subscription: the node warns (incompatible QoS).
  Why not back-pressure through DDS (stop taking while the queue is full)? Measured with Fast DDS (Jazzy
  wheels): a KEEP_ALL reader whose application takes nothing keeps up to 5000 samples (its resource limit) and the
  publisher never blocks (publish() <= 9 ms); past 5000 the reader stops acknowledging and a KEEP_LAST writer
  (rclpy's default, ``ros2 bag play``, ``hd2reg replay``) overwrites its unacknowledged samples: 5011 of 7000
  delivered; a KEEP_ALL writer kept the rest in its own history (7000 of 7000, publish() still not blocking). So
  holding back would only move the backlog into DDS (raw bytes, invisible to the diagnostics) and turn it into
  loss at 5000; taking every sample at once is lossless for any reliable publisher. Pacing an offline run is the
  sender's: ``hd2reg replay --as-fast-as-processed`` (lock-step) or a rate the node keeps up with.

Latency in ``/diagnostics`` (mean / max over the last ``LATENCY_WINDOW`` outputs): ``latency_ms_*`` = the cloud's
arrival in the callback -> its output published (queue wait + processing; meaningful for bags and live sensors
alike, on the monotonic clock); ``stamp_latency_ms_*`` = the node's clock at publishing - the cloud's header stamp,
reported only when the stamps live on the node's clock (a live driver on wall time, or ``use_sim_time`` with a
bag played with ``--clock``), i.e. between -1 s and 600 s, else ``n/a``.

Memory over long runs: glibc gives every thread that allocates its own malloc arena and keeps freed memory of
the per-frame allocations (numpy / torch / open3d, tens of MB of varying size) in them. The node caps the arenas
(``mallopt(M_ARENA_MAX, 2)`` at start-up, before any thread) and returns free heap memory to the system
(``malloc_trim(0)``) after a frame when no other frame waits, else every ``TRIM_EVERY`` frames; ``rss_mb`` is in
the diagnostics. Reject reasons are counted by kind (numbers replaced by ``#``, at most ``MAX_REASON_KEYS``
kinds), so their table cannot grow with the run.

Frames and stamps:
- ``odom`` (nav_msgs/Odometry): header.frame_id = ``node.odom_frame``, child = ``node.base_frame`` (or the cloud's
  frame when empty), pose of the base in odom, twist in the child frame from the last motion and stamp difference.
- ``~/transform`` (TransformStamped): the frame-to-frame registration, parent = the previous scan, child = the
  current scan (``T_prev_curr``), both in the LiDAR frame; header.frame_id carries the cloud frame id with suffix
  ``_prev`` so parent and child differ.
- pair mode: ``~/transform`` is target <- source per approximately synchronised pair: header.frame_id = the target
  cloud's frame, child = the source cloud's frame (``_source`` appended when both are equal), stamp = source stamp.
- Outputs carry the input cloud's header stamp, never ``now()``.
- ``/diagnostics`` once per ``node.diagnostics_period_sec``: input rate, processing time, latency, queue depth
  and size, drops, rejects by reason, resets, parameter updates and registrar rebuilds, RSS, last error.
  ``~/reset`` (std_srvs/Trigger) answers at once, also during inference and with a backlog: the worker restarts
  the odometry before its next frame.

Parameters at run time (``ros2 param set``): ``node.*`` and ``registration.backend`` are read-only (they shape the
node: topics, QoS, queues, frames, timers, the backend) and are refused by rclpy ("Trying to set a read-only
parameter"). Every other key applies from the next frame: the parameter callback only validates (schema, bounds,
that ``hd2reg.checkpoint`` is a file, that ``hd2reg.device`` exists) and hands the new configuration to the
worker, which swaps it in between frames and rebuilds what depends on it (see ``_apply_pending``): a new
checkpoint or device loads a new registrar and restarts the odometry; an FPFH preparation key
(``RESTART_KEYS``) restarts the odometry, since the anchor frame's features were computed with the old value;
``registration.seed`` re-seeds the odometry's cleaning; the rest are read per frame.
"""

from __future__ import annotations

import collections
import ctypes
import ctypes.util
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import rclpy
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry as OdometryMsg
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from scipy.spatial.transform import Rotation
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from ..config import Config, bounds, describe, flatten
from ..data.pointcloud2 import PointCloud2Error, decode_msg
from ..eval.frame_record import step_fields
from ..geometry.se3 import invert, pose_from_transform, transform_from_pose
from ..odometry import BRIDGED, INIT, LOST, OK, REJECTED, Odometry, OdometryStep, TrackedOdometry, make_odometry
from ..registration.factory import describe_checkpoint, make_registrar, registrar_config_problem
from ..registration.preprocess import clean_cloud
from .sync import ApproximateTimeSync

try:  # tf2_msgs has no wheel here; broadcast TF only where a ROS install provides it.
    from tf2_msgs.msg import TFMessage
except ImportError:  # pragma: no cover - depends on the environment
    TFMessage = None

# Parameters that change the pipeline's structure: read once at start-up, refused at run time.
READ_ONLY_PREFIXES = ("node.", "registration.backend")
READ_ONLY_NOTE = " [read-only: read once at start-up; restart the node to change it]"
# The registrar is built from these (the model is loaded once): a change rebuilds it in the worker.
REBUILD_KEYS = ("hd2reg.checkpoint", "hd2reg.device")
# Keys the tracker is built from (the local map's shape): a change builds a new one and restarts the odometry.
TRACKER_KEYS = ("odometry.strategy", "odometry.track_voxel_m", "odometry.track_max_points_per_voxel",
                "odometry.track_refine", "odometry.deskew_refine",
                "preprocess.max_range", "registration.threads")
# Keys of a backend's per-frame preparation: the odometry's anchor frame was prepared with the old value, so a
# change restarts the odometry (the next frame becomes the new origin) rather than mix two preparations.
RESTART_KEYS = {"fpfh": ("fpfh.voxel_size", "fpfh.normal_radius", "fpfh.feature_radius", "fpfh.icp_voxel_size"),
                "hd2reg": ()}


# malloc_trim after a frame when the work queue is empty, else every TRIM_EVERY frames (see the docstring).
TRIM_EVERY = 10
# Latency statistics (/diagnostics) are over the last LATENCY_WINDOW outputs.
LATENCY_WINDOW = 50
# Reject reasons are counted by kind; past this many kinds, new ones count as "other".
MAX_REASON_KEYS = 32
# Level of the per-frame status: a prediction or a refused frame warns, a lost trajectory is an error.
FRAME_LEVELS = {INIT: DiagnosticStatus.OK, OK: DiagnosticStatus.OK, BRIDGED: DiagnosticStatus.WARN,
                REJECTED: DiagnosticStatus.WARN, LOST: DiagnosticStatus.ERROR}
_NUMBER = re.compile(r"(?<![A-Za-z_\d.])[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?")  # not in names


def reason_key(reason: str) -> str:
    """The kind of a reason: without its parenthesised detail, numbers as ``#``.

    "too few points (812)" -> "too few points"; "implausible translation 6.20 m over 1 frame(s)" ->
    "implausible translation # m over # frame(s)"; digits inside a word stay ("malformed PointCloud2")."""
    return _NUMBER.sub("#", reason.split(" (")[0]).strip() or "unspecified"


@dataclass
class _Frame:
    stamp_ns: int
    frame_id: str
    xyz: np.ndarray
    received: float = field(default_factory=time.monotonic)  # arrival in the callback (monotonic clock)
    # Per-point times in ns relative to the stamp (the decoder's time_ns; int32: the decoder reads at most 1 s),
    # for the odometry's deskew; None when the cloud has no readable time field.
    time_ns: np.ndarray | None = None


def _compact(xyz: np.ndarray) -> np.ndarray:
    """float32 when that is exact (clouds sent as float32 fields: 12 B per queued point instead of 24)."""
    x32 = xyz.astype(np.float32)
    return x32 if np.array_equal(x32, xyz) else xyz


def _xyz64(frame: _Frame) -> np.ndarray:
    return np.asarray(frame.xyz, dtype=np.float64)


def _frame_nbytes(frame: _Frame) -> int:
    return frame.xyz.nbytes + (0 if frame.time_ns is None else frame.time_ns.nbytes)


def _job_nbytes(job) -> int:
    return sum(_frame_nbytes(f) for f in job) if isinstance(job, tuple) else _frame_nbytes(job)


def _job_received(job) -> float:
    return max(f.received for f in job) if isinstance(job, tuple) else job.received


class WorkQueue:
    """Callbacks -> worker. ``put`` never blocks: bounded (``maxsize``) dropping the oldest job, or unbounded.

    Thread-safe; counts the bytes of the queued clouds and the largest depth reached."""

    def __init__(self, maxsize: int | None):
        self.maxsize = maxsize  # None: unbounded (offline)
        self._jobs: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self.nbytes = 0
        self.peak = 0

    def put(self, job) -> int:
        """Append ``job``; return how many of the oldest jobs were dropped to make room."""
        dropped = 0
        with self._cond:
            while self.maxsize is not None and len(self._jobs) >= self.maxsize:
                self.nbytes -= _job_nbytes(self._jobs.popleft())
                dropped += 1
            self._jobs.append(job)
            self.nbytes += _job_nbytes(job)
            self.peak = max(self.peak, len(self._jobs))
            self._cond.notify()
        return dropped

    def get(self, timeout: float):
        """The oldest job, or None after ``timeout`` seconds without one."""
        with self._cond:
            if not self._jobs:
                self._cond.wait(timeout)
            if not self._jobs:
                return None
            job = self._jobs.popleft()
            self.nbytes -= _job_nbytes(job)
            return job

    def qsize(self) -> int:
        return len(self._jobs)


_LIBC = None


def _libc():
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim  # glibc only
        except (OSError, AttributeError):
            _LIBC = False
    return _LIBC or None


def limit_malloc_arenas(arenas: int = 2) -> bool:
    """``mallopt(M_ARENA_MAX, arenas)``: call before threads start. False where there is no glibc."""
    libc = _libc()
    return bool(libc and libc.mallopt(-8, int(arenas)))  # M_ARENA_MAX = -8 (malloc.h)


def trim_malloc() -> None:
    """Return free heap memory of every arena to the system (glibc ``malloc_trim(0)``)."""
    libc = _libc()
    if libc:
        libc.malloc_trim(0)


def rss_mb(pid: int | str = "self") -> float:
    """Resident memory of a process (this one by default) in MB from /proc; NaN where /proc is unavailable."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def input_qos(nc) -> QoSProfile:
    """The input subscription's QoS: offline = reliable + keep-all (lossless); live = the node.qos_* keys."""
    if nc.offline:
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=nc.qos_depth, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    reliability = ReliabilityPolicy.RELIABLE if nc.qos_reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=nc.qos_depth, reliability=reliability,
                      durability=DurabilityPolicy.VOLATILE)


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int, msg_stamp) -> None:
    msg_stamp.sec, msg_stamp.nanosec = divmod(int(ns), 1_000_000_000)


def covariance_from_information(information: np.ndarray | None, rmse: float, pos_floor: float,
                                rot_floor: float) -> np.ndarray:
    """Row-major 6x6 (x, y, z, rotX, rotY, rotZ) covariance: rmse^2 * inv(H), floored, symmetric PSD.

    information: (6, 6) in (rx, ry, rz, tx, ty, tz) order from the registration, or None (floors on the diagonal).
    """
    cov = np.diag([pos_floor] * 3 + [rot_floor] * 3)
    if information is None or not np.all(np.isfinite(information)):
        return cov
    sigma2 = rmse ** 2 if np.isfinite(rmse) and rmse > 0 else 1.0
    try:
        c = sigma2 * np.linalg.inv(information)
    except np.linalg.LinAlgError:
        return cov
    order = [3, 4, 5, 0, 1, 2]  # to (tx, ty, tz, rx, ry, rz)
    c = c[np.ix_(order, order)]
    c = 0.5 * (c + c.T)
    w, V = np.linalg.eigh(c)
    c = (V * np.clip(w, 0.0, None)) @ V.T
    return c + cov


class RegisterNode(Node):
    """Consecutive-frame HD2Reg/FPFH odometry node."""

    def __init__(self, **kwargs):
        super().__init__("register_node", **kwargs)
        self._declare_parameters()
        self.config = self._read_config()
        nc = self.config.node
        self.odometry = self._new_odometry(make_registrar(self.config), self.config)
        self.T_base_lidar = transform_from_pose(nc.extrinsic_base_lidar[:3], nc.extrinsic_base_lidar[3:])
        self._last_path = ""  # status/path of the last odometry step (diagnostics)
        self.counters = {"received": 0, "processed": 0, "dropped": 0, "rejected": 0, "skipped": 0, "resets": 0,
                         "parameter_updates": 0, "registrar_rebuilds": 0, "rebuild_failures": 0}
        self.reject_reasons: dict[str, int] = {}  # by kind (reason_key), at most MAX_REASON_KEYS + "other"
        self.last_error = ""
        self._processing_ms: collections.deque[float] = collections.deque(maxlen=50)
        self._received_at: collections.deque[float] = collections.deque(maxlen=50)
        self._latency_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self._stamp_latency_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self._reset_requested = threading.Event()
        self._last_stamp: int | None = None
        self.sync = ApproximateTimeSync(int(nc.slop_sec * 1e9), nc.sync_queue_size)
        # Offline: unbounded, nothing dropped (see the module docstring); live: node.queue_size, oldest dropped.
        self._queue = WorkQueue(None if nc.offline else nc.queue_size)
        self._stop = threading.Event()
        self._prev: tuple[int, np.ndarray] | None = None  # (stamp_ns, T_odom_base)
        self._frames_since_restart = 0  # odometry.step: every K-th frame is registered
        # Parameter changes: the callback (executor thread) stores the validated configuration here, the worker
        # swaps it in between frames. _failed_model remembers a (checkpoint, device) that did not load.
        self._pending_lock = threading.Lock()
        self._pending: Config | None = None
        self._failed_model: tuple[str, str] | None = None

        qos = input_qos(nc)
        qos_note = ("reliable, keep-all, unbounded work queue (offline; node.qos_reliability="
                    f"{nc.qos_reliability} and node.qos_depth={nc.qos_depth} apply to live mode)") if nc.offline else \
            f"{nc.qos_reliability}, depth {nc.qos_depth}, work queue {nc.queue_size} dropping the oldest (live)"
        events = SubscriptionEventCallbacks(incompatible_qos=self._on_incompatible_qos)
        if nc.mode == "pair":
            self.subs = [self.create_subscription(PointCloud2, topic, lambda m, s=stream: self._on_pair_cloud(s, m),
                                                  qos, event_callbacks=events)
                         for stream, topic in (("source", nc.source_topic), ("target", nc.target_topic))]
        else:
            self.subs = [self.create_subscription(PointCloud2, nc.input_topic, self._on_cloud, qos,
                                                  event_callbacks=events)]
        self.pub_odom = self.create_publisher(OdometryMsg, nc.odom_topic, 10)
        self.pub_tf_step = self.create_publisher(TransformStamped, nc.transform_topic, 10)
        self.pub_tf = self.create_publisher(TFMessage, "/tf", 100) if (TFMessage and nc.publish_tf) else None
        if nc.publish_tf and TFMessage is None:
            self.get_logger().warning("tf2_msgs is not importable: odometry is not broadcast on /tf")
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(nc.diagnostics_period_sec, self._publish_diagnostics)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._worker = threading.Thread(target=self._work, name="hd2reg-worker", daemon=True)
        self._worker.start()
        self.get_logger().info(f"{nc.mode} mode, listening on {[s.topic_name for s in self.subs]} ({qos_note}), "
                               f"publishing {self.pub_odom.topic_name} and {self.pub_tf_step.topic_name} "
                               f"({nc.odom_frame} -> {nc.base_frame or '<cloud frame>'})")

    # --- parameters -------------------------------------------------------------------------------------------
    def _declare_parameters(self) -> None:
        defaults, docs, limits = flatten(Config()), describe(), bounds()
        for name, value in defaults.items():
            read_only = name.startswith(READ_ONLY_PREFIXES)
            descriptor = ParameterDescriptor(description=docs[name] + (READ_ONLY_NOTE if read_only else ""),
                                             read_only=read_only)
            if name in limits and isinstance(value, (int, float)) and not isinstance(value, bool):
                lo, hi = limits[name]
                if isinstance(value, int):
                    descriptor.integer_range = [IntegerRange(from_value=int(lo if lo is not None else -2 ** 62),
                                                             to_value=int(hi if hi is not None else 2 ** 62), step=0)]
                else:
                    descriptor.floating_point_range = [FloatingPointRange(
                        from_value=float(lo if lo is not None else -1e300),
                        to_value=float(hi if hi is not None else 1e300), step=0.0)]
            if isinstance(value, list):
                self.declare_parameter(name, [float(v) for v in value], descriptor)
            else:
                self.declare_parameter(name, value, descriptor)
        # rclpy silently ignores overrides (params file, -p) of undeclared names: say so, they are typos.
        unknown = sorted(set(self._parameter_overrides) - set(defaults) - {"use_sim_time"})
        for name in unknown:
            self.get_logger().warning(f"unknown parameter {name!r} ignored (see `hd2reg config` for the names)")

    def _read_config(self, overrides: dict | None = None) -> Config:
        flat = {name: self.get_parameter(name).value for name in flatten(Config())}
        flat.update(overrides or {})
        return Config().with_overrides({k: (list(v) if isinstance(v, (tuple, np.ndarray)) else v)
                                        for k, v in flat.items()})

    def _new_odometry(self, registrar, config: Config) -> Odometry | TrackedOdometry:
        """``odometry.strategy``'s tracker; the one it replaces finishes its keyframe check first.

        bridge_sparse=False: a cloud with too few usable points is rejected (counted, no output), not bridged by
        the prior; the odometry cleans each cloud once and reports it."""
        old = getattr(self, "odometry", None)
        if old is not None:
            old.close()
        return make_odometry(registrar, config, bridge_sparse=False)

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Executor thread: validate only (fast, no model loading); the worker applies before its next frame.

        Read-only keys never get here: rclpy refuses them from their descriptor."""
        schema = flatten(Config())
        changes = {p.name: p.value for p in params if p.name in schema}  # not rclpy's own (use_sim_time)
        if not changes:
            return SetParametersResult(successful=True)
        try:
            new = self._read_config(changes)
        except (ValueError, KeyError) as e:
            return SetParametersResult(successful=False, reason=str(e))
        reason = self._runtime_check(new, changes)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        with self._pending_lock:
            self._pending = new
        return SetParametersResult(successful=True)

    @staticmethod
    def _runtime_check(new: Config, changes: dict) -> str:
        """What the schema cannot see (checkpoint file, device); the full load runs in the worker, which keeps
        the previous model when it fails."""
        return registrar_config_problem(new, set(changes))

    # --- input side (executor thread) ---------------------------------------------------------------------------
    def _count_reason(self, reason: str) -> None:
        """Count a reason by its kind; the table is bounded (MAX_REASON_KEYS kinds, then "other")."""
        key = reason_key(reason)
        if key not in self.reject_reasons and len(self.reject_reasons) >= MAX_REASON_KEYS:
            key = "other"
        self.reject_reasons[key] = self.reject_reasons.get(key, 0) + 1

    def _reject(self, reason: str) -> None:
        self.counters["rejected"] += 1
        self.last_error = reason
        self._count_reason(reason)
        self.get_logger().warning(f"cloud rejected: {reason}", throttle_duration_sec=1.0)

    def _on_incompatible_qos(self, info) -> None:
        nc = self.config.node
        self.get_logger().warning(
            f"a publisher's QoS is incompatible with this subscription ({input_qos(nc).reliability.name.lower()}"
            f"{', offline mode' if nc.offline else ''}); its clouds are not received. A best-effort publisher needs "
            f"node.offline: false and node.qos_reliability: best_effort", throttle_duration_sec=5.0)

    def _decode(self, msg: PointCloud2) -> _Frame | None:
        received = time.monotonic()
        self.counters["received"] += 1
        self._received_at.append(received)
        try:
            cloud = decode_msg(msg)
        except PointCloud2Error as e:
            self._reject(f"malformed PointCloud2 ({e})")
            return None
        if cloud.n_nonfinite:
            self._count_reason("non-finite points dropped")
        if cloud.time_note:  # a time field that cannot be read: the odometry sees no times (deskew: on rejects)
            self._count_reason(f"per-point times not read ({cloud.time_note})")
        times = None if cloud.time_ns is None else cloud.time_ns.astype(np.int32)
        return _Frame(stamp_to_ns(msg.header.stamp), msg.header.frame_id, _compact(cloud.xyz), received, times)

    def _on_cloud(self, msg: PointCloud2) -> None:
        frame = self._decode(msg)
        if frame is not None:
            self._enqueue(frame)

    def _on_pair_cloud(self, stream: str, msg: PointCloud2) -> None:
        frame = self._decode(msg)
        if frame is None:
            return
        for source, target, _, _ in self.sync.push(stream, frame.stamp_ns, frame):
            self._enqueue((source, target))

    def _enqueue(self, job) -> None:
        """Never blocks: offline appends to the unbounded queue; live drops the oldest queued job when full."""
        dropped = self._queue.put(job)
        if dropped:
            self.counters["dropped"] += dropped

    def _on_reset(self, request, response):
        self._reset_requested.set()
        response.success = True
        response.message = "odometry restarts at the next frame"
        return response

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        recent = [t for t in self._received_at if now - t < 5.0]
        rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 1 and recent[-1] > recent[0] else 0.0
        ms = list(self._processing_ms)[-20:]
        level = DiagnosticStatus.OK
        if self.counters["rejected"] or self.counters["dropped"] or self.counters["rebuild_failures"]:
            level = DiagnosticStatus.WARN
        if self.last_error.startswith("odometry lost"):
            level = DiagnosticStatus.ERROR
        config = self.config
        values = {"mode": config.node.mode, "backend": config.registration.backend,
                  **({"checkpoint": describe_checkpoint(config.hd2reg.checkpoint)}
                     if config.registration.backend == "hd2reg" else {}),
                  "seed": str(config.registration.seed), "input_rate_hz": f"{rate:.2f}",
                  "processing_ms": f"{(sum(ms) / len(ms)) if ms else 0.0:.1f}",
                  "queue_depth": str(self._queue.qsize()), "queue_mb": f"{self._queue.nbytes / 2 ** 20:.1f}",
                  "queue_peak": str(self._queue.peak), **self._latency_values(), "rss_mb": f"{rss_mb():.0f}",
                  "last_error": self.last_error,
                  **{k: str(v) for k, v in self.counters.items()},
                  "strategy": config.odometry.strategy, "last_path": self._last_path,
                  **{f"odometry_{k}": str(v) for k, v in getattr(self.odometry, "counters", {}).items()},
                  **{f"deskew_{k}": str(v) for k, v in self.odometry.deskewer.counts.items()},
                  **{f"reject: {k}": str(v) for k, v in sorted(self.reject_reasons.items())},
                  **{f"sync_{k}": str(v) for k, v in self.sync.stats.as_dict().items()}}
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: registration", hardware_id="hd2reg_ros",
                                  message=self.last_error or "ok",
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    def _latency_values(self) -> dict[str, str]:
        def stats(name: str, window) -> dict[str, str]:
            v = list(window)
            if not v:
                return {f"{name}_mean": "n/a", f"{name}_max": "n/a"}
            return {f"{name}_mean": f"{sum(v) / len(v):.1f}", f"{name}_max": f"{max(v):.1f}"}
        return {**stats("latency_ms", self._latency_ms), **stats("stamp_latency_ms", self._stamp_latency_ms),
                "latency_window": str(len(self._latency_ms))}

    def _published(self, job_received: float, stamp_ns: int) -> None:
        """Worker, right after an output is published: record its latencies (see the module docstring)."""
        self._latency_ms.append((time.monotonic() - job_received) * 1e3)
        clock_ns = self.get_clock().now().nanoseconds
        age_ms = (clock_ns - stamp_ns) * 1e-6
        if clock_ns > 0 and -1e3 < age_ms < 6e5:  # the stamps live on the node's clock
            self._stamp_latency_ms.append(age_ms)

    # --- worker thread ----------------------------------------------------------------------------------------
    def _work(self) -> None:
        while not self._stop.is_set():
            self._apply_pending_safely()  # also while idle, so a rebuild does not wait for the next cloud
            job = self._queue.get(timeout=0.1)
            if job is None:
                continue
            self._apply_pending_safely()
            t0 = time.perf_counter()
            try:
                if isinstance(job, tuple):
                    self._register_pair(*job)
                else:
                    self._odometry_step(job)
            except Exception as e:  # a bug must not kill the worker silently: count it and go on
                self._reject(f"internal error ({type(e).__name__}: {e})")
            self.counters["processed"] += 1
            self._processing_ms.append((time.perf_counter() - t0) * 1e3)
            del job
            # The frame's freed memory goes back to the system instead of staying in fragmented arenas: when the
            # queue is empty (no frame waits on it) and at least every TRIM_EVERY frames during a backlog.
            if self._queue.qsize() == 0 or self.counters["processed"] % TRIM_EVERY == 0:
                trim_malloc()

    def _apply_pending_safely(self) -> None:
        try:
            self._apply_pending()
        except Exception as e:  # a bug must not kill the worker: the previous configuration stays in use
            self.last_error = f"parameter update failed ({type(e).__name__}: {e})"
            self.get_logger().error(self.last_error)

    def _apply_pending(self) -> None:
        """Worker thread, between frames: swap in the configuration the parameter callback accepted and rebuild
        what depends on the keys that changed."""
        with self._pending_lock:
            new, self._pending = self._pending, None
        if new is None:
            return
        old_flat, new_flat = flatten(self.config), flatten(new)
        changed = [k for k in new_flat if new_flat[k] != old_flat[k]]
        if not changed:
            return
        backend = new.registration.backend
        log = self.get_logger()
        restart = ""
        model = (new.hd2reg.checkpoint, new.hd2reg.device)
        if backend == "hd2reg" and any(k in changed for k in REBUILD_KEYS) and model != self._failed_model:
            t0 = time.perf_counter()
            try:
                registrar = make_registrar(new)
            except Exception as e:  # keep the model that works; the parameter says what was asked for
                self._failed_model = model
                self.last_error = (f"registrar rebuild failed, still running checkpoint "
                                   f"{describe_checkpoint(self.config.hd2reg.checkpoint)} on {self.config.hd2reg.device} "
                                   f"({type(e).__name__}: {e})")
                log.error(self.last_error)
                self.counters["rebuild_failures"] += 1
            else:
                self._failed_model = None
                self.odometry = self._new_odometry(registrar, new)
                restart = "registrar rebuilt"
                log.info(f"registrar rebuilt in {(time.perf_counter() - t0) * 1e3:.0f} ms: checkpoint "
                         f"{describe_checkpoint(new.hd2reg.checkpoint)} on {registrar.device}")
        if self._failed_model is not None and self._failed_model == model:
            # Still asking for the model that failed: keep the active one in the configuration the worker uses.
            new = new.with_overrides({k: old_flat[k] for k in REBUILD_KEYS})
            new_flat = flatten(new)
            changed = [k for k in changed if new_flat[k] != old_flat[k]]
            if not changed:
                return
        if not restart and any(k in changed for k in RESTART_KEYS[backend]):
            restart = "FPFH preparation changed"
        if not restart and any(k in changed for k in TRACKER_KEYS):
            self.odometry = self._new_odometry(self.odometry.registrar, new)
            restart = "odometry strategy or local map changed"
        self.config = new
        self.odometry.config = new
        self.odometry.registrar.config = new
        if "registration.seed" in changed and not restart:
            self.odometry.reseed(new.registration.seed)  # from the next frame, without restarting the trajectory
        log.info("parameters applied from the next frame: " + ", ".join(f"{k}={new_flat[k]!r}" for k in changed))
        if restart and new.node.mode == "consecutive":  # pair mode keeps no state across pairs
            self._restart(restart)
        # Counters last, so whoever reads them (diagnostics, tests) sees the update complete.
        if restart == "registrar rebuilt":
            self.counters["registrar_rebuilds"] += 1
        self.counters["parameter_updates"] += 1

    def _restart(self, why: str) -> None:
        self.odometry.reset()
        self._prev = None
        self._frames_since_restart = 0
        self.counters["resets"] += 1
        self._count_reason(why)
        self.get_logger().warning(f"odometry restarted: {why}")

    def _odometry_step(self, frame: _Frame) -> None:
        if self._reset_requested.is_set():
            self._reset_requested.clear()
            self._restart("reset requested")
        elif self._last_stamp is not None and frame.stamp_ns <= self._last_stamp:
            self._restart("stamp went backwards")
        elif self._last_stamp is not None and \
                frame.stamp_ns - self._last_stamp > self.config.node.max_frame_gap_sec * 1e9:
            self._restart("gap beyond max_frame_gap_sec")
        self._last_stamp = frame.stamp_ns
        # odometry.step K: register every K-th frame (counted from the last restart, which takes the first).
        k = self._frames_since_restart
        self._frames_since_restart += 1
        if k % self.config.odometry.step:
            self.counters["skipped"] += 1
            return
        # The odometry cleans the cloud (once) and, built with bridge_sparse=False, rejects a cloud with too few
        # usable points ("too few points (N)") instead of bridging it: the node only publishes poses that some
        # measurement supports.
        step = self.odometry.add(frame.stamp_ns, _xyz64(frame), frame.time_ns)
        self._last_path = f"{step.status}/{step.path}" if step.path else step.status
        if step.status == REJECTED:
            self._reject(step.reason)
            self._publish_frame_status(step)
            return
        if step.status == LOST:
            self.last_error = f"odometry lost: {step.reason}"
            self.get_logger().error(self.last_error, throttle_duration_sec=1.0)
        elif step.status != OK and step.reason:
            self.get_logger().warning(f"frame {step.status}: {step.reason}", throttle_duration_sec=1.0)
        self._publish(frame, step)
        self._publish_frame_status(step)  # after the outputs, so it adds nothing to their latency

    def _publish_frame_status(self, step: OdometryStep) -> None:
        """Worker, after each odometry frame: its record as a status of its own on /diagnostics (the periodic
        summary samples ``last_path`` only, and would miss a one-frame correction or reject reason)."""
        status = DiagnosticStatus(level=FRAME_LEVELS.get(step.status, DiagnosticStatus.WARN),
                                  name=f"{self.get_name()}: frame", hardware_id="hd2reg_ros", message=self._last_path,
                                  values=[KeyValue(key=k, value=v) for k, v in step_fields(step).items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    def _register_pair(self, source: _Frame, target: _Frame) -> None:
        pre = self.config.preprocess
        src, tgt = clean_cloud(_xyz64(source), pre).xyz, clean_cloud(_xyz64(target), pre).xyz
        for name, pts in (("source", src), ("target", tgt)):
            if len(pts) < pre.min_points:
                self._reject(f"too few {name} points ({len(pts)})")
                return
        result = self.odometry.registrar.register(src, tgt)
        if not result.success:
            self._reject(f"registration failed ({result.reason})")
            return
        msg = TransformStamped()
        ns_to_stamp(source.stamp_ns, msg.header.stamp)
        msg.header.frame_id = target.frame_id
        msg.child_frame_id = source.frame_id if source.frame_id != target.frame_id else f"{source.frame_id}_source"
        _fill_transform(msg, result.T_target_source)
        self.pub_tf_step.publish(msg)
        self._published(_job_received((source, target)), source.stamp_ns)

    def _publish(self, frame: _Frame, step: OdometryStep) -> None:
        nc = self.config.node
        child = nc.base_frame or frame.frame_id
        T_lidar = self.T_base_lidar if nc.base_frame else np.eye(4)
        T_odom_base = T_lidar @ step.T_world_frame @ invert(T_lidar)
        t, q = pose_from_transform(T_odom_base)

        odom = OdometryMsg()
        ns_to_stamp(frame.stamp_ns, odom.header.stamp)
        odom.header.frame_id = nc.odom_frame
        odom.child_frame_id = child
        odom.pose.pose.position.x, odom.pose.pose.position.y, odom.pose.pose.position.z = map(float, t)
        o = odom.pose.pose.orientation
        o.x, o.y, o.z, o.w = map(float, q)
        result = step.result
        cov = covariance_from_information(result.information if result else None,
                                          result.inlier_rmse if result else float("nan"),
                                          nc.position_covariance_floor, nc.orientation_covariance_floor)
        if step.status != OK:  # bridged/lost poses are predictions: say so through a large covariance
            cov = cov + np.eye(6)
        odom.pose.covariance = [float(v) for v in cov.reshape(-1)]
        if self._prev is not None and frame.stamp_ns > self._prev[0]:
            dt = (frame.stamp_ns - self._prev[0]) * 1e-9
            delta = invert(self._prev[1]) @ T_odom_base  # motion expressed in the child frame
            v = delta[:3, 3] / dt
            w = Rotation.from_matrix(delta[:3, :3]).as_rotvec() / dt
            tw = odom.twist.twist
            tw.linear.x, tw.linear.y, tw.linear.z = map(float, v)
            tw.angular.x, tw.angular.y, tw.angular.z = map(float, w)
        self._prev = (frame.stamp_ns, T_odom_base)
        self.pub_odom.publish(odom)
        self._published(frame.received, frame.stamp_ns)

        rel = TransformStamped()
        ns_to_stamp(frame.stamp_ns, rel.header.stamp)
        rel.header.frame_id = f"{frame.frame_id}_prev"
        rel.child_frame_id = frame.frame_id
        _fill_transform(rel, step.T_prev_curr)
        self.pub_tf_step.publish(rel)

        if self.pub_tf is not None:
            tf = TransformStamped()
            tf.header = odom.header
            tf.child_frame_id = child
            _fill_transform(tf, T_odom_base)
            self.pub_tf.publish(TFMessage(transforms=[tf]))

    def stop(self) -> None:
        self._stop.set()
        self._worker.join(timeout=2.0)
        self.odometry.close()


def _fill_transform(msg: TransformStamped, T: np.ndarray) -> None:
    t, q = pose_from_transform(T)
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = map(float, t)
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = map(float, q)


def main(args: list[str] | None = None) -> int:
    limit_malloc_arenas()  # before rclpy, the worker and torch start their threads
    rclpy.init(args=args if args is not None else sys.argv)
    node = None
    try:
        node = RegisterNode()
    except Exception as e:  # invalid parameters: say which, exit non-zero
        print(f"register_node: {e}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
