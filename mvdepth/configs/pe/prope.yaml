# PRoPE (Li et al.): P = lift(Kn) @ viewmat on half of each head, 2D RoPE on the other half,
# on q/k and v/o.
name: prope
qk: KRt+2D
vo: KRt+2D
