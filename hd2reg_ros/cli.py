"""``hd2reg`` command line: synth, bag, odometry, register, pairs, train, model-info, features, config.

Heavy libraries (open3d, torch, rosbags) are imported inside the subcommands so ``hd2reg --help`` stays instant.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .data.json_strict import dumps_strict


def cmd_synth(args: argparse.Namespace) -> int:
    from .data.synthetic.world import generate_sequence

    # --dynamic turns every world option on; the single flags pick them one by one.
    seq_dir = generate_sequence(args.out, frames=args.frames, seed=args.seed, sequence=args.sequence,
                                sensor=args.sensor, style=args.style, flat_ground=args.flat_ground,
                                progress=not args.quiet, motion_distortion=args.motion_distortion,
                                speed=args.speed, motion=args.motion, traffic=args.traffic or args.dynamic,
                                terrain="rough" if args.dynamic else args.terrain,
                                vegetation="dense" if args.dynamic else args.vegetation,
                                vibration=args.vibration or args.dynamic)
    print(seq_dir)
    return 0


def cmd_bag(args: argparse.Namespace) -> int:
    from .data.bag import write_bag
    from .data.kitti import KittiSequence
    from .geometry.se3 import invert, make_transform

    seq = KittiSequence(Path(args.seq_dir))
    if len(seq) == 0:
        raise SystemExit(f"{args.seq_dir}: no scans found")
    T_base_lidar = make_transform(np.eye(3), [0.0, 0.0, args.lidar_height])
    # Per-point times (point_times/, a motion-distorted sequence) become the PointCloud2 field t (uint32 ns).
    clouds = ((int(seq.times_ns[i]), *seq.scan(i), seq.point_times_ns(i)) for i in range(len(seq)))
    odometry = None
    if seq.poses_lidar is not None:
        # Ground truth of the base frame in an odom frame that coincides with the base at the first scan.
        odometry = [(int(t), T_base_lidar @ P @ invert(T_base_lidar))
                    for t, P in zip(seq.times_ns, seq.poses_lidar)]
    path = write_bag(args.out, clouds, frame_id=args.frame_id, topic=args.topic, storage=args.storage,
                     odometry=odometry, T_base_lidar=T_base_lidar)
    print(path)
    return 0


def cmd_odometry(args: argparse.Namespace) -> int:
    from .data.sequence_source import open_sequence
    from .eval.frame_record import write_frames_csv
    from .eval.odometry_report import format_metrics_table, write_odometry_outputs
    from .geometry.se3 import invert
    from .odometry import make_odometry, run_sequence

    config = _runtime_config(args)
    if args.step is not None:
        config = config.with_overrides({"odometry.step": args.step})
    if args.strategy is not None:
        config = config.with_overrides({"odometry.strategy": args.strategy})
    if args.deskew is not None:
        config = config.with_overrides({"preprocess.deskew": args.deskew})
    step = config.odometry.step
    source = open_sequence(args.input, args.topic)
    for note in source.notes:
        print(f"note: {note}", file=sys.stderr)
    n_used = (source.n_frames + step - 1) // step
    if args.max_frames:
        n_used = min(n_used, args.max_frames)
    frames = source.timed_frames(step)  # with per-point times where the input has them (preprocess.deskew)
    if args.max_frames:
        frames = (f for i, f in zip(range(args.max_frames), frames))

    from .registration.factory import make_registrar

    odom = make_odometry(make_registrar(config), config)
    run = run_sequence(odom, frames, total=n_used, progress=not args.quiet)
    for index, reason in run.rejected:
        print(f"frame {index * step}: rejected ({reason})", file=sys.stderr)
    gt = None
    if source.gt_poses_lidar is not None:
        gt_all = source.gt_poses_lidar[::step][: n_used]
        gt = gt_all[run.kept]
        gt = invert(gt[0]) @ gt if len(gt) else gt  # origin at the first kept frame, like the estimate
    metrics = write_odometry_outputs(args.out, run.stamps_ns, run.poses, gt, source.Tr, run.frame_ms,
                                     extra={"backend": config.registration.backend, "step": step,
                                            "strategy": config.odometry.strategy,
                                            "input": str(source.path), "input_frames": n_used,
                                            "status_counts": run.status_counts(),
                                            "deskew": {"mode": config.preprocess.deskew,
                                                       **odom.deskewer.counts},
                                            "path_counts": run.status_counts(with_path=True)})
    write_frames_csv(Path(args.out) / "frames.csv", run.steps, range(0, len(run.steps) * step, step))
    print(format_metrics_table(metrics))
    print(f"wrote {Path(args.out).resolve()}/{{poses_kitti.txt, poses_tum.txt, metrics.json, trajectory.png, "
          f"frames.csv}}")
    return 0


def _runtime_config(args: argparse.Namespace):
    from .config import load_config

    config = load_config(getattr(args, "config", None))
    overrides = {"registration.backend": args.backend}
    if getattr(args, "checkpoint", None):
        overrides["hd2reg.checkpoint"] = args.checkpoint
    return config.with_overrides(overrides)


def cmd_register(args: argparse.Namespace) -> int:
    from .data.cloud_io import read_points
    from .registration.factory import make_registrar
    from .registration.preprocess import clean_cloud

    config = _runtime_config(args)
    registrar = make_registrar(config)
    src = clean_cloud(read_points(args.src)[0], config.preprocess).xyz
    tgt = clean_cloud(read_points(args.tgt)[0], config.preprocess).xyz
    result = registrar.register(src, tgt)
    summary = {"backend": config.registration.backend, "source": args.src, "target": args.tgt, **result.summary()}
    if args.out:
        np.savetxt(args.out, result.T_target_source, fmt="%.17g")
    print(dumps_strict(summary, indent=2))  # a failed registration has inlier_rmse NaN: printed as null
    return 0 if result.success else 1


def cmd_pairs(args: argparse.Namespace) -> int:
    from .data.sequence_source import open_sequence
    from .eval.pair_protocol import kitti_protocol_pairs, registrar_function, run_pair_protocol
    from .registration.factory import make_registrar

    config = _runtime_config(args)
    source = open_sequence(args.input, args.topic)
    if source.gt_poses_lidar is None:
        raise ValueError(f"{args.input}: the pair protocol needs ground-truth poses")
    clouds, pairs = kitti_protocol_pairs(source, args.max_pairs, config.preprocess, min_distance=args.distance)
    if not pairs:
        raise ValueError(f"{args.input}: no frame pairs {args.distance} m apart")
    rows, metrics = run_pair_protocol(registrar_function(make_registrar(config)), clouds, source.gt_poses_lidar,
                                      pairs, progress=not args.quiet)
    metrics.update(backend=config.registration.backend, input=str(source.path), distance_m=args.distance)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "metrics.json", "w", encoding="utf-8") as f:
        f.write(dumps_strict(metrics, indent=2, sort_keys=True))
    with open(out / "pairs.csv", "w", encoding="utf-8") as f:
        f.write("target,source,distance_m,rre_deg,rte_m,ms,success,reason\n")
        for r in rows:
            f.write(f"{r.target},{r.source},{r.distance_m},{r.rre_deg},{r.rte_m},{r.ms},{r.success},\"{r.reason}\"\n")
    print(dumps_strict(metrics, indent=2, sort_keys=True))
    return 0


def cmd_benchmark(args: argparse.Namespace) -> int:
    from .eval.benchmark import run_benchmark

    command = "hd2reg benchmark " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "hd2reg benchmark"
    path = run_benchmark(args.out, args.work, checkpoint=args.checkpoint, frames=args.frames,
                         max_pairs=args.max_pairs, progress=not args.quiet, command=command.strip(),
                         pair_frames=args.pair_frames, real_data=args.real_data, hd2reg_only=args.hd2reg_only,
                         dynamic_frames=args.dynamic_frames,
                         parts=("static", "dynamic") if args.part == "all" else (args.part,))
    print(path.read_text())
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from .ros.replay import replay

    replay(args.bag, args.out, topic=args.topic, node_topic=args.node_topic, odom_topic=args.odom_topic,
           rate=None if args.as_fast_as_processed else args.rate, frame_timeout=args.frame_timeout,
           spawn_node=args.spawn_node, params_file=args.params_file, backend=args.backend,
           checkpoint=args.checkpoint, progress=not args.quiet)
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from .config import load_train_config
    from .train.trainer import Trainer

    config = load_train_config(args.config)
    trainer = Trainer(config, args.out, device=args.device, progress=not args.quiet)
    metrics = trainer.run(max_steps=args.max_steps, resume=args.resume)
    if trainer.is_main:  # under torchrun: rank 0 reports
        print(dumps_strict(metrics, indent=2, default=str))
    return 0


def cmd_model_info(args: argparse.Namespace) -> int:
    from .config import ModelConfig, load_train_config
    from .model.hd2reg import HD2RegNet, parameter_count

    if args.config in ("lidar", "indoor"):
        model_config = getattr(ModelConfig, args.config)()
    else:
        model_config = load_train_config(args.config).model
    model = HD2RegNet(model_config)
    groups: dict[str, int] = {}
    for name, p in model.named_parameters():
        groups[name.split(".")[0]] = groups.get(name.split(".")[0], 0) + p.numel()
    info = {"config": model_config.model_dump(), "parameters": parameter_count(model), "by_module": groups}
    print(dumps_strict(info, indent=2))
    return 0


def cmd_features(args: argparse.Namespace) -> int:
    from .config import Config
    from .data.cloud_io import read_points
    from .registration.hd2reg_registrar import HD2RegRegistrar

    registrar = HD2RegRegistrar(Config().with_overrides({"hd2reg.checkpoint": args.checkpoint}))
    source, target = registrar.prepare(read_points(args.src)[0]), registrar.prepare(read_points(args.tgt)[0])
    src, tgt = source.points, target.points
    out_src, out_tgt, _ = registrar.features(source, target)  # the same voxelise -> pyramid -> network as registration
    arrays = {"src_points": src.astype(np.float32), "tgt_points": tgt.astype(np.float32)}
    for key in out_src:
        arrays[f"src_{key}"], arrays[f"tgt_{key}"] = out_src[key].astype(np.float32), out_tgt[key].astype(np.float32)
    np.savez_compressed(args.out, **arrays)
    print(f"wrote {args.out}: " + ", ".join(f"{k} {v.shape}" for k, v in arrays.items()))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .model.checkpoint import export_model

    notes = {"notes": args.notes} if args.notes else None
    weights, card = export_model(args.checkpoint, args.out, notes)
    print(f"wrote {weights} and {card}")
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    from .config import Config, flatten

    if args.ros_params:
        import yaml

        print("# register_node parameters (also read by `hd2reg odometry --config`).\n"
              "# Generated by `hd2reg config --ros-params` from hd2reg_ros/config.py, the one schema.")
        print(yaml.safe_dump({"register_node": {"ros__parameters": Config().model_dump()}}, sort_keys=False), end="")
        return 0
    print(dumps_strict(flatten(Config()), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .data.synthetic.sensor import SENSORS  # numpy only (open3d is imported where a scan is cast)

    p = argparse.ArgumentParser(prog="hd2reg", description="HD2Reg LiDAR registration: data, odometry, evaluation")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="generate a synthetic LiDAR sequence in the KITTI odometry layout")
    s.add_argument("out", help="root folder; writes OUT/sequences/NN/... and OUT/poses/NN.txt")
    s.add_argument("--frames", type=int, default=100)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--sequence", default="00")
    s.add_argument("--sensor", choices=sorted(SENSORS), default="hdl64")
    s.add_argument("--style", choices=["urban", "suburban", "road", "campus"], default="urban")
    s.add_argument("--flat-ground", action="store_true", help="perfectly flat ground (harder for local methods)")
    s.add_argument("--motion-distortion", action="store_true",
                   help="record each sweep while the sensor moves (stamp = sweep start); per-point times in "
                        "point_times/%%06d.bin (uint32 ns since the stamp)")
    s.add_argument("--speed", type=float, default=None,
                   help="constant speed [m/s] (default: a smooth 5-15 m/s, walking 0.8-1.8); e.g. 15 for a fast "
                        "vehicle")
    s.add_argument("--motion", choices=["vehicle", "handheld"], default="vehicle",
                   help="a drive, or a walk with the sensor in hand (looking around in fast turns of up to 60 deg, "
                        "swaying by up to 8 deg)")
    s.add_argument("--traffic", action="store_true",
                   help="moving cars (a lead car in the ego lane, oncoming, crossing at junctions), pedestrians and "
                        "cyclists; per-point labels in labels/%%06d.label (uint32: low 16 bits 0 static / 1 moving, "
                        "high 16 bits the actor's instance id)")
    s.add_argument("--terrain", choices=["gentle", "rough"], default="gentle",
                   help="rough: metres of relief, ramps up to 9 %%, cuttings, embankments, banked bends")
    s.add_argument("--vegetation", choices=["normal", "dense"], default="normal",
                   help="dense: more trees, bushes and hedges along the road")
    s.add_argument("--vibration", action="store_true",
                   help="body vibration of the vehicle (fast +-0.25 deg roll/pitch, +-1.5 cm bounce) in the GT poses")
    s.add_argument("--dynamic", action="store_true",
                   help="all of --traffic --terrain rough --vegetation dense --vibration")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_synth)

    b = sub.add_parser("bag", help="write a KITTI-layout sequence as a ROS 2 bag (PointCloud2 + GT odometry)")
    b.add_argument("seq_dir", help="a KITTI sequence folder, e.g. OUT/sequences/00")
    b.add_argument("out", help="bag directory to create")
    b.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    b.add_argument("--topic", default="/points")
    b.add_argument("--frame-id", default="velodyne")
    b.add_argument("--lidar-height", type=float, default=1.73, help="LiDAR above base_link [m] for /tf_static")
    b.set_defaults(func=cmd_bag)

    o = sub.add_parser("odometry", help="offline odometry over a KITTI sequence folder or a ROS 1/ROS 2 bag")
    o.add_argument("input", help="KITTI sequence folder, ROS 1 .bag file, or ROS 2 bag (folder, .mcap, .db3)")
    o.add_argument("--out", required=True, help="output folder for poses, metrics.json, trajectory.png and "
                                                "frames.csv (one row per input frame)")
    o.add_argument("--backend", choices=["fpfh", "hd2reg"], default="hd2reg")
    o.add_argument("--checkpoint", default=None, help="HD2Reg model (default: the one shipped in the package)")
    o.add_argument("--step", type=int, default=None, help="register every K-th frame (default: config)")
    o.add_argument("--strategy", choices=["tracked", "every_frame"], default=None,
                   help="odometry.strategy (default: config, tracked)")
    o.add_argument("--deskew", choices=["auto", "on", "off"], default=None,
                   help="preprocess.deskew: per-point times (bag field t/time/timestamp/offset_time, KITTI "
                        "point_times/) deskew each frame to its stamp (default: config, auto)")
    o.add_argument("--config", default=None, help="YAML configuration (plain or ROS parameter layout)")
    o.add_argument("--topic", default=None, help="PointCloud2 topic of a bag (auto-detected when unique)")
    o.add_argument("--max-frames", type=int, default=0, help="stop after this many registered frames")
    o.add_argument("--quiet", action="store_true")
    o.set_defaults(func=cmd_odometry)

    r = sub.add_parser("register", help="register two clouds (.bin/.pcd/.ply): prints T_target_source + summary")
    r.add_argument("src")
    r.add_argument("tgt")
    r.add_argument("--backend", choices=["fpfh", "hd2reg"], default="hd2reg")
    r.add_argument("--checkpoint", default=None, help="HD2Reg model (default: the one shipped in the package)")
    r.add_argument("--config", default=None, help="YAML configuration")
    r.add_argument("--out", default=None, help="write the 4x4 to this text file")
    r.set_defaults(func=cmd_register)

    pp = sub.add_parser("pairs", help="KITTI pair protocol (~10 m apart) on a sequence with ground truth")
    pp.add_argument("input", help="KITTI sequence folder or ROS 2 bag with ground truth")
    pp.add_argument("--out", required=True, help="writes OUT/metrics.json and OUT/pairs.csv")
    pp.add_argument("--backend", choices=["fpfh", "hd2reg"], default="hd2reg")
    pp.add_argument("--checkpoint", default=None)
    pp.add_argument("--config", default=None)
    pp.add_argument("--topic", default=None)
    pp.add_argument("--distance", type=float, default=10.0, help="pair distance of the protocol [m]")
    pp.add_argument("--max-pairs", type=int, default=0)
    pp.add_argument("--quiet", action="store_true")
    pp.set_defaults(func=cmd_pairs)

    bm = sub.add_parser("benchmark", help="ours (both odometry strategies) vs FPFH, KISS-ICP and small_gicp on the "
                                          "same data -> BENCHMARKS.md")
    bm.add_argument("--out", default="docs/BENCHMARKS.md")
    bm.add_argument("--work", default="results/benchmark", help="generated sequences and per-run outputs")
    bm.add_argument("--checkpoint", default=None, help="HD2Reg model (default: the one shipped in the package)")
    bm.add_argument("--frames", type=int, default=100, help="frames per held-out synthetic sequence")
    bm.add_argument("--max-pairs", type=int, default=0, help="cap on KITTI-protocol pairs per sequence")
    bm.add_argument("--pair-frames", type=int, default=200, help="frames per pair-only held-out sequence")
    bm.add_argument("--real-data", default=None,
                    help="folder of real scans (velodyne_pair/, kitti00_frames0-1/) to add; default: none")
    bm.add_argument("--hd2reg-only", action="store_true",
                    help="HD2Reg rows only, to judge a --checkpoint (the peers' rows do not depend on the model)")
    bm.add_argument("--part", choices=["all", "static", "dynamic"], default="all",
                    help="static: the held-out static worlds and the real scans; dynamic: the traffic + "
                         "rough-terrain worlds (HDL-64, VLP-32, VLP-16); all: both")
    bm.add_argument("--dynamic-frames", type=int, default=200, help="frames per traffic + rough-terrain sequence")
    bm.add_argument("--quiet", action="store_true")
    bm.set_defaults(func=cmd_benchmark)

    rp = sub.add_parser("replay", help="play a bag over DDS into register_node and record its odometry")
    rp.add_argument("bag", help="ROS 2 bag (folder, .mcap, .db3) or ROS 1 .bag (clouds re-serialised as CDR)")
    rp.add_argument("--out", required=True, help="poses, metrics.json, trajectory.png like `hd2reg odometry`")
    timing = rp.add_mutually_exclusive_group()
    timing.add_argument("--rate", type=float, default=1.0, help="bag time scale (1 = real time)")
    timing.add_argument("--as-fast-as-processed", action="store_true", help="next cloud when the node answered")
    rp.add_argument("--topic", default=None, help="cloud topic in the bag (auto when unique)")
    rp.add_argument("--node-topic", default="points", help="topic the node subscribes")
    rp.add_argument("--odom-topic", default="odom")
    rp.add_argument("--frame-timeout", type=float, default=30.0, help="seconds to wait for one answer")
    rp.add_argument("--spawn-node", action="store_true",
                    help="start register_node for the replay (its output: OUT/register_node.log)")
    rp.add_argument("--params-file", default=None, help="parameters of the spawned node")
    rp.add_argument("--backend", choices=["fpfh", "hd2reg"], default="hd2reg", help="backend of the spawned node")
    rp.add_argument("--checkpoint", default=None, help="model of the spawned node")
    rp.add_argument("--quiet", action="store_true")
    rp.set_defaults(func=cmd_replay)

    t = sub.add_parser("train", help="train the HD2Reg network (resumable, CPU or CUDA; data-parallel under "
                                     "torchrun: torchrun --nproc-per-node W -m hd2reg_ros.cli train ...)")
    t.add_argument("--config", default=None, help="training YAML, e.g. config/train_lidar.yaml")
    t.add_argument("--out", required=True, help="run folder: last.pt, best.pt, train_log.jsonl")
    t.add_argument("--max-steps", type=int, default=None, help="stop at this step (default: the config's)")
    t.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    t.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=cmd_train)

    m = sub.add_parser("model-info", help="parameter count of a model configuration")
    m.add_argument("config", help="'lidar', 'indoor' or a training YAML")
    m.set_defaults(func=cmd_model_info)

    f = sub.add_parser("features", help="dump F^L, F^H, S^L, S^H, O of a pair to an .npz")
    f.add_argument("src")
    f.add_argument("tgt")
    f.add_argument("--checkpoint", required=True)
    f.add_argument("--out", default="features.npz")
    f.set_defaults(func=cmd_features)

    e = sub.add_parser("export", help="inference checkpoint + JSON card from a training checkpoint")
    e.add_argument("checkpoint", help="a training checkpoint, e.g. runs/lidar/best.pt")
    e.add_argument("--out", default="hd2reg_ros/weights/hd2reg_lidar.pt")
    e.add_argument("--notes", default="", help="free text stored in the card (where/how long it was trained)")
    e.set_defaults(func=cmd_export)

    c = sub.add_parser("config", help="print every configuration key with its default")
    c.add_argument("--ros-params", action="store_true", help="as a ROS 2 parameter file (config/register_node.yaml)")
    c.set_defaults(func=cmd_config)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (FileNotFoundError, ValueError, KeyError, RuntimeError) as e:
        print(f"hd2reg {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
