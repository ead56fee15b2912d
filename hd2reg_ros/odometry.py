"""Consecutive frames -> poses: per-frame preparation cache, constant-velocity prior, rejection and bridging.

``Odometry(registrar, config).add(stamp_ns, xyz) -> OdometryStep``. Each frame is registered onto the last
accepted frame (its prepared features are reused, never recomputed). The motion prior only validates and bridges:
a result that fails, moves implausibly far or departs from the prior is rejected and the pose is predicted from the
prior for up to ``max_bridged_frames`` frames; after that the odometry reports itself lost and re-anchors on the
current frame, so every input frame still gets a pose and a status that says how far to trust it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from .config import Config
from .geometry.se3 import invert, rotation_angle_deg, scale_motion
from .registration.preprocess import clean_cloud
from .registration.result import RegistrationResult


class PreparedRegistrar(Protocol):
    def prepare(self, xyz: np.ndarray) -> Any: ...

    def register_prepared(self, source: Any, target: Any,
                          initial_guess: np.ndarray | None = None) -> RegistrationResult: ...


# Status values of an OdometryStep, from most to least trustworthy.
INIT, OK, BRIDGED, LOST, REJECTED = "init", "ok", "bridged", "lost", "rejected"


@dataclass
class OdometryStep:
    stamp_ns: int
    status: str  # init | ok | bridged | lost | rejected (REJECTED: no pose at all, T_world_frame is None)
    T_world_frame: np.ndarray | None  # (4, 4) pose of this frame in the odometry frame (first frame = identity)
    T_prev_curr: np.ndarray | None  # (4, 4) motion from the previous output frame to this one
    reason: str = ""
    result: RegistrationResult | None = None
    processing_ms: float = 0.0


@dataclass
class _Anchor:
    stamp_ns: int
    prepared: Any
    T_world: np.ndarray
    index: int  # frame counter at the anchor


class Odometry:
    """Frame-to-frame odometry over any registrar with ``prepare`` / ``register_prepared``."""

    def __init__(self, registrar: PreparedRegistrar, config: Config | None = None, bridge_sparse: bool = True):
        """bridge_sparse: a frame with fewer than ``preprocess.min_points`` points after cleaning is bridged by
        the prior (True, the CLI: every frame gets a pose) or REJECTED without a pose and without touching the
        odometry's state (False, the node: it publishes only poses that some measurement supports)."""
        self.registrar = registrar
        self.config = config or Config()
        self.bridge_sparse = bridge_sparse
        self.reset()

    def reset(self) -> None:
        """Forget all state; the next frame becomes the new origin."""
        self._anchor: _Anchor | None = None
        self._velocity: np.ndarray | None = None  # T_prev_curr per frame, from the last accepted registration
        self._last_pose: np.ndarray | None = None
        self._last_stamp: int | None = None
        self._index = 0
        self._bridged = 0
        self._rng = np.random.default_rng(self.config.registration.seed)

    def reseed(self, seed: int) -> None:
        """Re-seed the cleaning cap's generator (``preprocess.max_points``) without restarting the trajectory."""
        self._rng = np.random.default_rng(seed)

    def _prediction(self, frames: int) -> np.ndarray:
        return np.eye(4) if self._velocity is None else scale_motion(self._velocity, frames)

    def add(self, stamp_ns: int, xyz: np.ndarray) -> OdometryStep:
        """Register one frame. xyz: (N, 3) sensor frame. Never raises for bad clouds; returns a status instead."""
        t0 = time.perf_counter()
        step = self._add(int(stamp_ns), xyz)
        step.processing_ms = (time.perf_counter() - t0) * 1e3
        return step

    def _add(self, stamp_ns: int, xyz: np.ndarray) -> OdometryStep:
        if self._last_stamp is not None and stamp_ns <= self._last_stamp:
            return OdometryStep(stamp_ns, REJECTED, None, None,
                                f"stamp {stamp_ns} not after the previous frame's {self._last_stamp}")
        try:
            cloud = clean_cloud(xyz, self.config.preprocess, self._rng)
        except ValueError as e:
            return OdometryStep(stamp_ns, REJECTED, None, None, str(e))
        too_few = cloud.n_points < self.config.preprocess.min_points
        if self._anchor is None:
            if too_few:
                return OdometryStep(stamp_ns, REJECTED, None, None,
                                    f"too few points ({cloud.n_points}) to start the odometry")
            self._last_stamp = stamp_ns
            self._anchor = _Anchor(stamp_ns, self.registrar.prepare(cloud.xyz), np.eye(4), 0)
            self._last_pose = np.eye(4)
            return OdometryStep(stamp_ns, INIT, np.eye(4), np.eye(4))
        if too_few and not self.bridge_sparse:
            return OdometryStep(stamp_ns, REJECTED, None, None, f"too few points ({cloud.n_points})")

        self._last_stamp = stamp_ns
        self._index += 1
        gap = self._index - self._anchor.index
        predicted = self._prediction(gap)  # T_anchor_curr
        if too_few:
            return self._reject(stamp_ns, predicted, f"too few points ({cloud.n_points})", None, None)

        prepared = self.registrar.prepare(cloud.xyz)
        guess = predicted if self.config.odometry.use_prior_as_initial_guess else None
        result = self.registrar.register_prepared(prepared, self._anchor.prepared, guess)
        reason = result.reason if not result.success else self._implausible(result.T_target_source, predicted, gap)
        if reason:
            return self._reject(stamp_ns, predicted, reason, result, prepared)

        T = result.T_target_source
        pose = self._anchor.T_world @ T
        step = OdometryStep(stamp_ns, OK, pose, invert(self._last_pose) @ pose, result=result)
        self._velocity = scale_motion(T, 1.0 / gap)
        self._anchor = _Anchor(stamp_ns, prepared, pose, self._index)
        self._last_pose = pose
        self._bridged = 0
        return step

    def _implausible(self, T: np.ndarray, predicted: np.ndarray, gap: int) -> str:
        c = self.config.odometry
        gap = gap * c.step  # the limits are per input frame; with ``step`` K a registered step spans K frames
        dist = float(np.linalg.norm(T[:3, 3]))
        if dist > c.max_translation_m * gap:
            return f"implausible translation {dist:.2f} m over {gap} frame(s)"
        angle = rotation_angle_deg(T[:3, :3])
        if angle > c.max_rotation_deg * gap:
            return f"implausible rotation {angle:.1f} deg over {gap} frame(s)"
        if self._velocity is not None:
            dev = float(np.linalg.norm(T[:3, 3] - predicted[:3, 3]))
            if dev > c.max_prior_deviation_m * gap:
                return f"{dev:.2f} m away from the constant-velocity prediction"
        return ""

    def _reject(self, stamp_ns: int, predicted: np.ndarray, reason: str, result: RegistrationResult | None,
                prepared: Any) -> OdometryStep:
        pose = self._anchor.T_world @ predicted
        rel = invert(self._last_pose) @ pose
        self._last_pose = pose
        if self._bridged < self.config.odometry.max_bridged_frames:
            self._bridged += 1
            return OdometryStep(stamp_ns, BRIDGED, pose, rel, reason, result)
        # Lost: re-anchor on this frame at its predicted pose (when it has usable points) so odometry can resume.
        if prepared is not None:
            self._anchor = _Anchor(stamp_ns, prepared, pose, self._index)
            self._bridged = 0
        return OdometryStep(stamp_ns, LOST, pose, rel, reason, result)


