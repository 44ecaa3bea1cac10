# UCPE with DPPE's tAdd decoupling: the ray frames on q/k as UCPE; on v/o, 6-blocks
# [rot | trans] with the frame's rotation multiplied into rot and its translation added to trans
# (no intrinsics, so tadd(R,t)). See ucpe.yaml for the ray frames and the angle RoPE.
name: ucpe_tadd
qk: Rt+2D
vo: tadd(R,t)+2D
cameras: ray
rope_positions: angles
angle_scale: 1.0
