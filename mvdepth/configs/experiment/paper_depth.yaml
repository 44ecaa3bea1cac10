# @package _global_
# The paper's depth experiment (appendix "Large Scale Multi-View Depth Estimation"): VGGT-1B with
# a frozen DINOv2 ViT-L/14-reg4, CO3D + MegaSynth + WildRGB-D + ARKitScenes, 2-24 views and 48
# images per GPU, 240k iterations, AdamW 1e-4 (weight decay 0.05), warmup-stable without decay
# (1k warmup, min 1e-6), L1 + 4-scale gradient loss. Switch only the PE to compare:
#   accelerate launch --config_file mvdepth/configs/accelerate/8gpu.yaml -m mvdepth.train.cli \
#       experiment=paper_depth pe=dppe_dual seed=0 model.backbone.weights=<dinov2 .pth or timm>
# The backbone weights must be given (the paper's DINOv2 is pretrained): without them the run
# refuses to start; model.backbone.weights=none is the explicit opt-out for smoke tests.
# Validation: every 1k steps on a fixed subset of 500 samples per set (the paper's curves and its
# best-checkpoint table need this density), and every 10k checkpoint kept for mvdepth-eval on the
# full sets. Cost, counted in image forwards (an estimate, not a measurement): one validation is
# 3 sets x 500 samples x 8 views = 12,000 forwards split over the 8 processes, 1,500 per GPU,
# against 1k steps x 48 images x ~3 (forward + backward) = 144,000 per GPU: about 1 %, which
# leaves a 5x margin for one-sample batches running slower per image than training's 48.
defaults:
  - override /model: vggt_1b
  - override /pe: rope
  - override /data: paper

name: paper_depth
model:
  backbone:
    weights: required  # give a DINOv2 checkpoint or timm (see above)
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
  val_every: 1000
  val_items: 500
  save_every: 2000
  keep: 3
  keep_every: 10000
