# @package _global_
# The quick start: a model that predicts the posed sample (tools/export_sample.py --colmap
# sample --trajectory orbit) in about 4 minutes on 2 CPU cores, no downloads:
#   mvdepth-train experiment=quickstart
# The recipe was chosen on the validation scenes among 13 of about the same budget (learning
# rate 3e-4 to 1e-2, a trainable backbone, a heavier gradient loss, a fixed baseline, mixed or
# orbit cameras, width 84 or 112, 2 or 4 views, a longer decay; BENCHMARKS.md, "Quick start"):
# orbits, whose views turn by an angle that tells a camera-aware PE the depth scale, learn the
# most in this time. The tiny layout at width 64, the paper's frozen (random) backbone, 4 views
# 112 pixels wide.
defaults:
  - override /model: tiny
  - override /pe: dppe_dual
  - override /data: synthetic

name: quickstart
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
      options: {trajectory: orbit, length: null}
  val:
    - name: synthetic
      num_views: 4
      items: 16
      image_size: [84, 112]
      options: {trajectory: orbit}
train:
  steps: 700
  lr: 1.0e-3
  min_lr: 1.0e-5
  warmup_steps: 30
  schedule: warmup_stable_decay
  decay_fraction: 0.3
  log_every: 10
  val_every: 100000  # once, at the end
  save_every: 100000
  validate_at_start: false
  tensorboard: false
