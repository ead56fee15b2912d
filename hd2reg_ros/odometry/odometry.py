"""The tracker: consecutive frames -> poses, by header stamps, through the motion model and the one gate.

``Odometry(registrar, config).add(stamp_ns, xyz, point_times_ns=None) -> OdometryStep``. A cloud with per-point
times is first deskewed to its stamp with the motion model's velocity (:mod:`.deskew`, ``preprocess.deskew``;
both strategies, in :meth:`FrameTracker._admit`). Each frame is registered onto the *anchor*,
the last accepted frame (its prepared features are reused, never recomputed). Every number that depends on time
comes from :mod:`.motion_model` (prediction, limits, tolerances, bridging horizon, all from the stamps), and
every result passes :func:`.gate.judge`:

- accepted (``ok``): inside the absolute limits and within the tolerance of the prediction (translation and
  rotation); the frame becomes the anchor and its motion the new twist;
- a *large correction* (inside the limits, beyond the tolerance, e.g. after a gap or after bridging; and any
  result more than ``max_bridge_sec`` after the anchor, where the prediction is too old to vouch for it): the frame
  is published with its *predicted* pose as ``bridged`` (``lost`` past the horizon) and kept as the candidate;
  the next frame with points cross-checks it (below) and is published ``ok`` from the candidate when the check
  passes;
- rejected (failed, beyond the limits, or a large correction the cross-check refuted): bridged by the prediction
  while the time since the anchor is within ``max_bridge_sec``; past it the frame is ``lost`` and re-anchors at
  its predicted pose (re-localised: registration resumes from it; the twist is kept, its age widens the next
  tolerance). A rejected result is never published as ``ok``.

The cross-check of a large correction C = T_anchor_candidate: the next frame is registered onto the anchor (D,
its ordinary registration) and onto the candidate frame (M); C is confirmed when D = C M within three
registrations' noise (:func:`.gate.closure`). Chosen over re-running the registrar with the prediction as initial
guess because that is no independent evidence here: the HD2Reg registrar already refines from the prior when its
result departs from it and keeps the better-supported pose (a re-run returns the same answer, RANSAC is seeded),
and a local refinement started from a prediction that is off by the very correction being judged converges to
the prediction's basin, so it would refute correct corrections and confirm nothing. Chosen over checking only
that the next step agrees with the velocity the candidate implies because after a gap that velocity spreads the
candidate's error over the whole gap (a 5 m error after a 2 s hole predicts the next 0.1 s only 0.25 m off). The
triangle uses two new registrations of two different pairs, one of them not involving the candidate's pair at
all; a wrong C would need D to be wrong in exactly the same way. Its costs: one extra registration per large
correction and one frame of latency, during which the candidate frame carries the prediction, not the result.
The first motion after ``init`` has no twist to predict from and is judged on the absolute limits alone.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from ..config import Config
from ..geometry.se3 import invert
from ..registration.preprocess import CleanedCloud, clean_cloud
from ..registration.result import RegistrationResult
from . import gate
from .deskew import Deskew
from .motion_model import MotionModel, deviation
from .sweep_twist import Sweep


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
    anchor_stamp_ns: int | None = None  # ok: the frame this pose was measured from; else the anchor predicted from
    path: str = ""  # what produced the pose: track (local map), register (the registrar), predict (motion model)
    # Registrar calls counted while adding this frame (FrameTracker.add, from ``counters``; an async keyframe
    # check counts at the frame that applies its result).
    registrar_calls: int = 0
    correction: str = ""  # the keyframe correction applied since the last step (what, how large), or ""


@dataclass
class _Anchor:
    stamp_ns: int
    prepared: Any
    T_world: np.ndarray


@dataclass
class _Candidate:
    """A large correction waiting for the next frame's cross-check."""

    stamp_ns: int
    prepared: Any
    T_anchor_frame: np.ndarray
    result: RegistrationResult


