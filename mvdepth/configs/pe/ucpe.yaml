# UCPE (Zhang et al.), relative ray encoding: one rigid world-to-ray frame per token (z along the
# ray through the patch centre, x = camera y x z, origin at the camera centre) in PRoPE's streams,
# without intrinsics, so P is the ray frame itself; RoPE on the ray's elevation and azimuth
# (radians x angle_scale, UCPE's rope_precompute_coeffs). rope_positions=grid uses the patch grid
# instead, which is what UCPE's released Wan pipeline does (it passes no angle coefficients).
name: ucpe
qk: Rt+2D
vo: Rt+2D
cameras: ray
rope_positions: angles
angle_scale: 1.0
