# A few-hundred-thousand-parameter model for tests and CPU smoke runs (same layout as vggt_1b).
backbone:
  name: vits14_reg4
  weights: none
  img_size: 518
  trainable: none  # none (frozen DINOv2, the paper) | patch_embed | all: CPU proxies only
  embed_dim: 32
  depth: 2
  num_heads: 2
aggregator:
  embed_dim: 32
  depth: 4
  num_heads: 2
  mlp_ratio: 4.0
  num_register_tokens: 4
  init_values: 0.01
  aa_order: [frame, global]
  aa_block_size: 1
  pe_blocks: [frame, global]
  frame_encoding: null  # or rope: VGGT's full-head RoPE in frame blocks, the PE in global ones
  gradient_checkpointing: false
  compile: false  # torch.compile the blocks
head:
  features: 16
  out_channels: [8, 16, 32, 32]
  intermediate_layer_idx: [0, 1, 2, 3]
  frames_chunk_size: 8
weights: null
