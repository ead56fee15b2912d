# Stage 2 of the shipped light LiDAR model: fine-tune the stage-1 model (config/train_lidar.yaml, run folder
# runs/lidar) with per-cloud instance normalisation (odometry then encodes each frame once) and the detector
# (ranking) loss from the first step, detached from the descriptor features so it cannot degrade them.
#   hd2reg train --config config/train_lidar_finetune.yaml --out runs/lidar_ft [--resume] --device auto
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
  styles: [urban, suburban, road]
  sensors: [hdl64, vlp32, vlp16]
  distance_ranges: [[0.5, 3.0], [8.0, 10.5]]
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
  max_steps: 20000
  checkpoint_every: 50
  seed: 1
  init_from: runs/lidar/best.pt