class FrameTracker(ABC):
    """What every tracker shares: ``add`` (timed) and the admission of a frame (stamp order, deskew, cleaning,
    enough points). Subclasses set ``config``, ``bridge_sparse``, ``motion``, ``deskewer``, ``_rng``,
    ``_last_stamp``, ``counters`` (totals for the diagnostics, ``registrar_calls`` among them) and implement
    ``_add``."""

    config: Config
    bridge_sparse: bool
    motion: MotionModel
    deskewer: Deskew
    counters: dict[str, int]

    def add(self, stamp_ns: int, xyz: np.ndarray, point_times_ns: np.ndarray | None = None) -> OdometryStep:
        """Register one frame. xyz: (N, 3) sensor frame; point_times_ns: (N,) each point's time in ns relative to
        ``stamp_ns`` (a motion-distorted sweep, deskewed per ``preprocess.deskew``), or None. Never raises for bad
        clouds; returns a status instead."""
        before = getattr(self, "counters", {})
        calls = before.get("registrar_calls", 0)
        t0 = time.perf_counter()
        step = self._add(int(stamp_ns), xyz, point_times_ns)
        step.processing_ms = (time.perf_counter() - t0) * 1e3
        after = getattr(self, "counters", {})  # a reset inside ``_add`` replaces the dict: count from zero then
        step.registrar_calls = after.get("registrar_calls", 0) - (calls if after is before else 0)
        return step

    @abstractmethod
    def _add(self, stamp_ns: int, xyz: np.ndarray, point_times_ns: np.ndarray | None) -> OdometryStep:
        """The step of one frame (``add`` times it)."""

    @abstractmethod
    def close(self) -> None:
        """Finish what runs beside the caller."""

    def _admit(self, stamp_ns: int, xyz: np.ndarray, started: bool,
               point_times_ns: np.ndarray | None = None) -> CleanedCloud | OdometryStep:
        """The deskewed, cleaned cloud, or the ``rejected`` step: a stamp not after the last one, per-point times
        missing (``preprocess.deskew: on``) or unusable, a malformed array, too few points to start (or, without
        ``bridge_sparse``, at all). Deskewed before cleaning, which drops rows the times belong to."""
        if self._last_stamp is not None and stamp_ns <= self._last_stamp:
            return OdometryStep(stamp_ns, REJECTED, None, None,
                                f"stamp {stamp_ns} not after the previous frame's {self._last_stamp}")
        self._sweep = None
        try:
            twist = self.motion.deskew_twist
            used = self.deskewer.apply(self.config.preprocess.deskew, xyz, point_times_ns, twist)
            if used is not xyz and self.config.odometry.deskew_refine == "split":  # kept to be deskewed again
                self._sweep = Sweep(np.asarray(xyz, dtype=np.float64), np.asarray(point_times_ns), twist.copy())
            # Times but no velocity yet: kept, so that the first motion's velocity can deskew it (``_late``).
            self._waiting = (xyz, point_times_ns) if self.deskewer.waiting else None
            cloud = clean_cloud(used, self.config.preprocess, self._rng)
        except ValueError as e:
            return OdometryStep(stamp_ns, REJECTED, None, None, str(e))
        if cloud.n_points < self.config.preprocess.min_points:
            if not started:
                return OdometryStep(stamp_ns, REJECTED, None, None,
                                    f"too few points ({cloud.n_points}) to start the odometry")
            if not self.bridge_sparse:
                return OdometryStep(stamp_ns, REJECTED, None, None, f"too few points ({cloud.n_points})")
        return cloud

    def _late(self, raw: tuple[np.ndarray, np.ndarray] | None, twist: np.ndarray) -> np.ndarray | None:
        """A frame admitted with times before a velocity was known (``raw`` = its points and times), deskewed with
        ``twist`` and cleaned; None when there is none."""
        if raw is None:
            return None
        return clean_cloud(self.deskewer.late(*raw, twist), self.config.preprocess, self._rng).xyz


