# Training: `mvdepth-train experiment=demo` (mvdepth/configs/experiment/), any key overridable on the
# command line, e.g. `mvdepth-train experiment=paper_depth pe=dppe_dual seed=1`.
defaults:
  - model: tiny
  - pe: rope
  - data: synthetic
  - _self_
  - experiment: null
  - override hydra/job_logging: stdout  # the run's log is the console's: no file of Hydra's

name: default
seed: 0
run_dir: runs/${name}/${pe.name}-seed${seed}
resume: auto  # auto: the newest checkpoint in run_dir, if any; null: start fresh; or a path

train:
  steps: 1000
  lr: 1.0e-4
  min_lr: 1.0e-6
  weight_decay: 0.05
  warmup_steps: 100
  schedule: warmup_stable  # warmup_stable (the paper's) | cosine (VGGT's) | warmup_stable_decay
  decay_fraction: 0.1  # warmup_stable_decay only
  accumulation: 1
  clip_norm: 1.0
  precision: auto  # bf16 on GPU, fp32 on CPU; or no | bf16 | fp16
  batches_per_epoch: 100000  # length of one epoch of the data stream (all processes)
  log_every: 10
  val_every: 500
  val_items: null  # validation during training on at most this many samples per set (null: all)
  validate_at_start: true
  save_every: 500
  keep: 3
  keep_every: null  # also keep every checkpoint whose step is a multiple of this
  max_nonfinite: 20  # steps in a row with a non-finite loss/gradient before the run stops
  tensorboard: true

loss:
  l1_weight: 1.0
  gradient_weight: 1.0
  scales: 4
  confidence: false  # VGGT's confidence-weighted variant
  gradient_confidence: false
  gamma: 1.0
  alpha: 0.2

hydra:
  run:
    dir: .  # Hydra creates this folder: run_dir is the trainer's to check and create
  job:
    name: mvdepth-train
    chdir: false
  output_subdir: null
