# Controls of the small CPU setting (experiment=study_small), each against small_cpu's runs:
#   fixed_baseline: the old setting, one relative baseline (0.3) for every sample, in which the
#     normalised depth is nearly a function of one image (the negative control: the camera
#     cannot matter much there);
#   trainable_backbone: the random DINOv2 is trained with the rest (an option of the CPU proxy
#     only: random frozen features are a handicap that the paper's pretrained ones are not).
#   python tools/study.py proxy_controls --jobs 2 threads_per_run=1
experiment: study_small
pes: [none, rope, prope]
seeds: [0]
factors:
  control:
    fixed_baseline:
      - data.train.0.options.baseline=[0.3,0.3]
      - data.val.0.options.baseline=[0.3,0.3]
    trainable_backbone: [model.backbone.trainable=all]
metric: l1
ema: 0
