# @package _global_
# One run of the small CPU PE study (configs/study/small_cpu.yaml): the demo's setting shrunk
# to about a minute on 2 CPU cores. The study sets pe, seed, the trajectory and run_dir.
defaults:
  - override /model: tiny
  - override /pe: rope
  - override /data: synthetic

name: study_small
model:
  backbone: {embed_dim: 64, num_heads: 4}
  aggregator: {embed_dim: 64, num_heads: 4}
data:
  image_width: 56
  views: [4, 4]
  aspects: [0.75, 1.0]
  max_images: 8
  train:
    - name: synthetic
      weight: 1.0
      options: {trajectory: orbit, orbit_step: [0.3, 0.3], length: null, fov_degrees: [50, 70]}
  val:
    - name: synthetic
      num_views: 4
      items: 24
      image_size: [42, 56]
      options: {trajectory: orbit, orbit_step: [0.3, 0.3], fov_degrees: [50, 70]}
train:
  steps: 600
  lr: 3.0e-4
  min_lr: 1.0e-5
  warmup_steps: 30
  schedule: warmup_stable_decay
  decay_fraction: 0.3
  log_every: 20
  val_every: 100
  save_every: 100
  keep: 100  # every checkpoint stays: the study evaluates them all
  tensorboard: false
