# @package _global_
# Learns depth from procedural scenes on 2 CPU cores (about 14 minutes here), no downloads:
#   mvdepth-train experiment=demo
# The tiny layout at width 64 (the test model's 32 learns too slowly to show much in 3k steps),
# 4 views on orbits whose relative baseline varies per sample (as in experiment=study_small),
# so that the cameras, not one image, tell the normalised depth scale, and a decay at the end
# of the schedule.
defaults:
  - override /model: tiny
  - override /pe: dppe_dual
  - override /data: synthetic

name: demo
model:
  backbone: {embed_dim: 64, num_heads: 4}
  aggregator: {embed_dim: 64, num_heads: 4}
data:
  image_width: 112
  views: [4, 4]
  aspects: [0.5, 1.0]
  max_images: 8
  train:
    - name: synthetic
      weight: 1.0
      options: {trajectory: orbit, baseline: [0.05, 1.0], length: null, fov_degrees: [50, 70]}
  val:
    - name: synthetic
      num_views: 4
      items: 32
      image_size: [84, 112]
      options: {trajectory: orbit, baseline: [0.05, 1.0], fov_degrees: [50, 70]}
train:
  steps: 3000
  lr: 3.0e-4
  min_lr: 1.0e-5
  warmup_steps: 30
  schedule: warmup_stable_decay
  decay_fraction: 0.3
  log_every: 10
  val_every: 500
  save_every: 500
