# Setting S2 of docs/study-protocol.md: the small CPU PE study (experiment=study_small) with the
# cameras of the `lookat` trajectory instead of orbits, for training and validation. The
# relative baseline still varies 20x per sample ([0.05, 1.0]), but each view's turn from the
# first is drawn independently of it, so the normalised depth scale is not readable from the
# relative rotations alone (rotation R^2 0.00 over 1,000 samples, tools/scale_spread.py
# --trajectories lookat --baselines 0.05:1.0; orbit: 0.88). The headline encodings x 3 seeds:
#   python tools/study.py lookat --jobs 2 threads_per_run=1
experiment: study_small
pes: [rope, prope, dppe_tadd, dppe_dual]
seeds: [0, 1, 2]
overrides: [data.train.0.options.trajectory=lookat, data.val.0.options.trajectory=lookat]
metric: l1
ema: 0  # short runs: the paper's 0.95 per 1k iterations would only add lag
