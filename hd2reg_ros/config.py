"""The one typed configuration schema (pydantic), by concern, as KISS-ICP does.

The same models feed the CLI (``--config file.yaml``), the ROS node (one declared parameter per leaf, named
``group.key``) and the YAML files in ``config/``. Unknown keys are rejected, not ignored, so a typo in a YAML file
is an error with the key's name rather than a silently unused setting.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class PreprocessConfig(_Section):
    """Cleaning applied to every incoming cloud, in the sensor frame, before registration."""

    min_range: float = Field(1.0, ge=0.0, description="drop points closer than this to the sensor [m] (ego vehicle)")
    max_range: float = Field(100.0, gt=0.0, description="drop points farther than this [m]")
    max_points: int = Field(0, ge=0, description="random cap on points after cropping (0 = no cap)")
    min_points: int = Field(200, ge=3, description="fewer points than this after cleaning: reject the frame")
    deskew: Literal["auto", "on", "off"] = Field(
        "auto", description="odometry: move each point to the frame stamp's pose with the motion model's velocity "
                            "and the cloud's per-point times (auto: when the cloud has them; on: require them, a "
                            "frame without is rejected; off: ignore them)")

    @model_validator(mode="after")
    def _ranges(self) -> "PreprocessConfig":
        if self.max_range <= self.min_range:
            raise ValueError(f"max_range ({self.max_range}) must exceed min_range ({self.min_range})")
        return self


class FpfhConfig(_Section):
    """Classical baseline: Open3D FPFH + feature RANSAC, then point-to-plane ICP."""

    voxel_size: float = Field(0.5, gt=0.0, description="voxel for FPFH features and RANSAC [m]")
    normal_radius: float = Field(1.0, gt=0.0, description="normal estimation radius [m]")
    feature_radius: float = Field(2.5, gt=0.0, description="FPFH radius [m]")
    ransac_distance: float = Field(0.75, gt=0.0, description="RANSAC inlier distance [m]")
    ransac_max_iterations: int = Field(100_000, ge=1000, description="RANSAC iteration cap")
    ransac_confidence: float = Field(0.999, gt=0.0, lt=1.0, description="RANSAC stop confidence")
    mutual_filter: bool = Field(True, description="keep only mutual nearest FPFH matches")
    icp_voxel_size: float = Field(0.3, gt=0.0, description="voxel for the ICP refinement [m]")
    icp_distance: float = Field(1.0, gt=0.0, description="ICP max correspondence distance [m]")
    icp_max_iterations: int = Field(50, ge=1, description="ICP iteration cap")
    min_fitness: float = Field(0.2, ge=0.0, le=1.0,
                               description="ICP fitness (inlier fraction of source) below this is a failure")


class OdometryConfig(_Section):
    """Consecutive-frame odometry: a motion model in time (constant twist from the header stamps) predicts,
    bounds and bridges; nothing here counts frames (``step`` only selects which frames the node / CLI feed).

    Deviation tolerance over dt seconds from the last accepted frame, translation and rotation alike:
    ``min(base * (1 + dt / dt_v) + accel * (dt^2 / 2 + dt * lag), max_deviation)`` (dt_v: the interval the twist
    was measured over, lag: its age; hd2reg_ros/odometry/motion_model.py). Beyond it a result is a large
    correction, accepted only when the next frame's cross-check confirms it. Defaults for a car LiDAR at 10 Hz,
    checked on the synthetic drives (5-15 m/s, accelerations up to 3.1 m/s^2 and 8.3 deg/s^2 measured on seeds
    990, 991, 3, 7, 12): the constant-twist prediction there is off by at most 0.03 m / 0.08 deg over 0.1 s,
    0.77 m / 1.7 deg over 0.5 s and 3.0 m / 5.2 deg over 1 s, under the tolerances 0.24 m / 0.7 deg, 1.2 m /
    3.1 deg and 4.0 m / 8.0 deg these defaults give (every frame, every 5th, ~1 Hz); over 1.5 s it is off by up
    to 6.4 m / 9.4 deg, beyond the caps, hence the horizon.
    """

    strategy: Literal["tracked", "every_frame"] = Field(
        "tracked", description="tracked: every frame registered to a local map (KISS-ICP's voxel map and robust "
                               "ICP from the motion model's prediction), HD2Reg at start-up, on every tracking "
                               "rejection and as a check at keyframes; every_frame: the paper's pipeline on every "
                               "consecutive pair")
    step: int = Field(1, ge=1, description="register every K-th frame (the node and the CLI select them; the "
                                           "motion model sees only the stamps)")
    track_voxel_m: float = Field(1.0, gt=0.0, description="tracked: voxel of the local map; the scan is "
                                                          "subsampled at 0.5x (map) and 1.5x (ICP) of it (KISS-ICP: "
                                                          "max range / 100) [m]")
    track_refine: Literal["none", "vgicp"] = Field("none", description="tracked: refine the ICP onto the local "
                                                                        "map by VGICP onto a Gaussian voxel map "
                                                                        "beside it (hand-held and Livox-style "
                                                                        "scans: config/handheld.yaml) or not")
    deskew_refine: Literal["none", "split"] = Field("none", description="tracked, sweeps with per-point times: "
                                                                        "measure each sweep's own twist from its "
                                                                        "earlier and later halves on the local "
                                                                        "map and deskew it again (hand-held "
                                                                        "turns: config/handheld.yaml) or keep the "
                                                                        "motion model's")
    track_max_points_per_voxel: int = Field(20, ge=1, description="tracked: points kept per map voxel (bounds "
                                                                  "the map with preprocess.max_range)")
    track_gap_check_sec: float = Field(0.3, gt=0.0, description="tracked: a frame later than this after the "
                                                                "last accepted one is tracked from a wide ICP "
                                                                "kernel and checked by HD2Reg at once (a "
                                                                "keyframe) [s]")
    track_max_gap_sec: float = Field(1.5, gt=0.0, description="tracked: ... and beyond this HD2Reg places it "
                                                              "(3 s let a wide ICP 5 m off through after the "
                                                              "demo's start-up, where the prediction came from "
                                                              "one 0.1 s interval) [s]")
    keyframe_distance_m: float = Field(20.0, gt=0.0, description="tracked: a new keyframe (HD2Reg check of the "
                                                                 "tracking) after this travel; 20 m halves the "
                                                                 "checks of 10 m at the same drift on the held-out "
                                                                 "sequences (scripts/bench_odometry_gate.py --set "
                                                                 "odometry.keyframe_distance_m=10) [m]")
    keyframe_rotation_deg: float = Field(30.0, gt=0.0, description="tracked: ... or after this rotation [deg]")
    keyframe_interval_sec: float = Field(5.0, gt=0.0, description="tracked: ... or after this time [s]")
    keyframe_correction_max_pct: float = Field(3.0, ge=0.0, description="tracked: a plausible tracking drift "
                                               "between keyframes is 3x the base tolerances plus this percentage "
                                               "of their distance; a keyframe check beyond it corrects the "
                                               "tracking only when its pose fits the keyframe pair clearly better "
                                               "(odometry/keyframe_evidence.py) [%]")
    keyframe_correction_max_deg_per_m: float = Field(0.05, ge=0.0, description="tracked: ... and this rotation "
                                                     "per metre between the keyframes [deg/m]")
    keyframe_correction_gain: float = Field(0.0, ge=0.0, le=1.0, description="tracked: the fraction of such a "
                                            "plausible correction applied (two estimates of the keyframe motion "
                                            "fused: 1 chains the keyframes on the registrar, 0 keeps the "
                                            "tracking and leaves the registrar to catch jumps; "
                                            "odometry/keyframe_evidence.py says why 0)")
    keyframe_check: Literal["async", "sync", "off"] = Field(
        "async", description="tracked: the HD2Reg check at keyframes runs beside the tracking (async: the answer "
                             "lands a few frames later, latency stays the tracking's), inline (sync: "
                             "deterministic, that frame pays HD2Reg's time) or not at all; HD2Reg's result "
                             "corrects the tracking only when the evidence prefers it (keyframe_correction_*)")
    max_speed_mps: float = Field(50.0, gt=0.0, description="absolute limit: faster motion is implausible "
                                                           "(180 km/h; 5 m per frame at 10 Hz) [m/s]")
    max_angular_rate_dps: float = Field(90.0, gt=0.0, description="absolute limit: faster rotation is implausible "
                                                                  "(a car's yaw rate stays under ~60 deg/s even in a "
                                                                  "tight turn) [deg/s]")
    max_accel_mps2: float = Field(4.0, gt=0.0, description="acceleration bound of the translation tolerance around "
                                                           "the prediction (normal driving; harder manoeuvres "
                                                           "pass the large-correction cross-check) [m/s^2]")
    max_angular_accel_dps2: float = Field(10.0, gt=0.0, description="angular-acceleration bound of the rotation "
                                                                    "tolerance around the prediction (turn-ins, "
                                                                    "body sway) [deg/s^2]")
    base_translation_m: float = Field(0.1, gt=0.0, description="registration noise of one result: the tolerance "
                                                               "at dt -> 0 is twice this (result + twist); 3x "
                                                               "closes the cross-check's triangle [m]")
    base_rotation_deg: float = Field(0.3, gt=0.0, description="registration noise of one result, rotation (GICP "
                                                              "and FPFH stay far below; the SVD-only pipeline's "
                                                              "tail is bridged) [deg]")
    max_deviation_m: float = Field(4.0, gt=0.0, description="cap of the translation tolerance: farther from the "
                                                            "prediction is a large correction, whatever the "
                                                            "interval [m]")
    max_deviation_deg: float = Field(8.0, gt=0.0, description="cap of the rotation tolerance [deg]")
    max_bridge_sec: float = Field(1.5, gt=0.0, description="horizon of the prediction: rejected frames within this "
                                                           "time of the last accepted one get the prediction "
                                                           "(bridged), later ones are lost and re-anchor, and a "
                                                           "result later than this needs the cross-check; covers a "
                                                           "node answering at ~1 Hz with jitter (3 s lets a wrong "
                                                           "result inside the 4 m cap through: test_odometry) [s]")
    use_prior_as_initial_guess: bool = Field(True, description="also refine from the motion prior and keep the "
                                                               "better-supported of the two results (fpfh: "
                                                               "always; hd2reg with refine gicp: when its result "
                                                               "departs from the prior; hd2reg with refine none: "
                                                               "no effect, the paper's pipeline is global)")


class ModelConfig(_Section):
    """HD2Reg network (KPConv-FCN + overlap attention + two descriptor levels). Presets: ``lidar`` (the defaults),
    ``indoor``.

    Widths follow the reference's block list from one knob, ``first_feats_dim`` f: encoder widths f/2, f, 2f, 4f,
    8f (the reference: f = 128 indoor, 256 KITTI); ``gnn_feats_dim`` is the attention width (reference 256).
    """

    name: Literal["lidar", "indoor"] = Field("lidar", description="named preset the values came from")
    num_layers: int = Field(4, ge=2, le=6, description="pyramid layers")
    first_voxel: float = Field(0.3, gt=0.0, description="layer-0 voxel dl_0 [m]; the input is voxelised to it")
    conv_radius: float = Field(4.25, gt=0.0, description="KPConv radius r_l = conv_radius * dl_l")
    kp_extent: float = Field(2.0, gt=0.0, description="kernel influence extent sigma_l = kp_extent * dl_l")
    num_kernel_points: int = Field(15, ge=2, description="kernel points (one at the centre)")
    first_feats_dim: int = Field(32, ge=8, description="width knob f of the encoder (light default 32)")
    final_feats_dim: int = Field(32, ge=4, description="F^L and F^H descriptor dimension")
    gnn_feats_dim: int = Field(64, ge=8, description="overlap-attention width")
    dgcnn_k: int = Field(10, ge=1, description="kNN of the self (EdgeConv) layers")
    num_heads: int = Field(4, ge=1, description="heads of the cross-attention")
    norm: Literal["instance", "cloud_instance", "batch"] = Field(
        "cloud_instance", description="normalisation of the KPConv blocks: 'instance' over the stacked pair (the "
                                      "reference), 'cloud_instance' per cloud (lets odometry encode each frame "
                                      "once)")
    kernel_seed: int = Field(0, ge=0, description="seed of the kernel point rotations")
    neighbor_limits: list[int] = Field(default_factory=list,
                                       description="per-layer neighbour caps (calibrated from data, stored "
                                                   "with the model; empty = not calibrated yet)")

    @classmethod
    def lidar(cls, **overrides: Any) -> "ModelConfig":
        return cls(**{"name": "lidar", "first_voxel": 0.3, "conv_radius": 4.25, "first_feats_dim": 32,
                      "gnn_feats_dim": 64, "norm": "cloud_instance", **overrides})

    @classmethod
    def indoor(cls, **overrides: Any) -> "ModelConfig":
        return cls(**{"name": "indoor", "first_voxel": 0.025, "conv_radius": 2.5, "first_feats_dim": 128,
                      "gnn_feats_dim": 256, "norm": "instance", **overrides})


class HD2RegConfig(_Section):
    """HD2Reg global-to-local matching (network -> RANSAC on F^H keypoints -> F^L in local cells -> SVD)."""

    checkpoint: str = Field("", description="model checkpoint file, or a packaged model by name (lidar, lidar_v2: "
                            "docs/MODELS.md); empty = the default packaged model")
    device: Literal["auto", "cpu", "cuda"] = Field("cpu", description="where the network runs")
    keypoints: int = Field(2000, ge=10, description="high-level keypoints sampled per cloud, p ~ O * S^H")
    respread_saliency: bool = Field(False, description="re-spread S^H per cloud as the released code does")
    mutual: bool = Field(False, description="mutual nearest F^H matches only")
    ransac: Literal["open3d", "numpy"] = Field("numpy", description="coarse RANSAC: the vectorised numpy one "
                                                                   "(same RR, ~25 % less time: scripts/"
                                                                   "bench_registration.py --sweep) or Open3D's; "
                                                                   "both refit on their inliers")
    ransac_distance: float = Field(0.6, gt=0.0, description="coarse RANSAC inlier distance [m]")
    ransac_max_iterations: int = Field(200_000, ge=100, description="coarse RANSAC iteration cap (an easy pair "
                                                                    "stops far earlier at ransac_confidence; 50k "
                                                                    "cost Livox-style pairs 3-4 of 64 on the dev "
                                                                    "worlds: docs/SENSORS.md)")
    ransac_confidence: float = Field(0.9999, gt=0.0, lt=1.0, description="coarse RANSAC stop confidence")
    min_coarse_inliers: int = Field(8, ge=3, description="fewer coarse inliers: report failure")
    hypotheses: int = Field(10, ge=1, le=20, description="coarse hypotheses verified (numpy RANSAC): when the most "
                                                        "supported one fails the checks, the next distinct ones "
                                                        "go through the local stage and the acceptance too")
    low_level_fallback: bool = Field(True, description="when every F^H hypothesis of a pair without an initial "
                                                       "guess fails the checks, match the same keypoints by F^L "
                                                       "and verify that RANSAC's hypotheses the same way (only "
                                                       "refused pairs pay; with a guess, e.g. odometry's prior, "
                                                       "the refusal stands). false: the paper's F^H-only global "
                                                       "stage")
    cell_radius: float = Field(1.5, gt=0.0, description="local cell radius around each coarse inlier [m]")
    fine_gate: float = Field(0.45, gt=0.0, description="fine matches farther apart after the coarse "
                                                       "transform are dropped [m]")
    fine_max_pairs: int = Field(2000, ge=3, description="best-scored fine pairs kept for the SVD")
    min_fine_pairs: int = Field(20, ge=3, description="fewer fine pairs: keep the coarse transform")
    weighted_svd: bool = Field(True, description="weight the SVD by S^L * O of both points")
    refine: Literal["none", "gicp"] = Field("gicp", description="small_gicp GICP from the local stage's result "
                                                                "('none': the paper's pipeline, SVD last)")
    gicp_neighbors: int = Field(20, ge=5, description="neighbours of each GICP covariance and normal (small_gicp's "
                                                      "default 10 leaves 16-beam rings' covariances near-degenerate: "
                                                      "scripts/bench_sensors.py, docs/SENSORS.md)")
    network_points: int = Field(6000, ge=0, description="layer-0 point budget of the network: a cloud with more "
                                                        "points at the model's voxel goes through the network at "
                                                        "the finest coarser voxel (the model's x 4/3, 5/3, ... up "
                                                        "to max_voxel_scale) that meets it, the coarsest when none "
                                                        "does; GICP and the acceptance stay on the model's voxel. "
                                                        "With refine gicp only (the SVD's precision is the "
                                                        "network's voxel). 0: always the model's voxel")
    max_voxel_scale: float = Field(1.7, ge=1.0, description="coarsest network voxel, as a multiple of the model's "
                                                            "(the scales tried step by 1/3)")


class RegistrationConfig(_Section):
    backend: Literal["fpfh", "hd2reg"] = Field("hd2reg", description="registration engine: the HD2Reg model "
                                                                     "(shipped) or the classical FPFH baseline")
    seed: int = Field(0, ge=0, description="seed of every random choice (RANSAC sampling)")
    threads: int = Field(0, ge=0, description="CPU threads of the hd2reg backend: neighbour searches, the "
                                              "network (torch, process-wide) and GICP (0 = every core, torch "
                                              "keeps its default; numpy's BLAS runs on one thread with this "
                                              "backend, process-wide: registration/threadpools.py); the fpfh "
                                              "backend runs on Open3D's own pool")


class AcceptanceConfig(_Section):
    """Calibrated acceptance of every registration result (``registration/acceptance.py``): a result whose own
    evidence fails a test is reported as a failure with the test in ``reason``. Thresholds chosen by
    ``scripts/calibrate_acceptance.py`` on held-out correct and wrong results; their false-accept / false-reject
    rates: docs/ACCEPTANCE.md. Per backend (the evidence's scale differs); 0 switches a test off."""

    enabled: bool = Field(True, description="judge every result by the tests below (false: the backends' own "
                                            "checks only)")
    hd2reg_min_coarse_inliers: int = Field(0, ge=0, description="hd2reg: fewer coarse RANSAC inliers: reject")
    hd2reg_min_coarse_inlier_ratio: float = Field(0.0, ge=0.0, le=1.0, description="hd2reg: coarse inliers per "
                                                  "F^H match below this: reject")
    hd2reg_min_overlap: float = Field(0.0, ge=0.0, le=1.0, description="hd2reg: fraction of source points within "
                                      "two voxels of the target after alignment below this: reject")
    hd2reg_min_structure_overlap: float = Field(0.35, ge=0.0, le=1.0, description="hd2reg: the same fraction over "
                                                "source points on non-horizontal surfaces below this: reject")
    hd2reg_min_visible_structure_overlap: float = Field(0.0, ge=0.0, le=1.0, description="hd2reg: the structure "
                                                "overlap over the source points the target's sensor could have "
                                                "seen (not outside its view or behind its returns) below this: "
                                                "reject")
    hd2reg_max_free_space_violation: float = Field(0.03, ge=0.0, le=1.0, description="hd2reg: fraction of those "
                                                "points in space the target saw through (in front of its first "
                                                "return, confirmed by its nearest ray) above this: reject")
    hd2reg_min_normal_agreement: float = Field(0.6, ge=0.0, le=1.0, description="hd2reg: fraction of overlapping "
                                               "points whose normal agrees with the target's within 30 deg, below "
                                               "this: reject")
    hd2reg_max_overlap_rmse: float = Field(0.0, ge=0.0, description="hd2reg: RMSE of the overlap above this: "
                                           "reject [m]")
    hd2reg_min_fine_inlier_ratio: float = Field(0.0, ge=0.0, le=1.0, description="hd2reg: local F^L matches "
                                                "within two voxels after alignment, per local match, below "
                                                "this: reject")
    hd2reg_max_coarse_final_deg: float = Field(0.0, ge=0.0, description="hd2reg: refinement moved the coarse "
                                               "rotation more than this: reject [deg]")
    hd2reg_max_coarse_final_m: float = Field(0.0, ge=0.0, description="hd2reg: refinement moved the coarse "
                                             "translation more than this: reject [m]")
    hd2reg_min_inlier_overlap_score: float = Field(0.0, ge=0.0, le=1.0, description="hd2reg: mean overlap "
                                                   "score O of the coarse inliers below this: reject")
    fpfh_min_coarse_inliers: int = Field(0, ge=0, description="fpfh: fewer RANSAC inliers: reject")
    fpfh_min_coarse_inlier_ratio: float = Field(0.0, ge=0.0, le=1.0, description="fpfh: RANSAC fitness (coarse "
                                                "source points within the RANSAC distance) below this: reject")
    fpfh_min_overlap: float = Field(0.4, ge=0.0, le=1.0, description="fpfh: fraction of source points within "
                                    "two ICP voxels of the target after alignment below this: reject")
    fpfh_min_structure_overlap: float = Field(0.35, ge=0.0, le=1.0, description="fpfh: the same fraction over "
                                              "source points on non-horizontal surfaces below this: reject")
    fpfh_min_visible_structure_overlap: float = Field(0.0, ge=0.0, le=1.0, description="fpfh: the structure "
                                                "overlap over the source points the target's sensor could have "
                                                "seen (not outside its view or behind its returns) below this: "
                                                "reject")
    fpfh_max_free_space_violation: float = Field(0.03, ge=0.0, le=1.0, description="fpfh: fraction of those "
                                                "points in space the target saw through (in front of its first "
                                                "return, confirmed by its nearest ray) above this: reject")
    fpfh_min_normal_agreement: float = Field(0.6, ge=0.0, le=1.0, description="fpfh: fraction of overlapping "
                                             "points whose normal agrees with the target's within 30 deg, below "
                                             "this: reject")
    fpfh_max_overlap_rmse: float = Field(0.0, ge=0.0, description="fpfh: RMSE of the overlap above this: "
                                         "reject [m]")
    fpfh_min_fine_inlier_ratio: float = Field(0.0, ge=0.0, le=1.0, description="fpfh: ICP fitness below this: "
                                              "reject")
    fpfh_max_coarse_final_deg: float = Field(0.0, ge=0.0, description="fpfh: ICP moved the RANSAC rotation more "
                                             "than this: reject [deg]")
    fpfh_max_coarse_final_m: float = Field(0.0, ge=0.0, description="fpfh: ICP moved the RANSAC translation more "
                                           "than this: reject [m]")
    with_prior_max_free_space_violation: float = Field(0.03, ge=0.0, le=1.0, description="both backends, calls "
                                                       "with an initial guess (odometry's): the free-space "
                                                       "threshold in place of the backend's. 0.07 lowered the "
                                                       "drift of distorted hand-held walks but published more bad "
                                                       "steps (README), so the default stays the pairs' 0.03")
    object_max_extent_m: float = Field(8.0, ge=0.0, description="both backends: free-space violations that form "
                                       "a cluster no wider than this (and no taller than object_max_height_m) are "
                                       "set aside as an object that moved between the scans (a car, a cyclist, "
                                       "a pedestrian) before the free-space test of a call without a prior; 0: "
                                       "every violation counts [m]")
    object_max_height_m: float = Field(3.5, ge=0.0, description="both backends: the height of such an object "
                                       "(a bus or a van; poles and trees are taller) [m]")


class NodeConfig(_Section):
    """ROS 2 adapter: topics, QoS, frames, queueing. Read by ``ros/`` only; the core ignores it."""

    mode: Literal["consecutive", "pair"] = Field("consecutive", description="consecutive frames of one LiDAR, or "
                                                                            "pairs from two topics")
    input_topic: str = Field("points", min_length=1, description="PointCloud2 input (consecutive mode)")
    source_topic: str = Field("source_points", min_length=1, description="PointCloud2 source (pair mode)")
    target_topic: str = Field("target_points", min_length=1, description="PointCloud2 target (pair mode)")
    slop_sec: float = Field(0.05, ge=0.0, description="pair mode: max stamp difference of a pair [s]")
    sync_queue_size: int = Field(10, ge=1, le=1000, description="pair mode: messages kept waiting for a partner")
    max_frame_gap_sec: float = Field(5.0, gt=0.0, description="consecutive mode: a larger gap restarts the "
                                                              "odometry [s]; shorter gaps are the motion model's "
                                                              "(odometry.max_bridge_sec), so a live node answering "
                                                              "~1 Hz keeps its trajectory")
    diagnostics_period_sec: float = Field(1.0, gt=0.0, description="period of /diagnostics [s]")
    odom_topic: str = Field("odom", min_length=1, description="nav_msgs/Odometry output")
    transform_topic: str = Field("~/transform", min_length=1,
                                 description="TransformStamped of each registration (previous scan <- current)")
    odom_frame: str = Field("odom", min_length=1, description="fixed frame of the odometry")
    base_frame: str = Field("base_link", description="moving frame; empty = the cloud's own frame")
    extrinsic_base_lidar: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        description="T_base_lidar as x y z qx qy qz qw (used when base_frame differs from the cloud frame)")
    publish_tf: bool = Field(True, description="broadcast odom_frame -> base_frame on /tf (needs tf2_msgs)")
    qos_reliability: Literal["best_effort", "reliable"] = Field("best_effort", description="input QoS reliability "
                                                                                          "(live mode)")
    qos_depth: int = Field(5, ge=1, le=1000, description="input QoS history depth (live mode)")
    queue_size: int = Field(1, ge=1, le=1000, description="live mode: work queue between callback and worker; "
                                                          "when full the oldest frame is dropped (counted). 1 = "
                                                          "always the newest frame: the least latency and the "
                                                          "shortest gaps between registered frames")
    offline: bool = Field(False, description="never drop a frame: reliable keep-all input and an unbounded work "
                                             "queue (12 B per queued point), whatever qos_* and queue_size say")
    position_covariance_floor: float = Field(1e-4, gt=0.0, description="minimum position variance [m^2]")
    orientation_covariance_floor: float = Field(1e-6, gt=0.0, description="minimum orientation variance [rad^2]")

    @model_validator(mode="after")
    def _extrinsic(self) -> "NodeConfig":
        if len(self.extrinsic_base_lidar) != 7:
            raise ValueError("extrinsic_base_lidar needs 7 numbers: x y z qx qy qz qw")
        return self


