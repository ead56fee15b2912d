"""The HD2Reg registration engine: voxelise -> network -> global match on F^H -> local match on F^L -> SVD.

``HD2RegRegistrar(config).register(source, target) -> RegistrationResult`` with per-stage counts and timings.
The stages after the network are exposed as ``register_features`` so they can be tested with oracle descriptors
(no trained model needed) and reused with any descriptor source.

HD2Reg is global: an initial guess (the odometry's motion prior) never steers the matching. With
``hd2reg.refine: gicp`` and a guess given, a result that departs from the guess is cross-checked: GICP also runs
from the guess and the better-supported of the two (overlap fraction, then RMSE) is kept.

When the most supported coarse hypothesis fails the checks (degeneracy, acceptance), up to ``hd2reg.hypotheses -
1`` next distinct RANSAC hypotheses go through the same local stage, refinement and checks, and the accepted one
with the largest structure overlap is returned (``counts['hypothesis']``: its rank); the timings of a result are
its own hypothesis's. When every F^H hypothesis of a pair without an initial guess fails, ``hd2reg.
low_level_fallback`` matches the same keypoints by F^L and verifies that coarse stage's hypotheses the same way
(``counts['coarse_on_f_low']``: the result came from it; ``timings_ms['high_level_attempt']``: what the F^H stage
cost). Only refused pairs pay for it; with a guess (odometry) the refusal stands and the prior bridges it.

A cloud denser than ``hd2reg.network_points`` at the model's voxel goes through the network at a coarser voxel
(the model's x 4/3 or 5/3): its coordinates divided by that scale, which for KPConv's metric kernels and the
attention's scale-free kNN graph is the trained network with every radius scaled up (test_network_voxel.py).
The network's cost falls with its points; GICP, the degeneracy check and the acceptance evidence stay on the
cloud at the model's voxel, where the acceptance was calibrated. Measured with ``scripts/bench_registration.py
--stages`` and ``scripts/bench_sensors.py`` (docs/PERFORMANCE.md, docs/SENSORS.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import Config
from ..geometry.se3 import invert, rotation_angle_deg, transform_points
from ..geometry.subsample import grid_subsample
from ..model.packaged import resolve_checkpoint
from .acceptance import Evidence, ObjectSize, accept, alignment_evidence, transform_change
from .degeneracy import degeneracy_reason, point_to_plane_information
from .global_match import descriptor_matches, global_ransac, sample_by_score
from .local_match import fine_alignment, local_cell_matches
from .result import RegistrationResult
from .surface import Surface, gicp_align
from .threadpools import limit_blas_threads

SHIPPED_CHECKPOINT = resolve_checkpoint("")  # the default packaged model (model/packaged.py)


@dataclass
class HD2RegFrame:
    """A cloud prepared for registration: voxelised points (the network's layer 0) and, when the model's encoder
    is per cloud, its single-cloud pyramid and encoder features, so a frame is encoded once in odometry.

    ``geometry`` is the cloud at the model's voxel (GICP, normals, the acceptance evidence); ``points`` the same
    cloud at ``voxel_scale`` times that voxel, where a dense cloud meets ``hd2reg.network_points`` (else the same
    array as ``geometry``)."""

    points: np.ndarray  # (N, 3) float64, sensor frame
    prepare_ms: float
    geometry: np.ndarray | None = None  # (M, 3) float64 at the model's voxel; None: ``points``
    voxel_scale: float = 1.0  # of points / pyramid / encoding
    budget_scale: float = 1.0  # the scale the budget chose for this cloud
    levels: dict = field(default_factory=dict, repr=False)  # other scales built: {scale: (points, pyramid, encoding)}
    pyramid: Any = None  # Pyramid of this cloud alone
    encoding: Any = None  # Encoding of this cloud alone
    timings_ms: dict = field(default_factory=dict)  # pyramid / encoder time spent in prepare
    surface: Surface | None = field(default=None, repr=False)  # normals, trees, GICP covariances (first use)


def respread(s: np.ndarray) -> np.ndarray:
    """The released code's saliency re-spread: (s - mean) / std * 0.37 + mean, negatives set to 0.01."""
    std = s.std()
    out = (s - s.mean()) / std * 0.37 + s.mean() if std > 0 else s.copy()
    return np.where(out < 0, 0.01, out)


class HD2RegRegistrar:
    """HD2Reg global-to-local registration; ``prepare``/``register_prepared`` serve the odometry."""

    name = "hd2reg"

    def __init__(self, config: Config | None = None, model=None, model_config=None):
        """Loads ``config.hd2reg.checkpoint`` (or the shipped model) unless a model is given. With only a
        ``model_config`` (no model) the registrar does matching only: ``register_features``. numpy's BLAS runs on
        one thread from here on (``registration/threadpools.py``)."""
        limit_blas_threads()
        self.config = config or Config()
        self.device = None
        if model is None and model_config is None:
            from ..model.checkpoint import load_checkpoint, model_from_checkpoint
            from ..model.device import resolve_device

            path = resolve_checkpoint(self.config.hd2reg.checkpoint)
            self.device = resolve_device(self.config.hd2reg.device)
            model, model_config = model_from_checkpoint(load_checkpoint(path), self.device)
        elif model is not None:
            self.device = next(model.parameters()).device
            model_config = model_config or model.config
        self.model, self.model_config = model, model_config

    # -- preparation and network ----------------------------------------------------------------------------------
    @property
    def overlap_gate(self) -> float:
        """Distance [m] within which an aligned source point counts as overlapping the target (two voxels)."""
        return 2.0 * self.model_config.first_voxel

    @property
    def workers(self) -> int:
        """``registration.threads`` as the thread count of scipy / small_gicp (-1 = every core)."""
        return self.config.registration.threads or -1

    def _apply_torch_threads(self) -> None:
        # torch's pool is process-wide: follow the configured count (read per call, so a runtime change applies).
        import torch

        threads = self.config.registration.threads
        if threads and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)

    @property
    def pyramid_device(self):
        """Where pyramids are built: None (the host's kd-tree searches) for a model on the CPU, else the model's
        device (torch searches there, no host-to-device copy of the index matrices)."""
        return None if self.device is None or self.device.type == "cpu" else self.device

    @property
    def min_points(self) -> int:
        """Voxelised points a cloud needs before registration is attempted."""
        return max(self.config.hd2reg.min_coarse_inliers * 4, 50)

    def voxel_scales(self) -> list[float]:
        """Network voxels tried for a dense cloud, as multiples of the model's: 1, 4/3, 5/3, ... up to
        ``hd2reg.max_voxel_scale``."""
        steps = int(round((self.config.hd2reg.max_voxel_scale - 1.0) * 3.0, 6))
        return [1.0 + k / 3.0 for k in range(steps + 1)]

    def prepare(self, xyz: np.ndarray) -> HD2RegFrame:
        """Voxelise (at the model's voxel, and coarser for the network where the cloud is over the point budget);
        with a per-cloud encoder also build the cloud's pyramid and run the encoder once."""
        limit_blas_threads()
        t0 = time.perf_counter()
        geometry = grid_subsample(np.asarray(xyz, dtype=np.float64), self.model_config.first_voxel)
        scale, points = self._network_voxel(geometry)
        frame = HD2RegFrame(points, (time.perf_counter() - t0) * 1e3, geometry=geometry, voxel_scale=scale,
                            budget_scale=scale)
        self._encode(frame)
        return frame

    def _network_voxel(self, geometry: np.ndarray) -> tuple[float, np.ndarray]:
        """(voxel scale, layer-0 points) of a cloud under ``hd2reg.network_points``: the finest scale whose
        voxelisation meets the budget, the coarsest when none does. A function of the cloud alone, so a pair's
        result does not depend on what was registered before; a stream whose clouds straddle a step costs a
        re-encoding where two frames differ (``_same_voxel``). Only with ``hd2reg.refine: gicp``: the paper's
        pipeline ends on the SVD of the local F^L matches, whose precision is the network's voxel (on the 88
        held-out benchmark pairs 0.32 -> 0.44 deg, 6.5 -> 13 cm at the coarser voxel; with GICP unchanged)."""
        budget = self.config.hd2reg.network_points
        if not budget or self.config.hd2reg.refine != "gicp" or len(geometry) <= budget:
            return 1.0, geometry
        scales, points = self.voxel_scales(), geometry
        for scale in scales[1:]:
            points = self._at_scale(geometry, scale)
            if len(points) <= budget:
                return scale, points
        return scales[-1], points

    def _at_scale(self, geometry: np.ndarray, scale: float) -> np.ndarray:
        """The cloud at ``scale`` times the model's voxel (itself at 1)."""
        return geometry if scale == 1.0 else grid_subsample(geometry, scale * self.model_config.first_voxel)

    def _network_points(self, frame: HD2RegFrame) -> np.ndarray:
        """The frame's layer-0 points in the model's units: a voxel ``s`` times the model's seen as the model's
        own voxel (KPConv's kernels are in metres and the attention's kNN graph does not depend on scale, so
        the network on the cloud scaled by 1/s is the network with every radius scaled by s)."""
        return frame.points if frame.voxel_scale == 1.0 else frame.points / frame.voxel_scale

    def _encode(self, frame: HD2RegFrame) -> None:
        """With a per-cloud encoder: the frame's pyramid and encoder features (timed into ``frame.timings_ms``)."""
        import torch

        from ..model.device import synchronize
        from ..model.pyramid import build_cloud_pyramid

        if self.model is None or not self.model.encoder_is_per_cloud or len(frame.points) < self.min_points:
            frame.pyramid = frame.encoding = None
            return
        mc = self.model_config
        self._apply_torch_threads()
        t1 = time.perf_counter()
        frame.pyramid = build_cloud_pyramid(self._network_points(frame), mc.num_layers, mc.first_voxel,
                                            mc.conv_radius, mc.neighbor_limits, self.workers,
                                            self.pyramid_device).to(self.device)
        synchronize(self.device)
        t2 = time.perf_counter()
        with torch.no_grad():
            frame.encoding = self.model.encode(frame.pyramid)
        synchronize(self.device)
        for key, ms in (("pyramid", (t2 - t1) * 1e3), ("encoder", (time.perf_counter() - t2) * 1e3)):
            frame.timings_ms[key] = frame.timings_ms.get(key, 0.0) + ms

    def _use_scale(self, frame: HD2RegFrame, scale: float) -> None:
        """Switch the frame's network input to ``scale`` (voxelised from its geometry and encoded on first use; the
        scale it leaves is kept for the next pair)."""
        if frame.voxel_scale == scale:
            return
        frame.levels[frame.voxel_scale] = (frame.points, frame.pyramid, frame.encoding)
        if scale in frame.levels:
            frame.points, frame.pyramid, frame.encoding = frame.levels.pop(scale)
            frame.voxel_scale = scale
            return
        t0 = time.perf_counter()
        geometry = frame.points if frame.geometry is None else frame.geometry
        frame.geometry, frame.voxel_scale = geometry, scale
        frame.points = self._at_scale(geometry, scale)
        frame.prepare_ms += (time.perf_counter() - t0) * 1e3
        self._encode(frame)

    def _same_voxel(self, source: HD2RegFrame, target: HD2RegFrame) -> float:
        """Both frames at one network voxel, the finer of their budgets' (descriptors compare only at one scale);
        returns it. A frame switched finer keeps its own scale too, so in odometry the next pair is not held at
        the finer one."""
        scale = min(source.budget_scale, target.budget_scale)
        for frame in (source, target):
            self._use_scale(frame, scale)
        return scale

    def features(self, source: HD2RegFrame, target: HD2RegFrame,
                 same_voxel: bool = True) -> tuple[dict, dict, dict]:
        """Network outputs split per cloud (numpy) and timings: ({key: (N, ...)}, {key: (M, ...)}, timings).

        Frames with their own encoding are stacked and only the pair part (attention, decoders) runs; otherwise
        the pair pyramid is built and the whole network runs on it. ``same_voxel``: first bring both frames to
        the pair's network voxel (False: the caller did).
        """
        import torch

        from ..model.device import synchronize
        from ..model.hd2reg import stack_encodings
        from ..model.pyramid import build_pyramid, stack_pyramids

        if self.model is None:
            raise ValueError("this registrar was built for matching only (no network)")
        mc = self.model_config
        if same_voxel:
            self._same_voxel(source, target)
        self._apply_torch_threads()
        t0 = time.perf_counter()
        with torch.no_grad():
            if source.encoding is not None and target.encoding is not None:
                pyramid = stack_pyramids(source.pyramid, target.pyramid)
                out = self.model.decode(pyramid, stack_encodings(source.encoding, target.encoding))
                synchronize(self.device)
                timings = {"network": (time.perf_counter() - t0) * 1e3}
            else:
                pyramid = build_pyramid(self._network_points(source), self._network_points(target),
                                        mc.num_layers, mc.first_voxel, mc.conv_radius, mc.neighbor_limits,
                                        self.workers, self.pyramid_device)
                synchronize(self.device)
                t1 = time.perf_counter()
                out = self.model(pyramid.to(self.device))
                synchronize(self.device)
                timings = {"pyramid": (t1 - t0) * 1e3, "network": (time.perf_counter() - t1) * 1e3}
        ns = len(source.points)
        arrays = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in out.items()}
        return {k: v[:ns] for k, v in arrays.items()}, {k: v[ns:] for k, v in arrays.items()}, timings

    def register(self, source_xyz: np.ndarray, target_xyz: np.ndarray,
                 initial_guess: np.ndarray | None = None) -> RegistrationResult:
        """source_xyz, target_xyz: (N, 3) sensor frames. Returns T_target_source."""
        return self.register_prepared(self.prepare(source_xyz), self.prepare(target_xyz), initial_guess)

    def register_prepared(self, source: HD2RegFrame, target: HD2RegFrame,
                          initial_guess: np.ndarray | None = None) -> RegistrationResult:
        """source, target: prepared frames. ``initial_guess`` (T_target_source, e.g. the motion prior) only
        cross-checks a result that departs from it (module docstring); it never steers the matching.

        A pair matched at a coarser network voxel (``hd2reg.network_points``) that fails is matched again at
        the model's voxel: the budget buys time on the pairs that register, never a refusal the model's voxel
        would not give (``counts['voxel_scale']``: the scale of the result; ``timings_ms['coarse_attempt']``:
        the failed attempt's time)."""
        limit_blas_threads()
        t0 = time.perf_counter()
        scale = self._same_voxel(source, target)
        result = self._register_at_scale(source, target, initial_guess, low_level_fallback=scale == 1.0)
        if result.success or scale == 1.0:
            result.counts["voxel_scale"] = scale
            return result
        coarse_ms = (time.perf_counter() - t0) * 1e3
        self._use_scale(source, 1.0)
        self._use_scale(target, 1.0)
        retry = self._register_at_scale(source, target, initial_guess, low_level_fallback=True)
        retry.counts.update(voxel_scale=1.0, coarse_voxel_scale=scale)
        retry.timings_ms["coarse_attempt"] = coarse_ms
        return retry

    def _register_at_scale(self, source: HD2RegFrame, target: HD2RegFrame, initial_guess: np.ndarray | None,
                           low_level_fallback: bool) -> RegistrationResult:
        """One attempt with the frames at their current network voxel; ``low_level_fallback``: whether F^L may
        follow F^H there (only at the model's voxel: a coarser voxel's refusal goes to F^H at the model's voxel
        first, which on Mid-360-like dev pairs got right what F^L at the coarser voxel got wrong)."""
        # Each frame's own preparation (voxelise, pyramid, encoder) is reported in full, also when odometry did
        # it one call earlier for the previous pair.
        timings = {"prepare": source.prepare_ms + target.prepare_ms}
        for key in ("pyramid", "encoder"):
            spent = source.timings_ms.get(key, 0.0) + target.timings_ms.get(key, 0.0)
            if spent:
                timings[key] = spent
        for name, frame in (("source", source), ("target", target)):
            if len(frame.points) < self.min_points:
                return RegistrationResult.failure(f"too few {name} points after voxelisation "
                                                  f"({len(frame.points)} < {self.min_points})", timings_ms=timings)
        fs, ft, t_net = self.features(source, target, same_voxel=False)
        timings.update({k: timings.get(k, 0.0) + v for k, v in t_net.items()})
        # The surface is kept on the frame: in odometry this source is the next pair's target.
        t0 = time.perf_counter()
        for frame in (source, target):
            if frame.surface is None:
                frame.surface = self.surface(frame.points if frame.geometry is None else frame.geometry)
            # Built here so that the "normals" timing holds them (with the GICP covariances: one small_gicp pass).
            _ = frame.surface.normals
        timings["normals"] = (time.perf_counter() - t0) * 1e3
        result = self.register_features(source.points, target.points, fs, ft, initial_guess=initial_guess,
                                        low_level_fallback=low_level_fallback,
                                        source_surface=source.surface, target_surface=target.surface)
        result.timings_ms = {**timings, **result.timings_ms}
        return result

    # -- matching (no network) ------------------------------------------------------------------------------------
    def surface(self, points: np.ndarray) -> Surface:
        """The lazily built normals / trees / GICP covariances of voxelised points (``registration/surface.py``)."""
        return Surface(points, threads=self.config.registration.threads,
                       gicp_neighbors=self.config.hd2reg.gicp_neighbors)

    def register_features(self, src: np.ndarray, tgt: np.ndarray, fs: dict, ft: dict,
                          initial_guess: np.ndarray | None = None, source_surface: Surface | None = None,
                          target_surface: Surface | None = None, low_level_fallback: bool = True
                          ) -> RegistrationResult:
        """Global-to-local matching given per-point outputs.

        src (N, 3), tgt (M, 3) float64; fs/ft: dicts with f_low (·, C), f_high (·, C) unit descriptors and
        s_low, s_high, overlap (·,) in [0, 1]; initial_guess (4, 4) T_target_source for the cross-check of the
        module docstring; source_surface / target_surface: the clouds' :class:`Surface` (normals for the
        degeneracy check and the acceptance evidence, trees, GICP covariances), built on src / tgt here when None
        (a prepared frame keeps its own, on its cloud at the model's voxel, which may be finer than src / tgt:
        the geometry after the match is judged on it, as the acceptance was calibrated). The result carries its
        acceptance evidence (``registration/acceptance.py``) and fails with an ``"acceptance: ..."`` reason when
        a test fails. ``low_level_fallback``: False keeps this call to F^H whatever ``hd2reg.low_level_fallback``
        says (a coarser network voxel's attempt).
        """
        limit_blas_threads()
        c = self.config.hd2reg
        rng = np.random.default_rng(self.config.registration.seed)
        timings: dict[str, float] = {}
        counts = {"source_points": len(src), "target_points": len(tgt)}

        t0 = time.perf_counter()
        sal_s, sal_t = (respread(fs["s_high"]), respread(ft["s_high"])) if c.respread_saliency else \
            (fs["s_high"], ft["s_high"])
        ks = sample_by_score(fs["overlap"] * sal_s, c.keypoints, rng)
        kt = sample_by_score(ft["overlap"] * sal_t, c.keypoints, rng)
        timings["matching"] = (time.perf_counter() - t0) * 1e3
        counts.update(keypoints_source=len(ks), keypoints_target=len(kt))
        surfaces = {"source_surface": source_surface, "target_surface": target_surface}
        # With a prior (odometry) a refusal is bridged by the motion model and counted, so the riskier second
        # chance is not taken: each verified hypothesis is one more chance for the acceptance to miss.
        fallback = c.low_level_fallback and low_level_fallback and initial_guess is None
        t_high = time.perf_counter()
        first = self._coarse_to_fine("f_high", src, tgt, fs, ft, ks, kt, counts, timings, initial_guess, surfaces)
        if first.success or not fallback:
            return first
        # Every F^H hypothesis failed its checks: the same keypoints matched by F^L, through the same stages. On
        # narrow-field-of-view pairs turned away F^L often holds the right hypothesis F^H lacks (docs/SENSORS.md).
        high_ms = (time.perf_counter() - t_high) * 1e3  # every F^H hypothesis verified
        low = self._coarse_to_fine("f_low", src, tgt, fs, ft, ks, kt, counts, timings, initial_guess, surfaces)
        if not low.success:
            first.counts["f_low_tried"] = 1
            return first
        low.counts["coarse_on_f_low"] = 1
        low.timings_ms["high_level_attempt"] = high_ms
        return low

    def _coarse_to_fine(self, level: str, src: np.ndarray, tgt: np.ndarray, fs: dict, ft: dict, ks: np.ndarray,
                        kt: np.ndarray, counts: dict, timings: dict, initial_guess: np.ndarray | None,
                        surfaces: dict) -> RegistrationResult:
        """The keypoints matched by one descriptor level (``'f_high'``, the paper's F^H, or ``'f_low'``), coarse
        RANSAC, then its hypotheses verified in turn: the accepted one with the largest structure overlap, else
        the first hypothesis's failure. ``surfaces``: the two clouds' :class:`Surface`, built on first need and
        kept there for the next level."""
        c = self.config.hd2reg
        counts, timings = dict(counts), dict(timings)
        sampling_ms = timings["matching"]  # the keypoints' draw, shared by both levels
        t0 = time.perf_counter()
        pairs = descriptor_matches(fs[level][ks], ft[level][kt], mutual=c.mutual)
        timings["matching"] = sampling_ms + (time.perf_counter() - t0) * 1e3
        extra = {"hypotheses": c.hypotheses} if c.ransac == "numpy" else {}
        coarse = global_ransac(c.ransac, src[ks], tgt[kt], pairs, c.ransac_distance, ransac_n=3,
                               max_iterations=c.ransac_max_iterations, confidence=c.ransac_confidence,
                               seed=self.config.registration.seed, **extra)
        timings["global"] = sampling_ms + (time.perf_counter() - t0) * 1e3  # matching + RANSAC
        counts.update(coarse_matches=len(pairs), coarse_inliers=len(coarse.inliers))
        if len(coarse.inliers) < c.min_coarse_inliers:
            evidence = self._coarse_evidence(coarse, ks, kt, fs, ft, len(src), len(pairs))
            return RegistrationResult.failure(
                f"coarse stage has too little support ({len(coarse.inliers)} inliers < {c.min_coarse_inliers})",
                fitness=coarse.fitness, counts=counts, timings_ms=timings, evidence=evidence.as_dict())
        surfaces["source_surface"] = surfaces["source_surface"] or self.surface(src)
        surfaces["target_surface"] = surfaces["target_surface"] or self.surface(tgt)
        verify = (lambda match: self._verify(match, src, tgt, fs, ft, ks, kt, len(pairs), dict(counts),
                                             dict(timings), initial_guess, **surfaces))
        first = verify(coarse)
        if first.success or not coarse.alternatives:
            return first
        # The most supported hypothesis failed its checks: the next distinct ones, each through the same local
        # stage, refinement and acceptance; the accepted one with the largest structure overlap wins.
        accepted = []
        for rank, match in enumerate(coarse.alternatives, start=1):
            if len(match.inliers) < c.min_coarse_inliers:
                break  # most inliers first: the rest have fewer
            result = verify(match)
            result.counts["hypothesis"] = rank
            if result.success:
                accepted.append(result)
        first.counts["hypotheses_tried"] = 1 + len(coarse.alternatives)
        if not accepted:
            return first
        best = max(accepted, key=lambda r: r.evidence["structure_overlap"])
        best.counts["hypotheses_tried"] = first.counts["hypotheses_tried"]
        return best

    @staticmethod
    def _coarse_evidence(coarse, ks: np.ndarray, kt: np.ndarray, fs: dict, ft: dict, n_source: int,
                         n_pairs: int) -> Evidence:
        """The coarse stage's share of the acceptance evidence for one RANSAC hypothesis."""
        evidence = Evidence(backend=HD2RegRegistrar.name, source_points=n_source,
                            coarse_inliers=len(coarse.inliers),
                            coarse_inlier_ratio=len(coarse.inliers) / n_pairs if n_pairs else 0.0)
        if len(coarse.inliers):
            i_s, i_t = ks[coarse.inliers[:, 0]], kt[coarse.inliers[:, 1]]
            evidence.inlier_overlap_score = float(np.mean(np.concatenate([fs["overlap"][i_s], ft["overlap"][i_t]])))
            evidence.inlier_saliency = float(np.mean(np.concatenate([fs["s_high"][i_s], ft["s_high"][i_t]])))
        return evidence

    def _verify(self, coarse, src: np.ndarray, tgt: np.ndarray, fs: dict, ft: dict, ks: np.ndarray,
                kt: np.ndarray, n_pairs: int, counts: dict, timings: dict, initial_guess: np.ndarray | None,
                source_surface: Surface, target_surface: Surface) -> RegistrationResult:
        """One coarse hypothesis through the local stage (F^L in local cells, weighted SVD), the refinement and
        the checks (degeneracy, acceptance): the result, failed with its reason when a check fails."""
        c = self.config.hd2reg
        evidence = self._coarse_evidence(coarse, ks, kt, fs, ft, len(src), n_pairs)
        t0 = time.perf_counter()
        anchors = np.column_stack([ks[coarse.inliers[:, 0]], kt[coarse.inliers[:, 1]]])
        fine_pairs = local_cell_matches(src, tgt, fs["f_low"], ft["f_low"], anchors, coarse.T_target_source,
                                        c.cell_radius, c.fine_gate)
        scores = (fs["s_low"][fine_pairs[:, 0]] * ft["s_low"][fine_pairs[:, 1]] *
                  fs["overlap"][fine_pairs[:, 0]] * ft["overlap"][fine_pairs[:, 1]])
        local = fine_alignment(src, tgt, fine_pairs, scores, coarse.T_target_source, c.fine_max_pairs,
                               c.min_fine_pairs, c.weighted_svd)
        T = local.T_target_source
        timings["local"] = timings.get("local", 0.0) + (time.perf_counter() - t0) * 1e3
        counts.update(coarse_inliers=len(coarse.inliers), fine_matches=len(fine_pairs),
                      fine_pairs_used=len(local.pairs), fine_fallback=int(local.used_fallback))

        tree = target_surface.tree
        if c.refine == "gicp":
            t0 = time.perf_counter()
            gate = 2.0 * self.model_config.first_voxel
            T = gicp_align(source_surface, target_surface, T, gate)
            counts["from_initial_guess"] = 0
            if initial_guess is not None and self._departs(T, initial_guess):
                T_prior = gicp_align(source_surface, target_surface, initial_guess, gate)
                geometry = source_surface.points
                if self._support(tree, geometry, T_prior) > self._support(tree, geometry, T):
                    T = T_prior
                    counts["from_initial_guess"] = 1
            timings["refine"] = (time.perf_counter() - t0) * 1e3

        # Geometry check on the scene overlap (every source point with a target point within two voxels after
        # alignment), not on the fitted pairs: a plane or a corridor gives a transform that is arbitrary along its
        # free directions, whatever the descriptors say, while fine pairs clustered on a few surfaces of a
        # well-constrained scene do not (test_matches_on_one_plane_of_a_constrained_scene_are_not_degenerate).
        t0 = time.perf_counter()
        warped = transform_points(T, source_surface.points)
        target_normals = target_surface.normals
        geo = alignment_evidence(tree, warped, self.overlap_gate, target_normals, source_surface.normals, T[:3, :3],
                                 self.workers, ObjectSize.of(self.config, with_prior=initial_guess is not None))
        overlap, nn = geo.overlap_mask, geo.nn
        counts["overlap_points"] = int(overlap.sum())
        info = point_to_plane_information(warped[overlap], target_normals[nn[overlap]]) if overlap.sum() >= 6 \
            else None
        evidence.overlap, evidence.overlap_rmse = geo.overlap, geo.overlap_rmse
        evidence.structure_points, evidence.structure_overlap = geo.structure_points, geo.structure_overlap
        evidence.visible_structure_points = geo.visible_structure_points
        evidence.visible_structure_overlap = geo.visible_structure_overlap
        evidence.free_space_violation = geo.free_space_violation
        evidence.free_space_violation_all, evidence.object_clusters = geo.free_space_violation_all, geo.object_clusters
        evidence.normal_agreement = geo.normal_agreement
        if len(fine_pairs):
            gap = np.linalg.norm(transform_points(T, src[fine_pairs[:, 0]]) - tgt[fine_pairs[:, 1]], axis=1)
            evidence.fine_inliers = int(np.sum(gap < self.overlap_gate))
            evidence.fine_inlier_ratio = evidence.fine_inliers / len(fine_pairs)
        else:
            evidence.fine_inlier_ratio = 0.0
        # How far the refinement moved its start: the coarse transform, or the prior when that result was kept.
        start = initial_guess if counts.get("from_initial_guess") else coarse.T_target_source
        evidence.coarse_final_deg, evidence.coarse_final_m = transform_change(start, T)
        timings["acceptance"] = (time.perf_counter() - t0) * 1e3
        kwargs = dict(fitness=coarse.fitness, inlier_rmse=geo.overlap_rmse, information=info, counts=counts,
                      timings_ms=timings, evidence=evidence.as_dict())
        reason = degeneracy_reason(info) or accept(evidence, self.config, with_prior=initial_guess is not None)
        if reason:
            return RegistrationResult.failure(reason, **kwargs)
        return RegistrationResult(T_target_source=T, success=True,
                                  reason=local.reason if local.used_fallback else "", **kwargs)

    def _departs(self, T: np.ndarray, guess: np.ndarray) -> bool:
        """Whether T and the guess differ by more than the fine gate or 1 deg (GICP from both would then not
        meet in one basin)."""
        delta = invert(np.asarray(guess, dtype=np.float64)) @ T
        return bool(np.linalg.norm(delta[:3, 3]) > self.config.hd2reg.fine_gate
                    or rotation_angle_deg(delta[:3, :3]) > 1.0)

    def _support(self, tree, src: np.ndarray, T: np.ndarray) -> tuple[float, float]:
        """(fraction of source points within the overlap gate, -RMSE of those): larger is better supported."""
        dist, _ = tree.query(transform_points(T, src), distance_upper_bound=self.overlap_gate, workers=self.workers)
        inside = np.isfinite(dist)
        if not inside.any():
            return 0.0, float("-inf")
        return round(float(inside.mean()), 3), -float(np.sqrt(np.mean(dist[inside] ** 2)))
