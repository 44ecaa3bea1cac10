# The small CPU PE study on the camera-informative synthetic setting (experiment=study_small:
# orbits whose relative baseline varies 20x per sample, so only the cameras tell the normalised
# depth scale): 8 encodings x 3 seeds, one run <= 6 minutes on one core:
#   python tools/study.py small_cpu --jobs 2 threads_per_run=1
experiment: study_small
pes: [none, rope, gta, prope, dppe_tadd, dppe_dual, plucker, ucpe_tadd]
seeds: [0, 1, 2]
metric: l1
ema: 0  # short runs: the paper's 0.95 per 1k iterations would only add lag
