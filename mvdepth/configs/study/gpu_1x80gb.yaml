# One 80 GB GPU for a few hours (not run here): the small model (DINOv2 ViT-S/14-reg4 from timm)
# at 224 pixels on the paper's data mixture, 5 encodings x 3 seeds of 8k steps each:
#   python tools/study.py gpu_1x80gb
experiment: study_gpu
pes: [rope, gta, prope, dppe_tadd, dppe_dual]
seeds: [0, 1, 2]
metric: l1