class Config(_Section):
    """Root of the schema."""

    preprocess: PreprocessConfig = PreprocessConfig()
    registration: RegistrationConfig = RegistrationConfig()
    fpfh: FpfhConfig = FpfhConfig()
    hd2reg: HD2RegConfig = HD2RegConfig()
    acceptance: AcceptanceConfig = AcceptanceConfig()
    odometry: OdometryConfig = OdometryConfig()
    node: NodeConfig = NodeConfig()

    def with_overrides(self, flat: dict[str, Any]) -> "Config":
        """Return a copy with ``{"group.key": value}`` overrides applied and validated."""
        data = self.model_dump()
        for dotted, value in flat.items():
            group, _, key = dotted.partition(".")
            if group not in data or key not in data[group]:
                raise KeyError(f"unknown configuration key {dotted!r}")
            data[group][key] = value
        return Config.model_validate(data)


def describe(model: type[BaseModel] | None = None, prefix: str = "") -> dict[str, str]:
    """``{"group.key": description}`` for every leaf (the ROS parameter descriptors)."""
    model = model or Config
    out: dict[str, str] = {}
    for name, info in model.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out.update(describe(ann, f"{prefix}{name}."))
        else:
            out[f"{prefix}{name}"] = info.description or ""
    return out


def bounds(model: type[BaseModel] | None = None, prefix: str = "") -> dict[str, tuple[float | None, float | None]]:
    """``{"group.key": (lower, upper)}`` for numeric leaves with declared limits (None = unbounded side)."""
    model = model or Config
    out: dict[str, tuple[float | None, float | None]] = {}
    for name, info in model.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out.update(bounds(ann, f"{prefix}{name}."))
            continue
        lo = hi = None
        for m in info.metadata:
            lo = getattr(m, "ge", getattr(m, "gt", lo))
            hi = getattr(m, "le", getattr(m, "lt", hi))
        if lo is not None or hi is not None:
            out[f"{prefix}{name}"] = (lo, hi)
    return out


