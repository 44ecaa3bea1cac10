# GTA (Miyato et al.): world-to-camera matrices on half of each head, 2D RoPE on the other half,
# on q/k and v/o.
name: gta
qk: Rt+2D
vo: Rt+2D
