"""The ``tracked`` strategy: local-map tracking at sensor rate, the registrar (HD2Reg) as its global stage.

``TrackedOdometry(registrar, config).add(stamp_ns, xyz, point_times_ns=None) -> OdometryStep``, the same interface
(a cloud with per-point times deskewed first, :mod:`.deskew`; with ``odometry.deskew_refine: split`` a tracked
sweep is deskewed again with its own twist, which then predicts the next frame, :mod:`.sweep_twist`) and statuses
as the ``every_frame`` :class:`~.odometry.Odometry`; ``OdometryStep.path`` says which path produced the pose:

- ``track``: ICP of the frame against the local map (:mod:`.local_map`) from the motion model's prediction,
  accepted by the same gate as every result (:func:`.gate.judge`: absolute limits and the tolerance around the
  prediction, from the stamps) and when the geometry constrains all six directions. A frame more than
  ``track_gap_check_sec`` after the last accepted one (dropped frames, a node busy with the registrar) is tracked
  from a wide kernel (a third of the prediction's tolerance, then the adaptive one) and becomes a keyframe at
  once, so that the registrar checks it (unless a check is running: a busy node does not wait). The first motion,
  with no velocity to predict from, is scan-to-scan GICP from the identity (:func:`.local_map.first_motion`),
  checked by the registrar at once, when the frames are at most ``track_gap_check_sec`` apart: a live node
  answers from its second frame on, where the registrar would need ~1.5 s and leave the next frame beyond
  ``max_bridge_sec``, which calls the registrar again (the demo bag at rate 1 into such a node: 7-9 of 100
  frames answered);
- ``register``: the registrar (HD2Reg global-to-local + GICP) from the frame onto the last accepted frame: the
  first motion of frames farther apart, whenever tracking is rejected (gate, degeneracy), and a frame more than
  ``track_max_gap_sec`` after the last accepted one. Judged by the gate against the prediction like every
  result; a large correction waits for the next frame's cross-check (:func:`.gate.closure`: the next frame
  registered onto the last accepted frame and onto the candidate). Accepted, the frame re-localises: it joins the
  map (its pose is relative to a frame of the map) and becomes the keyframe;
- ``predict``: rejected frames are bridged by the prediction within ``max_bridge_sec``, ``lost`` beyond, as in
  ``every_frame``; a lost frame re-anchors where ICP onto the local map from the prediction puts it (wide then
  fine, inside the prediction's tolerance, constraining geometry), else at the prediction with a new map. Lost
  either way (nothing independent confirmed it); the frames after it track from it. Across the 2 s hole of the
  held-out urban sequence (HD2Reg cannot register the 18 m across it): drift 0.52 % where every_frame, re-anchored
  at the prediction, has 1.95 % (docs/BENCHMARKS.md).

Keyframes (every ``keyframe_distance_m`` of travel, ``keyframe_rotation_deg`` of rotation or
``keyframe_interval_sec``): the registrar registers the new keyframe onto the previous one and compares with the
tracked motion between them. Neither side is trusted by rank (:mod:`.keyframe_evidence`): within a plausible
drift (3x ``base_translation_m`` / ``base_rotation_deg`` plus ``keyframe_correction_max_pct`` % of the keyframes'
distance, ``keyframe_correction_max_deg_per_m``) the two are fused ``keyframe_correction_gain`` of the way to the
registrar's (default 0: the tracking stays), unless the tracked motion fits the keyframe pair clearly better;
beyond it the registrar's applies only when it fits clearly better (a jump the tracking absorbed). Applied, the keyframe re-anchors, moving the current
pose and the map by the same rigid correction, and the next published step says so (``OdometryStep.correction``);
refused, nothing changes and the next step's reason tells why. Disagreements beyond three results' noise,
corrections (with the largest size) and refusals are counted; a failed check is counted and changes nothing.
``keyframe_check: async`` runs the check on a worker thread beside the tracking (one at a time: when
the next keyframe is due first, the tracking waits for it; the registrar is locked, so a re-localisation waits
too), ``sync`` inline. ``counters`` has the totals.
"""