def flatten(config: BaseModel, prefix: str = "") -> dict[str, Any]:
    """``{"group.key": value}`` for every leaf of the schema (the ROS parameter names)."""
    out: dict[str, Any] = {}
    for name in type(config).model_fields:
        value = getattr(config, name)
        key = f"{prefix}{name}"
        if isinstance(value, BaseModel):
            out.update(flatten(value, key + "."))
        else:
            out[key] = value
    return out


def load_config(path: str | Path | None = None) -> Config:
    """Load a YAML file (``safe_load``) into the schema; ``None`` gives the defaults.

    Accepts either the plain nested layout (``fpfh: {voxel_size: 0.5}``) or the ROS parameter-file layout
    (``register_node: {ros__parameters: {...}}``) so one file serves the CLI and the node.
    """
    if path is None:
        return Config()
    with open(path, encoding="utf-8") as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: top level must be a mapping")
    for node_section in data.values():
        if isinstance(node_section, dict) and "ros__parameters" in node_section:
            data = node_section["ros__parameters"] or {}
            break
    return Config.model_validate(data)


# --- training --------------------------------------------------------------------------------------------------


class LossSection(_Section):
    """The loss and its detector policy: the one schema of these values, with their only defaults.

    Radii and ``max_points`` left at null take the value of the preset of ``model.name``, the radii scaled to
    ``model.first_voxel`` (``hd2reg_ros.model.losses.LossConfig.for_lidar`` / ``for_indoor`` document them);
    ``LossConfig.resolve`` turns this section into the loss's resolved values.
    """

    pos_radius: float | None = Field(None, gt=0.0, description="r^p: positives and correspondence filter [m]")
    local_neg_radius: float | None = Field(None, gt=0.0, description="r_L^n: inner radius of the local ring [m]")
    global_neg_radius: float | None = Field(None, gt=0.0, description="r_G^n: high-level negatives [m]")
    overlap_radius: float | None = Field(None, gt=0.0, description="overlap-label radius [m]")
    max_points: int | None = Field(None, ge=8, description="sampled correspondences per pair (null = the preset's: "
                                                           "512 lidar, 256 indoor)")
    w_low: float = Field(0.5, ge=0.0, description="weight of the low-level circle loss")
    w_high: float = Field(1.0, ge=0.0, description="weight of the high-level circle loss")
    w_overlap: float = Field(1.0, ge=0.0, description="weight of the overlap loss")
    detector_policy: Literal["warmup", "inlier_ratio"] = Field(
        "warmup", description="when the ranking loss is on: 'warmup' from epoch warmup_epochs on (the paper's "
                              "pre-training), 'inlier_ratio' while the last validation inlier ratio exceeds "
                              "inlier_ratio_threshold (the stand-in for the released code's switch on its "
                              "validation recall; off before the first validation, and it can switch back off)")
    warmup_epochs: int = Field(2, ge=0, description="epochs (of optim.epoch_steps steps) before the detector loss "
                                                    "(policy warmup)")
    detach_detectors: bool = Field(False, description="the ranking loss trains the saliency rows of the output "
                                                      "heads only, not the shared descriptor features")
    inlier_ratio_threshold: float = Field(0.3, ge=0.0, le=1.0,
                                          description="validation inlier ratio (F^H nearest-neighbour matches within "
                                                      "2 voxels) above which the detector loss is on (policy "
                                                      "inlier_ratio)")
    reference_masking: bool = Field(False, description="circle-loss masked pairs enter the LSE as exp(0) (code)")


