# VGGT's 2D RoPE on all head dims of q and k; values untouched. No cameras.
name: rope
qk: 2D
vo: none
