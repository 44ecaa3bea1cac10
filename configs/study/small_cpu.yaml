# The small CPU study: 5 encodings x 3 seeds x 3 camera trajectories, ~45 s per run on 2 cores.
#   python tools/study.py small_cpu --jobs 1
# orbit: rotation and translation change together (the case the paper says matters);
# pan: rotation only (the normalisation falls back to the depth rule); dolly: translation only.
experiment: study_small
pes: [rope, gta, prope, dppe_tadd, dppe_dual]
seeds: [0, 1, 2]
factors:
  trajectory:
    orbit: [data.train.0.options.trajectory=orbit, data.val.0.options.trajectory=orbit]
    pan: [data.train.0.options.trajectory=pan, data.val.0.options.trajectory=pan]
    dolly: [data.train.0.options.trajectory=dolly, data.val.0.options.trajectory=dolly]
metric: l1
ema: 0  # 600-step runs: the paper's 0.95 per 1k iterations would only add lag
