# Model v2 (issue 15, part 4): fine-tune the shipped light LiDAR model on the mixed sensors: spinning 16-128 beams,
# Ouster-style uniform beams and the Livox-style non-repetitive patterns, the campus style beside the streets,
# and a third of the pairs with the source turned (up to 60 deg) and tilted (up to 10 deg) as a hand-held or
# Livox capture is (data.turned_fraction; eval/sensor_pairs.py holds the protocol the benchmark uses).
# Trained in session 16 (2,000 steps, 49 min on the 2 CPU cores here; on a GPU,
# CONFIG=config/train_lidar_v2.yaml scripts/gpu_train.sh); its step 1500 ships as the packaged model lidar_v2
# (hd2reg_ros/weights/hd2reg_lidar_v2.pt, card beside it; docs/MODELS.md: the choice and the measured figures).
#   hd2reg train --config config/train_lidar_v2.yaml --out runs/lidar_v2 [--resume] --device auto
# Judged with scripts/bench_sensors.py --checkpoint '' lidar_v2 and hd2reg benchmark --hd2reg-only --checkpoint
# (seeds 980-983 and 990-995: no training or validation seed below; checkpoint choice on 970-973).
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
  sensors: [hdl64, vlp32, vlp16, os1_64, os1_128, avia, mid360]
  distance_ranges: [[0.5, 3.0], [2.0, 7.0], [8.0, 10.5]]
  turned_fraction: 0.33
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
  max_steps: 2000
  checkpoint_every: 50
  # one torch thread beside the DataLoader worker: on 2 shared cores torch's default 2 threads ran 5x slower
  # (docs/TRAINING.md); a GPU run is not bound by it
  threads: 1
  seed: 2
  init_from: hd2reg_ros/weights/hd2reg_lidar.pt