class Odometry(FrameTracker):
    """Frame-to-frame odometry over any registrar with ``prepare`` / ``register_prepared``."""

    def __init__(self, registrar: PreparedRegistrar, config: Config | None = None, bridge_sparse: bool = True):
        """bridge_sparse: a frame with fewer than ``preprocess.min_points`` points after cleaning is bridged by
        the prediction (True, the CLI: every frame gets a pose) or REJECTED without a pose and without touching
        the odometry's state (False, the node: it publishes only poses that some measurement supports)."""
        self.registrar = registrar
        self.config = config or Config()
        self.bridge_sparse = bridge_sparse
        self.motion = MotionModel()
        self.deskewer = Deskew()
        self.reset()

    def add(self, stamp_ns: int, xyz: np.ndarray, point_times_ns: np.ndarray | None = None) -> OdometryStep:
        step = super().add(stamp_ns, xyz, point_times_ns)
        self.counters[step.status] += 1
        return step

    def reset(self) -> None:
        """Forget all state; the next frame becomes the new origin."""
        # Totals like the tracked strategy's (the node publishes them as odometry_*): frames after the origin,
        # registrar calls, and every frame given to ``add`` by the status it got.
        self.counters = {"frames": 0, "registrar_calls": 0, **dict.fromkeys((INIT, OK, BRIDGED, LOST, REJECTED), 0)}
        self._anchor: _Anchor | None = None
        self._candidate: _Candidate | None = None
        self.motion.reset()
        self._last_pose: np.ndarray | None = None
        self._last_stamp: int | None = None
        self._waiting = self._prepared_waiting = None  # a frame with times admitted before a velocity was known
        self._index = 0  # frames after the origin (diagnostics only: no limit or tolerance counts frames)
        self._bridged = 0  # consecutive frames published without an accepted measurement (diagnostics only)
        self._rng = np.random.default_rng(self.config.registration.seed)

    def close(self) -> None:
        """Nothing runs beside the caller here (the tracked strategy's keyframe check does)."""

    def reseed(self, seed: int) -> None:
        """Re-seed the cleaning cap's generator (``preprocess.max_points``) without restarting the trajectory."""
        self._rng = np.random.default_rng(seed)

    def _add(self, stamp_ns: int, xyz: np.ndarray, point_times_ns: np.ndarray | None) -> OdometryStep:
        cloud = self._admit(stamp_ns, xyz, self._anchor is not None, point_times_ns)
        if isinstance(cloud, OdometryStep):
            return cloud
        too_few = cloud.n_points < self.config.preprocess.min_points
        if self._anchor is None:
            self._last_stamp = stamp_ns
            self._anchor = _Anchor(stamp_ns, self.registrar.prepare(cloud.xyz), np.eye(4))
            self._last_pose = np.eye(4)
            return OdometryStep(stamp_ns, INIT, np.eye(4), np.eye(4))

        c = self.config.odometry
        self._last_stamp = stamp_ns
        self._index += 1
        self.counters["frames"] += 1
        anchor = self._anchor
        dt = (stamp_ns - anchor.stamp_ns) * 1e-9
        predicted = self.motion.predict(dt)  # T_anchor_frame
        if too_few:  # the candidate, if any, waits for a frame with points
            return self._bridge(stamp_ns, predicted, dt, f"too few points ({cloud.n_points})", None, None)

        prepared = self.registrar.prepare(cloud.xyz)
        self._prepared_waiting = self._waiting
        self.counters["registrar_calls"] += 1
        result = self.registrar.register_prepared(prepared, anchor.prepared,
                                                  predicted if c.use_prior_as_initial_guess and self.motion.known
                                                  else None)  # no velocity yet: no prior to give
        tol = self.motion.tolerance(c, anchor.stamp_ns, dt)
        refuted = ""
        if self._candidate is not None:
            cand, self._candidate = self._candidate, None
            step = self._cross_check(stamp_ns, prepared, cand, result, dt)
            if isinstance(step, OdometryStep):
                return step
            refuted = f"large correction at {cand.stamp_ns} not confirmed: {step}; "

        verdict = gate.judge(result, predicted, tol)
        if verdict.kind == gate.ACCEPT and not self.motion.within_horizon(c, dt):
            verdict = gate.Verdict(gate.LARGE, f"{dt:.2f} s after the last accepted frame, beyond max_bridge_sec: "
                                               f"the prediction cannot vouch for it")
        if verdict.kind == gate.ACCEPT:
            return self._accept(stamp_ns, prepared, result.T_target_source, anchor.stamp_ns, result, refuted)
        if verdict.kind == gate.LARGE:
            self._candidate = _Candidate(stamp_ns, prepared, result.T_target_source, result)
            return self._bridge(stamp_ns, predicted, dt,
                                f"{refuted}large correction, {verdict.reason}: awaiting the next frame's "
                                f"cross-check", result, None)
        return self._bridge(stamp_ns, predicted, dt, refuted + verdict.reason, result, prepared)

    def _cross_check(self, stamp_ns: int, prepared: Any, cand: _Candidate, direct: RegistrationResult,
                     dt: float) -> OdometryStep | str:
        """Confirm the candidate with this frame: returns the ``ok`` step, or why the candidate is refuted."""
        c = self.config.odometry
        dt_cand = (cand.stamp_ns - self._anchor.stamp_ns) * 1e-9
        dt_on = (stamp_ns - cand.stamp_ns) * 1e-9
        guess = self.motion.predict(dt_on, self.motion.twist_of(cand.T_anchor_frame, dt_cand))
        self.counters["registrar_calls"] += 1
        onward = self.registrar.register_prepared(prepared, cand.prepared,
                                                  guess if c.use_prior_as_initial_guess else None)
        why = gate.closure(c, cand.T_anchor_frame, direct, onward)
        if why:
            return why
        T_on = onward.T_target_source
        why = gate.limits(T_on, self.motion.tolerance(c, cand.stamp_ns, dt_on)) or \
            gate.limits(cand.T_anchor_frame @ T_on, self.motion.tolerance(c, self._anchor.stamp_ns, dt))
        if why:
            return why
        dev_m, dev_deg = deviation(cand.T_anchor_frame, self.motion.predict(dt_cand))
        pose = self._anchor.T_world @ cand.T_anchor_frame @ T_on
        step = OdometryStep(stamp_ns, OK, pose, invert(self._last_pose) @ pose,
                            f"confirmed the large correction at {cand.stamp_ns} ({dev_m:.2f} m / {dev_deg:.1f} deg "
                            f"from the prediction): anchor -> it -> this frame closes", onward, 0.0,
                            self._anchor.stamp_ns, "register")
        self.motion.update(T_on, cand.stamp_ns, stamp_ns)
        self._set_anchor(stamp_ns, prepared, pose)
        return step

    def _accept(self, stamp_ns: int, prepared: Any, T: np.ndarray, anchor_ns: int, result: RegistrationResult,
                reason: str) -> OdometryStep:
        pose = self._anchor.T_world @ T
        step = OdometryStep(stamp_ns, OK, pose, invert(self._last_pose) @ pose, reason.rstrip("; "), result, 0.0,
                            anchor_ns, "register")
        first = not self.motion.known
        self.motion.update(T, anchor_ns, stamp_ns)
        if first and self._prepared_waiting is not None:
            # The first motion, measured between two sweeps distorted alike, gives the velocity: the new anchor is
            # prepared again deskewed with it, so the next (deskewed) frame is not registered onto a distorted one.
            prepared = self.registrar.prepare(self._late(self._prepared_waiting, self.motion.deskew_twist))
        self._set_anchor(stamp_ns, prepared, pose)
        return step

    def _set_anchor(self, stamp_ns: int, prepared: Any, pose: np.ndarray) -> None:
        self._anchor = _Anchor(stamp_ns, prepared, pose)
        self._candidate = None
        self._last_pose = pose
        self._bridged = 0

    def _bridge(self, stamp_ns: int, predicted: np.ndarray, dt: float, reason: str,
                result: RegistrationResult | None, prepared: Any) -> OdometryStep:
        """Publish the prediction: ``bridged`` within the horizon; past it ``lost``, and a frame with points (and
        no candidate of its own) re-anchors there at its predicted pose."""
        anchor_ns = self._anchor.stamp_ns
        pose = self._anchor.T_world @ predicted
        rel = invert(self._last_pose) @ pose
        self._last_pose = pose
        self._bridged += 1
        if self.motion.within_horizon(self.config.odometry, dt):
            return OdometryStep(stamp_ns, BRIDGED, pose, rel, reason, result, 0.0, anchor_ns, "predict")
        reason = f"{reason} ({dt:.2f} s without an accepted measurement, beyond max_bridge_sec)"
        if prepared is not None:
            self._set_anchor(stamp_ns, prepared, pose)
        return OdometryStep(stamp_ns, LOST, pose, rel, reason, result, 0.0, anchor_ns, "predict")


