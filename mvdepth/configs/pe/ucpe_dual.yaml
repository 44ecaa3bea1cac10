# UCPE with DPPE's dual decoupling: the dual X^-T of each token's world-to-ray frame on q/k and
# v/o (see ucpe.yaml for the ray frames and the angle RoPE).
name: ucpe_dual
qk: dual(Rt)+2D
vo: dual(Rt)+2D
cameras: ray
rope_positions: angles
angle_scale: 1.0
