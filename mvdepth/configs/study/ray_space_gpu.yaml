# The extended comparison's columns on one 80 GB GPU (not run here): the small model at 224
# pixels on the paper's data mixture (as gpu_1x80gb), 8 encodings x 3 seeds of 8k steps each:
#   python tools/study.py ray_space_gpu
experiment: study_gpu
pes: [plucker, gta, prope, dppe_dual, dppe_tadd, ucpe, ucpe_dual, ucpe_tadd]
seeds: [0, 1, 2]
metric: l1