@dataclass
class SequenceRun:
    """What ``run_sequence`` collected: one entry per input frame that got a pose, and ``steps``: every input
    frame's step, rejected ones included (the per-frame record, ``eval.frame_record``)."""

    stamps_ns: np.ndarray  # (M,) int64
    poses: np.ndarray  # (M, 4, 4) T_world_frame
    frame_ms: np.ndarray  # (M,)
    statuses: list[str]
    kept: np.ndarray  # (M,) indices into the input frames
    rejected: list[tuple[int, str]]  # (input index, reason) of frames without a pose
    paths: list[str] = field(default_factory=list)  # (M,) OdometryStep.path of each pose
    anchors_ns: list[int | None] = field(default_factory=list)  # (M,) OdometryStep.anchor_stamp_ns of each pose
    # (N,) one per input frame, ``result`` dropped: nothing downstream reads it, and a long run would hold every
    # registration's record.
    steps: list[OdometryStep] = field(default_factory=list)

    def status_counts(self, with_path: bool = False) -> dict[str, int]:
        """Frames per status (``with_path``: per status/path, e.g. ``ok/track``)."""
        counts: dict[str, int] = {}
        labels = [f"{s}/{p}" if p else s for s, p in zip(self.statuses, self.paths)] if with_path else self.statuses
        for s in labels:
            counts[s] = counts.get(s, 0) + 1
        if self.rejected:
            counts[REJECTED] = len(self.rejected)
        return counts


