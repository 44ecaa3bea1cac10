# @package _global_
# The paper's depth experiment (appendix "Large Scale Multi-View Depth Estimation"): VGGT-1B with
# a frozen DINOv2 ViT-L/14-reg4, CO3D + MegaSynth + WildRGB-D + ARKitScenes, 2-24 views and 48
# images per GPU, 240k iterations, AdamW 1e-4 (weight decay 0.05), warmup-stable without decay
# (1k warmup, min 1e-6), L1 + 4-scale gradient loss. Switch only the PE to compare:
#   accelerate launch --config_file mvdepth/configs/accelerate/8gpu.yaml -m mvdepth.train.cli \
#       experiment=paper_depth pe=dppe_dual seed=0
defaults:
  - override /model: vggt_1b
  - override /pe: rope
  - override /data: paper

name: paper_depth
model:
  aggregator:
    gradient_checkpointing: true
train:
  steps: 240000
  lr: 1.0e-4
  min_lr: 1.0e-6
  weight_decay: 0.05
  warmup_steps: 1000
  schedule: warmup_stable
  log_every: 50
  val_every: 10000
  save_every: 2000
  keep: 3
