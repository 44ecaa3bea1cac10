# The small CPU study at 3x the first proxy's 800 steps: 2,400 steps with the learning rate
# decaying over the last 90 % (as study_small's 1,300), the length at which the proxy starts to
# take the shape from the images and not only the scale from the cameras' turn
# (docs/study-small-cpu-history.md, "What the runs learn at 800 steps"; docs/study-small-cpu.md,
# "small_cpu_long"). Beyond
# small_cpu's 6-minute budget: about 20 minutes per run on a 2-core 2.0 GHz Xeon, two at a time.
#   python tools/study.py small_cpu_long --jobs 2 threads_per_run=1
experiment: study_small
pes: [rope, prope, dppe_tadd, dppe_dual]
seeds: [0, 1, 2]
overrides: [train.steps=2400, train.decay_fraction=0.9, train.val_every=200, train.save_every=400]
metric: l1
ema: 0  # the runs are still short next to the paper's 240k: no curve smoothing