class DataSection(_Section):
    """Where training and validation pairs come from."""

    source: Literal["synthetic", "kitti", "3dmatch"] = Field("synthetic", description="pair source")
    paths: list[str] = Field(default_factory=list, description="KITTI sequence folders or 3DMatch scene folders")
    val_paths: list[str] = Field(default_factory=list, description="validation folders (kitti / 3dmatch)")
    train_seeds: list[int] = Field(default_factory=lambda: list(range(100, 140)),
                                   description="synthetic world seeds used for training")
    val_seeds: list[int] = Field(default_factory=lambda: [900, 901], description="held-out synthetic world seeds")
    styles: list[Literal["urban", "suburban", "road", "campus"]] = Field(
        default_factory=lambda: ["urban", "suburban", "road"], description="synthetic scene styles")
    sensors: list[Literal["hdl64", "vlp32", "vlp16", "os1_64", "os1_128", "os0_128", "avia", "mid360"]] = Field(
        default_factory=lambda: ["hdl64", "vlp32", "vlp16"], description="synthetic sensor models "
                                                                         "(data/synthetic/sensor.py presets)")
    distance_ranges: list[list[float]] = Field(
        default_factory=lambda: [[0.5, 3.0], [8.0, 10.5]],
        description="pair distance ranges [m]: short odometry steps and the KITTI protocol (~10 m)")
    turned_fraction: float = Field(0.0, ge=0.0, le=1.0, description="synthetic: share of pairs whose source is "
                                   "scanned from a turned and tilted pose (the Livox protocol's viewpoint change)")
    max_turn_deg: float = Field(60.0, ge=0.0, description="synthetic turned pairs: yaw bound [deg]")
    max_tilt_deg: float = Field(10.0, ge=0.0, description="synthetic turned pairs: roll / pitch bound [deg]")
    pairs_per_world: int = Field(50, ge=1, description="pairs drawn from one synthetic world")
    max_points: int = Field(20000, ge=100, description="cap on voxelised points per cloud")
    min_correspondences: int = Field(256, ge=0, description="pairs with fewer GT correspondences are redrawn")
    augment: bool = Field(True, description="rotation about z, noise, scale and shift of the network input")
    val_pairs: int = Field(16, ge=1, description="validation pairs")
    num_workers: int = Field(1, ge=0, description="DataLoader workers building pyramids beside the trainer")