from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..config import Config
from ..geometry.se3 import invert, rotation_angle_deg, scale_motion
from ..registration.preprocess import CleanedCloud
from ..registration.result import RegistrationResult
from . import gate
from .deskew import Deskew
from .keyframe_evidence import CorrectionLimits, Decision, judge_correction
from .local_map import LocalMap, first_motion
from .motion_model import MotionModel, deviation
from .odometry import BRIDGED, INIT, LOST, OK, FrameTracker, OdometryStep, PreparedRegistrar
from .sweep_twist import refine_sweep

TRACK, REGISTER, PREDICT = "track", "register", "predict"


@dataclass
class _Keyframe:
    stamp_ns: int
    T_world: np.ndarray
    xyz: np.ndarray
    prepared: Any = None  # the registrar's features; None until computed
    pending: Future | None = None  # their computation on the check worker (the first frame's)


@dataclass
class _Candidate:
    """A large correction of the global path, waiting for the next frame's cross-check."""

    stamp_ns: int
    prepared: Any
    keyframe: _Keyframe
    T_kf_frame: np.ndarray


class TrackedOdometry(FrameTracker):
    """Scan-to-model tracking with the registrar as global stage (module docstring)."""

    def __init__(self, registrar: PreparedRegistrar, config: Config | None = None, bridge_sparse: bool = True):
        self.registrar = registrar
        self.config = config or Config()
        self.bridge_sparse = bridge_sparse
        self.map = LocalMap(self.config)
        self.motion = MotionModel()
        self.deskewer = Deskew()
        self._lock = threading.Lock()  # one registrar call at a time (tracking thread and the check worker)
        self._pool: ThreadPoolExecutor | None = None
        self._pending: tuple[Future, _Keyframe, _Keyframe] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the trajectory (the next frame starts a new one at the identity)."""
        self._wait_pending()
        self.map.reset()
        self.motion.reset()
        self._last: tuple[int, np.ndarray] | None = None  # (stamp, T_world) of the last accepted frame
        self._last_pose: np.ndarray | None = None  # last published pose
        self._last_stamp: int | None = None
        self._kf: _Keyframe | None = None
        self._last_xyz: np.ndarray | None = None  # cleaned points of the last accepted frame
        self._last_target: _Keyframe | None = None  # that frame with features, once the global path needed them
        self._candidate: _Candidate | None = None
        self._waiting = self._first_raw = None  # frames with times admitted before a velocity was known
        self._note = ""  # what a finished keyframe check did, told in the next step's reason
        self._correction = ""  # a correction it applied, told in the next published step's ``correction``
        self._rng = np.random.default_rng(self.config.registration.seed)
        self._limits = CorrectionLimits.of(self.config.odometry)
        self.counters = {"frames": 0, "tracked": 0, "tracking_rejected": 0, "registrar_calls": 0, "keyframes": 0,
                         "keyframe_checks": 0, "keyframe_disagreements": 0, "keyframe_check_failures": 0,
                         "keyframe_corrections": 0, "keyframe_corrections_refused": 0,
                         "keyframe_correction_max_m": 0.0, "keyframe_correction_max_deg": 0.0,
                         "sweep_twist_measured": 0, "sweep_twist_kept": 0}

    def reseed(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def close(self) -> None:
        """Finish a running keyframe check and stop its worker."""
        self._wait_pending()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    # -- the paths ------------------------------------------------------------------------------------------------

    def _add(self, stamp_ns: int, xyz: np.ndarray, point_times_ns: np.ndarray | None) -> OdometryStep:
        cloud = self._admit(stamp_ns, xyz, self._last is not None, point_times_ns)
        if isinstance(cloud, OdometryStep):
            return cloud
        too_few = cloud.n_points < self.config.preprocess.min_points
        if self._last is None:
            return self._init(stamp_ns, cloud.xyz)
        self._collect(block=self.config.odometry.keyframe_check == "sync")
        self._last_stamp = stamp_ns
        self.counters["frames"] += 1
        c = self.config.odometry
        last_ns, T_last = self._last
        dt = (stamp_ns - last_ns) * 1e-9
        pred_rel = self.motion.predict(dt)
        tol = self.motion.tolerance(c, last_ns, dt)
        if too_few:
            return self._bridge(stamp_ns, T_last @ pred_rel, dt, f"too few points ({cloud.n_points})", None)
        why = ""
        if self._candidate is not None:
            why = "a large correction awaits its cross-check"
        elif not self.motion.known and dt > c.track_gap_check_sec:
            why = "no motion known yet, frames too far apart for scan-to-scan GICP: the registrar measures it"
        elif not self.motion.known:
            T_rel, why = first_motion(self._last_xyz, cloud.xyz, self.config.registration.threads)
            if not why and self._waiting is not None and self._first_raw is not None \
                    and self._first_raw[0] == last_ns:
                T_rel, cloud = self._first_motion_deskewed(T_rel, dt, cloud)
            if not why:
                result = RegistrationResult(T_rel, success=True)
                verdict = gate.judge(result, pred_rel, tol)  # no velocity yet: the absolute limits
                if verdict.kind == gate.ACCEPT:
                    T = T_last @ T_rel
                    self.counters["tracked"] += 1
                    step = self._accept(stamp_ns, T, TRACK, result, "first motion by scan-to-scan GICP, checked "
                                                                    "by the registrar", cloud.xyz)
                    frame, _ = self.map.downsample(cloud.xyz)
                    self.map.update(frame, T)
                    self._keyframe(stamp_ns, cloud.xyz, T, force=True)
                    return step
                why = verdict.reason
            self.counters["tracking_rejected"] += 1
            why = f"tracking rejected: {why}"
        elif dt > c.track_max_gap_sec:
            why = f"{dt:.2f} s after the last accepted frame, beyond track_max_gap_sec ({c.track_max_gap_sec:.2f} s)"
        else:
            # After a gap (a busy node, dropped frames) the prediction is looser: ICP starts with a kernel of a
            # third of its tolerance, then the adaptive one, and the registrar checks the frame at once.
            gap = dt > c.track_gap_check_sec
            frame, source = self.map.downsample(cloud.xyz)
            predicted = T_last @ pred_rel
            T, degenerate = self.map.register(source, predicted, sigma=tol.dev_m / 3.0 if gap else None, frame=frame)
            if gap and not degenerate:
                T, degenerate = self.map.register(source, T, frame=frame)
            refined = None
            if not degenerate and c.deskew_refine == "split" and self._sweep is not None:
                refined = refine_sweep(self.map, self._sweep, T, self.config, self._rng)
                if refined is None:
                    self.counters["sweep_twist_kept"] += 1
                else:
                    self.counters["sweep_twist_measured"] += 1
                    T, frame, cloud = refined.T, refined.frame, replace(cloud, xyz=refined.xyz)
            result = RegistrationResult(invert(T_last) @ T, success=not degenerate,
                                        reason=f"tracking: {degenerate}" if degenerate else "")
            verdict = gate.judge(result, pred_rel, tol)
            if verdict.kind == gate.ACCEPT:
                self.counters["tracked"] += 1
                step = self._accept(stamp_ns, T, TRACK, result,
                                    f"tracked across {dt:.2f} s, checked by the registrar" if gap else "", cloud.xyz)
                if refined is not None:  # the sweep's own twist predicts the next frame and deskews it
                    self.motion.observe_sweep(refined.twist, stamp_ns, refined.sweep_s)
                self.map.update(frame, T, predicted)
                self._keyframe(stamp_ns, cloud.xyz, T, force=gap)
                return step
            self.counters["tracking_rejected"] += 1
            why = f"tracking rejected: {verdict.reason}"
        return self._register(stamp_ns, cloud.xyz, pred_rel, tol, dt, why)

    def _first_motion_deskewed(self, T_rel: np.ndarray, dt: float, cloud: CleanedCloud) -> tuple[np.ndarray,
                                                                                                   CleanedCloud]:
        """The first motion of two sweeps with times: measured on them distorted alike, its velocity deskews both,
        GICP measures it again, and the map and the first keyframe restart from the deskewed first frame, so that no
        distorted sweep stays in the map the deskewed frames are tracked against. Returns the motion and the
        deskewed current cloud (the distorted ones when GICP fails on the deskewed pair)."""
        twist = self.motion.twist_of(T_rel, dt)
        first = self._late(self._first_raw[1:], twist)
        current = self._late(self._waiting, twist)
        T_again, why = first_motion(first, current, self.config.registration.threads)
        if why:
            return T_rel, cloud
        kf = self._kf
        self._kf = _Keyframe(kf.stamp_ns, kf.T_world, first)
        if self.config.odometry.keyframe_check == "async":
            self._kf.pending = self._worker().submit(self._prepare_job, first)
        self.map.reset(keep_threshold=True)
        self.map.update(self.map.downsample(first)[0], kf.T_world)
        self._last_xyz, self._first_raw = first, None
        return T_again, replace(cloud, xyz=current)

    def _init(self, stamp_ns: int, xyz: np.ndarray) -> OdometryStep:
        # The features are computed beside (async) or when first needed: the first frame is answered at once and a
        # live node is ~0.7 s less behind the sensor when the registrar measures the first motion.
        self._kf = _Keyframe(stamp_ns, np.eye(4), xyz)
        if self.config.odometry.keyframe_check == "async":
            self._kf.pending = self._worker().submit(self._prepare_job, xyz)
        frame, _ = self.map.downsample(xyz)
        self.map.update(frame, np.eye(4))
        self._last, self._last_pose, self._last_stamp = (stamp_ns, np.eye(4)), np.eye(4), stamp_ns
        self._last_xyz = xyz
        # (stamp, points, times) of a first frame with times: deskewed once the first motion gives a velocity
        self._first_raw = None if self._waiting is None else (stamp_ns, *self._waiting)
        return OdometryStep(stamp_ns, INIT, np.eye(4), np.eye(4))

    def _register(self, stamp_ns: int, xyz: np.ndarray, pred_rel: np.ndarray, tol, dt: float,
                  why: str) -> OdometryStep:
        """The global path: the registrar onto the last accepted frame, judged against the prediction."""
        c = self.config.odometry
        last_ns, T_last = self._last
        predicted = T_last @ pred_rel
        kf = self._target()
        with self._lock:
            # No velocity yet (the first motion of frames far apart): the prediction is the identity, no prior.
            guess = invert(kf.T_world) @ predicted if c.use_prior_as_initial_guess and self.motion.known else None
            prepared = self.registrar.prepare(xyz)
            result = self.registrar.register_prepared(prepared, kf.prepared, guess)
        self.counters["registrar_calls"] += 1
        prefix = f"{why}; " if why else ""
        cand, self._candidate = self._candidate, None
        if cand is not None:
            step = self._cross_check(stamp_ns, xyz, prepared, cand, kf, result)
            if isinstance(step, OdometryStep):
                return step
            prefix += f"large correction at {cand.stamp_ns} not confirmed: {step}; "
        T_world = kf.T_world @ result.T_target_source
        verdict = gate.judge(replace(result, T_target_source=invert(T_last) @ T_world), pred_rel, tol)
        if verdict.kind == gate.ACCEPT and not self.motion.within_horizon(c, dt):
            verdict = gate.Verdict(gate.LARGE, f"{dt:.2f} s after the last accepted frame, beyond max_bridge_sec: "
                                               f"the prediction cannot vouch for it")
        if verdict.kind == gate.ACCEPT:
            step = self._accept(stamp_ns, T_world, REGISTER, result, prefix + "re-localised", xyz)
            self._relocalise(stamp_ns, xyz, prepared, T_world)
            return step
        if verdict.kind == gate.LARGE:
            self._candidate = _Candidate(stamp_ns, prepared, kf, result.T_target_source)
            return self._bridge(stamp_ns, predicted, dt, f"{prefix}large correction, {verdict.reason}: awaiting "
                                                         f"the next frame's cross-check", result, xyz)
        return self._bridge(stamp_ns, predicted, dt, prefix + verdict.reason, result, xyz, prepared)

    def _target(self) -> _Keyframe:
        """What the global path registers onto: the last accepted frame, the closest one with a known pose (after
        a stamp gap the keyframe can be twice ``keyframe_distance_m`` farther). Its features are computed on
        demand, once (the keyframe's are reused when it is that frame)."""
        last_ns, T_last = self._last
        if self._kf.stamp_ns == last_ns:
            self._features(self._kf)
            return self._kf
        if self._last_target is None or self._last_target.stamp_ns != last_ns:
            self._last_target = _Keyframe(last_ns, T_last, self._last_xyz)
        self._features(self._last_target)
        return self._last_target

    def _features(self, kf: _Keyframe) -> Any:
        """The keyframe's features: waited for when the worker computes them, else computed here."""
        if kf.prepared is None:
            if kf.pending is not None:
                kf.prepared, kf.pending = kf.pending.result(), None
            else:
                with self._lock:
                    kf.prepared = self.registrar.prepare(kf.xyz)
        return kf.prepared

    def _prepare_job(self, xyz: np.ndarray) -> Any:
        with self._lock:
            return self.registrar.prepare(xyz)

    def _cross_check(self, stamp_ns: int, xyz: np.ndarray, prepared: Any, cand: _Candidate, target: _Keyframe,
                     direct: RegistrationResult) -> OdometryStep | str:
        """The triangle target -> candidate -> this frame (gate.closure): the ``ok`` step or why not."""
        if cand.keyframe is not target:
            return "the frame it was measured from changed"
        c = self.config.odometry
        with self._lock:
            onward = self.registrar.register_prepared(prepared, cand.prepared, None)
        self.counters["registrar_calls"] += 1
        why = gate.closure(c, cand.T_kf_frame, direct, onward)
        if why:
            return why
        last_ns, T_last = self._last
        T_world = cand.keyframe.T_world @ cand.T_kf_frame @ onward.T_target_source
        dt = (stamp_ns - last_ns) * 1e-9
        why = gate.limits(invert(T_last) @ T_world, self.motion.tolerance(c, last_ns, dt))
        if why:
            return why
        step = self._accept(stamp_ns, T_world, REGISTER, onward,
                            f"confirmed the large correction at {cand.stamp_ns}: keyframe -> it -> this frame "
                            f"closes; re-localised", xyz)
        self._relocalise(stamp_ns, xyz, prepared, T_world)
        return step

    # -- state changes --------------------------------------------------------------------------------------------

    def _accept(self, stamp_ns: int, T_world: np.ndarray, path: str, result: RegistrationResult,
                reason: str, xyz: np.ndarray) -> OdometryStep:
        last_ns, T_last = self._last
        self.motion.update(invert(T_last) @ T_world, last_ns, stamp_ns)
        note, self._note = self._note, ""
        reason = "; ".join(r for r in (note, reason) if r)
        step = OdometryStep(stamp_ns, OK, T_world, invert(self._last_pose) @ T_world, reason, result, 0.0,
                            last_ns, path, correction=self._take_correction())
        self._last, self._last_pose, self._last_xyz = (stamp_ns, T_world), T_world, xyz
        self._candidate = None
        return step

    def _take_correction(self) -> str:
        """The keyframe correction applied since the last published step ('' when none): the step says so."""
        correction, self._correction = self._correction, ""
        return correction

    def _relocalise(self, stamp_ns: int, xyz: np.ndarray, prepared: Any, T_world: np.ndarray,
                    restart_map: bool = False) -> None:
        """A frame the registrar placed (relative to a frame of the map: the map stays) or a lost frame placed by
        the prediction (``restart_map``: the map restarts from it) becomes the keyframe and joins the map."""
        self._wait_pending()
        frame, _ = self.map.downsample(xyz)
        if restart_map:
            self.map.reset(keep_threshold=True)
        self.map.update(frame, T_world)
        self._kf = _Keyframe(stamp_ns, T_world, xyz, prepared)

    def _bridge(self, stamp_ns: int, predicted: np.ndarray, dt: float, reason: str,
                result: RegistrationResult | None, xyz: np.ndarray | None = None,
                prepared: Any = None) -> OdometryStep:
        """The prediction: ``bridged`` within the horizon. Past it ``lost``, at the pose ICP onto the local map
        gives when it can (``_place_lost``); a frame with features (``prepared``; not a large-correction candidate,
        whose cross-check needs the trajectory as it is) re-anchors there."""
        last_ns, previous = self._last[0], self._last_pose
        if self.motion.within_horizon(self.config.odometry, dt):
            self._last_pose = predicted
            return OdometryStep(stamp_ns, BRIDGED, predicted, invert(previous) @ predicted, reason, result, 0.0,
                                last_ns, PREDICT, correction=self._take_correction())
        reason = f"{reason} ({dt:.2f} s without an accepted measurement, beyond max_bridge_sec)"
        pose, on_map = self._place_lost(xyz, predicted, dt) if xyz is not None else (predicted, False)
        if on_map:
            reason += "; placed where the local map puts it (ICP from the prediction, unconfirmed)"
        if prepared is not None:
            self._last, self._last_xyz = (stamp_ns, pose), xyz
            self._candidate = None
            self._relocalise(stamp_ns, xyz, prepared, pose, restart_map=not on_map)
        self._last_pose = pose
        return OdometryStep(stamp_ns, LOST, pose, invert(previous) @ pose, reason, result, 0.0, last_ns, PREDICT,
                            correction=self._take_correction())

    def _place_lost(self, xyz: np.ndarray, predicted: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        """Where a lost frame re-anchors: ICP onto the local map from the prediction, wide then fine, when it
        converges inside the tolerance around the prediction on a constraining geometry; else the prediction
        (the map restarts). The frame stays ``lost`` either way: nothing confirmed it."""
        if self.map.empty:
            return predicted, False
        tol = self.motion.tolerance(self.config.odometry, self._last[0], dt)
        frame, source = self.map.downsample(xyz)
        T, why = self.map.register(source, predicted, sigma=tol.dev_m / 3.0, frame=frame)
        if not why:
            T, why = self.map.register(source, T, frame=frame)
        dev_m, dev_deg = deviation(invert(predicted) @ T, np.eye(4))
        if why or dev_m > tol.dev_m or dev_deg > tol.dev_deg:
            return predicted, False
        return T, True

    # -- keyframe checks ------------------------------------------------------------------------------------------

    def _keyframe(self, stamp_ns: int, xyz: np.ndarray, T_world: np.ndarray, force: bool = False) -> None:
        """Start a keyframe check when the tracked frame is far enough from the keyframe (or ``force``), one at a
        time."""
        c = self.config.odometry
        if force and self._pending is not None:
            return  # a check is running: the tracking does not wait for a forced one (a busy live node)
        due = self._pending[1] if self._pending is not None else self._kf
        d = invert(due.T_world) @ T_world
        if (not force and np.linalg.norm(d[:3, 3]) < c.keyframe_distance_m
                and rotation_angle_deg(d[:3, :3]) < c.keyframe_rotation_deg
                and (stamp_ns - due.stamp_ns) * 1e-9 < c.keyframe_interval_sec):
            return
        # The next keyframe is due while the last check still runs (a busy CPU): wait for it, so that a check
        # lands at every keyframe and the global path's keyframe stays within ~2 keyframe distances.
        self._collect(block=True)
        old, T_world = self._kf, self._last[1]  # this frame's pose, moved if that check re-anchored
        new = _Keyframe(stamp_ns, T_world.copy(), xyz)
        self.counters["keyframes"] += 1
        if c.keyframe_check == "off":  # no check (the key's documented third value): the frame just becomes it
            self._kf = new
            return
        if c.keyframe_check == "sync":
            self._apply_check(new, old, self._check(new, old))
            return
        self._pending = (self._worker().submit(self._check, new, old), new, old)

    def _worker(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="hd2reg-keyframe-check")
        return self._pool

    def _check(self, new: _Keyframe, old: _Keyframe) -> tuple[Any, RegistrationResult, Decision | None]:
        """The registrar's keyframe motion and the evidence's decision on it (both poses are final when a check is
        submitted, so the worker scores them: the tracking thread only applies the outcome)."""
        tracked = invert(old.T_world) @ new.T_world
        guess = tracked if self.config.odometry.use_prior_as_initial_guess else None
        self._features(old)
        with self._lock:
            prepared = self.registrar.prepare(new.xyz)
            result = self.registrar.register_prepared(prepared, old.prepared, guess)
        decision = judge_correction(old.xyz, new.xyz, result.T_target_source, tracked, self._limits) \
            if result.success else None
        return prepared, result, decision

    def _collect(self, block: bool) -> None:
        """Apply a finished (``block``: the running) keyframe check; never while a large correction waits for its
        cross-check, whose triangle needs the trajectory as it was."""
        if self._pending is None or self._candidate is not None:
            return
        future, new, old = self._pending
        if not (block or future.done()):
            return
        self._pending = None
        self._apply_check(new, old, future.result())

    def _wait_pending(self) -> None:
        if self._pending is not None:
            future, _, _ = self._pending
            self._pending = None
            future.result()

    def _apply_check(self, new: _Keyframe, old: _Keyframe,
                     outcome: tuple[Any, RegistrationResult, Decision | None]) -> None:
        """Apply a keyframe check: correct the tracking only when the evidence prefers the registrar's motion
        (:func:`.keyframe_evidence.judge_correction`, scored by ``_check``)."""
        prepared, result, decision = outcome
        self.counters["registrar_calls"] += 1
        self.counters["keyframe_checks"] += 1
        if old is not self._kf:  # re-localised meanwhile: that keyframe is newer and placed by the registrar
            return
        new.prepared = prepared
        self._kf = new
        if not result.success:
            self.counters["keyframe_check_failures"] += 1
            self._note = f"keyframe check at {new.stamp_ns} failed ({result.reason}): tracking kept"
            return
        disagree = decision.dev_m > self._limits.base_m or decision.dev_deg > self._limits.base_deg
        self.counters["keyframe_disagreements"] += int(disagree)
        if not decision.apply:
            if disagree:  # an agreement within noise that the tracking keeps is no news
                self.counters["keyframe_corrections_refused"] += 1
                self._note = f"keyframe check at {new.stamp_ns}: {decision.why}"
            return
        # The map and the current pose move with the correction, rigidly. The fraction is taken in the new keyframe's frame (D: from its tracked pose to the registrar's), not of
        # the world-frame correction, whose translation carries the lever arm of a rotation about the origin.
        D = invert(invert(old.T_world) @ new.T_world) @ result.T_target_source
        correction = new.T_world @ scale_motion(D, decision.gain) @ invert(new.T_world)
        new.T_world = correction @ new.T_world
        last_ns, T_last = self._last
        self._last = (last_ns, correction @ T_last)
        self._last_target = None
        self.map.transform(correction)
        self.counters["keyframe_corrections"] += 1
        self.counters["keyframe_correction_max_m"] = max(self.counters["keyframe_correction_max_m"],
                                                          round(decision.dev_m, 3))
        self.counters["keyframe_correction_max_deg"] = max(self.counters["keyframe_correction_max_deg"],
                                                            round(decision.dev_deg, 3))
        self._correction = f"keyframe check at {new.stamp_ns}: {decision.why}"