def run_sequence(odometry: Odometry, frames, total: int | None = None, progress: bool = True) -> SequenceRun:
    """Feed ``(stamp_ns, xyz)`` or ``(stamp_ns, xyz, point_times_ns)`` frames through ``odometry`` with a tqdm
    bar; nothing is dropped silently."""
    from tqdm import tqdm

    stamps, poses, times, statuses, kept, rejected, paths, anchors, steps = [], [], [], [], [], [], [], [], []
    bar = tqdm(frames, total=total, disable=not progress, unit="frame", desc="odometry")
    for i, frame in enumerate(bar):
        stamp_ns, xyz = frame[0], frame[1]
        step = odometry.add(stamp_ns, xyz, frame[2] if len(frame) > 2 else None)
        steps.append(replace(step, result=None))
        if step.T_world_frame is None:
            rejected.append((i, step.reason))
            continue
        stamps.append(step.stamp_ns)
        poses.append(step.T_world_frame)
        times.append(step.processing_ms)
        statuses.append(step.status)
        paths.append(step.path)
        anchors.append(step.anchor_stamp_ns)
        kept.append(i)
        bar.set_postfix(status=f"{step.status}/{step.path}" if step.path else step.status,
                        ms=f"{step.processing_ms:.0f}")
    odometry.close()
    return SequenceRun(np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 4, 4),
                       np.array(times), statuses, np.array(kept, dtype=np.int64), rejected, paths,
                       anchors, steps)