class OptimSection(_Section):
    lr: float = Field(0.02, gt=0.0, description="SGD learning rate")
    momentum: float = Field(0.98, ge=0.0, lt=1.0, description="SGD momentum")
    weight_decay: float = Field(1e-6, ge=0.0, description="SGD weight decay")
    lr_decay: float = Field(0.95, gt=0.0, le=1.0, description="exponential LR decay per epoch")
    epoch_steps: int = Field(200, ge=1, description="steps per epoch (LR decay, validation, detector policy)")
    max_steps: int = Field(2000, ge=1, description="total training steps")
    checkpoint_every: int = Field(50, ge=1, description="steps between atomic checkpoints")
    seed: int = Field(0, ge=0, description="seed of sampling, augmentation and initialisation")
    threads: int = Field(0, ge=0, description="torch CPU threads (0 = torch default)")
    init_from: str = Field("", description="start from this checkpoint's weights and neighbour limits (fresh "
                                           "optimiser and step 0): a file or a packaged model name (lidar, "
                                           "lidar_v2); empty = random initialisation")


class TrainConfig(_Section):
    """Root of a training run's configuration (``hd2reg train --config``)."""

    model: ModelConfig = Field(default_factory=ModelConfig.lidar)
    loss: LossSection = LossSection()
    data: DataSection = DataSection()
    optim: OptimSection = OptimSection()


def load_train_config(path: str | Path | None = None) -> TrainConfig:
    """Load a training YAML (``safe_load``); unknown keys are errors. ``None`` gives the defaults."""
    if path is None:
        return TrainConfig()
    with open(path, encoding="utf-8") as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: top level must be a mapping")
    preset = (data.get("model") or {}).get("name", "lidar")
    base = ModelConfig.indoor() if preset == "indoor" else ModelConfig.lidar()
    data["model"] = {**base.model_dump(), **(data.get("model") or {})}
    return TrainConfig.model_validate(data)
