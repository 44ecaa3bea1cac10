# The paper's full comparison (not run here): experiment=paper_depth on 8 GPUs per run,
# 5 encodings x 3 seeds of 240k steps. Each run is one accelerate launch:
#   python tools/study.py paper_depth model.backbone.weights=dinov2_vitl14_reg4_pretrain.pth \
#       --out runs/study-paper_depth
experiment: paper_depth
pes: [rope, gta, prope, dppe_tadd, dppe_dual]
seeds: [0, 1, 2]
launch: [accelerate, launch, --config_file, mvdepth/configs/accelerate/8gpu.yaml, -m, mvdepth.train.cli]
metric: l1
