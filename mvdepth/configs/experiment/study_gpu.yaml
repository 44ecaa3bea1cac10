# @package _global_
# One run of the one-GPU study (mvdepth/configs/study/gpu_1x80gb.yaml): the small model with timm's
# pretrained DINOv2 ViT-S/14-reg4 (frozen) at 224 pixels on the paper's mixture, 8k steps.
defaults:
  - override /model: small
  - override /pe: rope
  - override /data: paper

name: study_gpu
model:
  backbone: {weights: timm}
data:
  image_width: 224
  views: [2, 8]
  max_images: 48
  val:
    - {name: co3d, root: "${oc.env:MVDEPTH_DATA,/data}/co3d", num_views: 8, items: 200, image_size: [168, 224]}
    - {name: megasynth, root: "${oc.env:MVDEPTH_DATA,/data}/megasynth", num_views: 8, items: 200, image_size: [224, 224]}
    - {name: arkitscenes, root: "${oc.env:MVDEPTH_DATA,/data}/arkitscenes/3dod", num_views: 8, items: 200, image_size: [168, 224], options: {layout: 3dod}}
train:
  steps: 8000
  lr: 1.0e-4
  min_lr: 1.0e-6
  warmup_steps: 500
  schedule: warmup_stable
  log_every: 50
  val_every: 1000
  save_every: 1000
  keep: 100
