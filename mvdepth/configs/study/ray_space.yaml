# The paper's extended comparison (appendix, "Comparison of camera-based positional encodings
# across datasets") on the small CPU setting with orbit trajectories: the Plücker ray-map
# baseline, the image-level encodings and UCPE's token-level ray frames with DPPE's decoupling
# (8 encodings x 3 seeds of study_small's 1,300 steps, 5.2-6.9 minutes a run with --jobs 2 on
# a 2-core EPYC: BENCHMARKS.md):
#   python tools/study.py ray_space --jobs 2 threads_per_run=1
experiment: study_small
pes: [rope, plucker, prope, dppe_tadd, dppe_dual, ucpe, ucpe_dual, ucpe_tadd]
seeds: [0, 1, 2]
metric: l1
ema: 0  # 1,300-step runs: the paper's 0.95 per 1k iterations would only add lag
