# Livox fine-tune (issue 15, part 4), an experiment that did not ship: the shipped light LiDAR model fine-tuned on
# the Livox-style non-repetitive patterns only (Avia-like 70 deg field of view, Mid-360-like 360 x 59 deg), half of
# the pairs with the source turned by up to 60 deg and tilted by up to 10 deg (the Livox pair protocol of
# eval/sensor_pairs.py), beside odometry-like pairs 0.5-3 m apart. Narrower than config/train_lidar_v2.yaml so that
# it trains on two CPU cores within a session (a Livox pair of ~8k points costs about a quarter of a 20k-point
# spinning pair: 1.2-1.6 s per step beside other work).
#   hd2reg train --config config/train_livox.yaml --out runs/livox [--resume] --device auto
# Judged on development worlds 970-973 (not the report seeds 980-983, none below) with
#   .venv/bin/python scripts/bench_sensors.py --sensors avia mid360 --seeds 970 971 972 973 --skip-fpfh \
#       --checkpoint '' runs/livox/best.pt
# Measured (session 8, stopped at step 2000, with hd2reg.hypotheses 5): Avia-like / Mid-360-like RR 28/32 and
# 29/32 at step 2000 (27/32 and 28/32 with one wrong pose accepted at the trainer's best, step 1750), the shipped
# model 29/32 and 28/32 on the same pairs: no better, so not shipped.
model:
  name: lidar
  first_voxel: 0.3
  conv_radius: 4.25
  first_feats_dim: 32
  gnn_feats_dim: 64
  norm: cloud_instance
loss:
  max_points: 512
  detector_policy: warmup
  warmup_epochs: 0
  detach_detectors: true
data:
  source: synthetic
  train_seeds: [100, 101, 102, 103, 104, 105, 106, 107, 108, 109, 110, 111, 112, 113, 114, 115, 116, 117, 118, 119,
                120, 121, 122, 123, 124, 125, 126, 127, 128, 129, 130, 131, 132, 133, 134, 135, 136, 137, 138, 139,
                140, 141, 142, 143, 144, 145, 146, 147, 148, 149, 150, 151, 152, 153, 154, 155, 156, 157, 158, 159]
  val_seeds: [900, 901, 902, 903]
  styles: [urban, suburban, road, campus]
  sensors: [avia, mid360]
  distance_ranges: [[0.5, 3.0], [2.0, 7.0]]
  turned_fraction: 0.5
  max_turn_deg: 60.0
  max_tilt_deg: 10.0
  pairs_per_world: 50
  max_points: 20000
  min_correspondences: 256
  augment: true
  val_pairs: 16
  num_workers: 1
optim:
  lr: 0.003
  momentum: 0.98
  weight_decay: 1.0e-6
  lr_decay: 0.9
  epoch_steps: 250
  max_steps: 3000
  checkpoint_every: 50
  # one torch thread beside the DataLoader worker: on 2 shared cores torch's default 2 threads ran 5x slower
  # (docs/TRAINING.md); a GPU run is not bound by it
  threads: 1
  seed: 2
  init_from: hd2reg_ros/weights/hd2reg_lidar.pt
