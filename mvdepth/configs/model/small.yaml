# ViT-S/14-reg4 DINOv2 + 8 frame and 8 global blocks of width 384 (head dim 64): CPU-trainable.
backbone:
  name: vits14_reg4
  weights: none   # a DINOv2 checkpoint path (dinov2_vits14_reg4_pretrain.pth), "timm", or none
  img_size: 518
  trainable: none  # none (frozen DINOv2, the paper) | patch_embed | all: CPU proxies only
aggregator:
  embed_dim: 384
  depth: 8
  num_heads: 6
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
  features: 64
  out_channels: [48, 96, 192, 384]
  intermediate_layer_idx: [1, 3, 5, 7]
  frames_chunk_size: 8
weights: null