@dataclass
class SequenceRun:
    """What ``run_sequence`` collected: one entry per input frame that got a pose."""

    stamps_ns: np.ndarray  # (M,) int64
    poses: np.ndarray  # (M, 4, 4) T_world_frame
    frame_ms: np.ndarray  # (M,)
    statuses: list[str]
    kept: np.ndarray  # (M,) indices into the input frames
    rejected: list[tuple[int, str]]  # (input index, reason) of frames without a pose

    def status_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for s in self.statuses:
            counts[s] = counts.get(s, 0) + 1
        if self.rejected:
            counts[REJECTED] = len(self.rejected)
        return counts


def run_sequence(odometry: Odometry, frames, total: int | None = None, progress: bool = True) -> SequenceRun:
    """Feed ``(stamp_ns, xyz)`` frames through ``odometry`` with a tqdm bar; nothing is dropped silently."""
    from tqdm import tqdm

    stamps, poses, times, statuses, kept, rejected = [], [], [], [], [], []
    bar = tqdm(frames, total=total, disable=not progress, unit="frame", desc="odometry")
    for i, (stamp_ns, xyz) in enumerate(bar):
        step = odometry.add(stamp_ns, xyz)
        if step.T_world_frame is None:
            rejected.append((i, step.reason))
            continue
        stamps.append(step.stamp_ns)
        poses.append(step.T_world_frame)
        times.append(step.processing_ms)
        statuses.append(step.status)
        kept.append(i)
        bar.set_postfix(status=step.status, ms=f"{step.processing_ms:.0f}")
    return SequenceRun(np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 4, 4),
                       np.array(times), statuses, np.array(kept, dtype=np.int64), rejected)
