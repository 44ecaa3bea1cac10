# The paper's setting: VGGT-1B's depth path. DINOv2 ViT-L/14 with 4 registers (frozen), 24 frame
# + 24 global blocks of width 1024 with 16 heads (head dim 64), DPT head on layers 4, 11, 17, 23.
backbone:
  name: vitl14_reg4
  weights: none   # dinov2_vitl14_reg4_pretrain.pth, "timm", or none (e.g. when `weights` below
                  # is a converted VGGT checkpoint, which carries the backbone too)
  img_size: 518
  trainable: none  # none (frozen DINOv2, the paper) | patch_embed | all: CPU proxies only
aggregator:
  embed_dim: 1024
  depth: 24
  num_heads: 16
  mlp_ratio: 4.0
  num_register_tokens: 4
  init_values: 0.01
  aa_order: [frame, global]
  aa_block_size: 1
  pe_blocks: [frame, global]
  frame_encoding: null  # or rope: VGGT's full-head RoPE in frame blocks, the PE in global ones
  gradient_checkpointing: true
  compile: false  # torch.compile the blocks
head:
  features: 256
  out_channels: [256, 512, 1024, 1024]
  intermediate_layer_idx: [4, 11, 17, 23]
  frames_chunk_size: 8
weights: null     # e.g. vggt_1b_depth.safetensors from tools/convert_vggt_checkpoint.py
