# What the frame blocks see: with a camera preset they get RoPE on the 2D half of each head only
# (the per-frame camera part cancels inside a frame), while rope gets it on every head dim.
# frame_rope gives the frame blocks VGGT's full-head RoPE and leaves the camera encoding to the
# global blocks (model.aggregator.frame_encoding=rope), on the small CPU setting:
#   python tools/study.py ablation_frame_rope --jobs 2 threads_per_run=1
experiment: study_small
pes: [prope, dppe_tadd, dppe_dual]
seeds: [0, 1, 2]
factors:
  frame_blocks:
    same_pe: []
    frame_rope: [model.aggregator.frame_encoding=rope]
references: [prope]  # no rope in this grid
metric: l1
ema: 0
contrasts: [frame_blocks]  # the table adds frame_rope - same_pe per encoding, paired by seed
