# @package _global_
# One run of the small CPU PE study (mvdepth/configs/study/small_cpu.yaml), 5.2-6.9 minutes on
# one core of a 2-core AMD EPYC, two runs at a time (BENCHMARKS.md):
#   OMP_NUM_THREADS=1 mvdepth-train experiment=study_small pe=prope seed=0
# The camera-informative setting: orbits whose relative baseline (camera step / distance to
# the scene) is drawn per sample over 20x, so the normalised depth scale is in the cameras and
# not in any one image. 4 views of 112 x 112 (8 x 8 patches), width 64 in one head of 64 (the
# paper's head dim, so every encoding has its full per-head layout) and the paper's frozen
# backbone: it learned as well as the trainable one (proxy_controls' trainable_backbone level,
# model.backbone.trainable=all; docs/study-small-cpu.md shows both). 1,300 steps with the
# learning rate decaying over the last 90 %: the length that fits the 6-minute budget, at which
# PRoPE ends under half the mean-depth L1 on 5 of 5 seeds (800 steps, the first version, left it
# at that line; docs/study-small-cpu.md, "Which length"). The study sets pe, seed, run_dir and
# any factor's overrides.
defaults:
  - override /model: tiny
  - override /pe: rope
  - override /data: synthetic

name: study_small
model:
  backbone: {embed_dim: 64, num_heads: 4, trainable: none}
  aggregator: {embed_dim: 64, num_heads: 1}
data:
  image_width: 112
  views: [4, 4]
  aspects: [1.0, 1.0]
  max_images: 8
  train:
    - name: synthetic
      weight: 1.0
      options: {trajectory: orbit, baseline: [0.05, 1.0], length: null, fov_degrees: [50, 70]}
  val:
    - name: synthetic
      num_views: 4
      items: 24
      image_size: [112, 112]
      options: {trajectory: orbit, baseline: [0.05, 1.0], fov_degrees: [50, 70]}
train:
  steps: 1300
  lr: 1.0e-3
  min_lr: 1.0e-5
  warmup_steps: 30
  schedule: warmup_stable_decay
  decay_fraction: 0.9
  log_every: 20
  val_every: 100
  save_every: 100
  keep: 100  # every checkpoint stays: the study evaluates them all
  tensorboard: false
