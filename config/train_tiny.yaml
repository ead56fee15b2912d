# A seconds-per-step recipe for checking the trainer itself, not for a model: 4 pairs of two small VLP-16 road
# worlds, 1500 points per cloud, a 30k-parameter network. scripts/bench_ddp.py uses it to compare loss curves of
# 1 and 2 processes over a few hundred pairs (docs/TRAINING.md); loss.max_points exceeds every pair's
# correspondences, so the loss draws no random sample and two runs differ only in how the weights move.
model:
  name: lidar
  first_feats_dim: 8
  gnn_feats_dim: 16
  norm: instance
loss:
  max_points: 512
  warmup_epochs: 4
data:
  source: synthetic
  train_seeds: [1, 2]
  val_seeds: [3]
  sensors: [vlp16]
  styles: [road]
  pairs_per_world: 2
  max_points: 1500
  min_correspondences: 32
  val_pairs: 1
  num_workers: 0
optim:
  lr: 0.01
  momentum: 0.98
  epoch_steps: 50
  max_steps: 200
  checkpoint_every: 50
  threads: 1
